"""cellfleet robot firmware (MicroPython, Raspberry Pi Pico / RP2040; see README.md).

What the paper's CPU board does: receive the radio's serial bytes, decode the frames
addressed to this robot's 4-bit address (read from DIP switches at boot) and its slot of
the fleet frames (one broadcast carrying every robot's wheels), drive the two wheels by PWM, and stop by itself when no valid frame arrived for 500 ms. It answers only
when a frame asks for it (reply bit) and never to a broadcast, so on a half-duplex radio
replies fall in the slot the PC left for them.
"""

import time

import cfproto as p
from machine import ADC, PWM, UART, Pin

# -- wiring (README.md) ------------------------------------------------------------------
UART_ID, UART_TX, UART_RX, BAUD = 0, 0, 1, 115200  # radio module (HC-12, APC220, 3DR)
ADDR_PINS = (10, 11, 12, 13)  # DIP switches to GND, bit 0 first; closed = 1
LEFT_PINS, RIGHT_PINS = (16, 17), (18, 19)  # DRV8833 AIN1/AIN2, BIN1/BIN2
BATTERY_ADC, BATTERY_DIVIDER = 26, 3.0  # ADC0 through a 2:1 divider (x3 with 3.3 V ref)
LOW_BATTERY_MV = 6400
PWM_HZ = 20000
TIMEOUT_MS = 500  # no valid frame for this long: stop (the gateway never relies on it)


def read_address():
    addr = 0
    for bit, gpio in enumerate(ADDR_PINS):
        if not Pin(gpio, Pin.IN, Pin.PULL_UP).value():  # closed switch pulls to GND
            addr |= 1 << bit
    return addr


class Motor:
    """One DC motor on a DRV8833 half: sign-magnitude, slow decay (coast off)."""

    def __init__(self, pins):
        self.a = PWM(Pin(pins[0]))
        self.b = PWM(Pin(pins[1]))
        for ch in (self.a, self.b):
            ch.freq(PWM_HZ)
        self.set(0)

    def set(self, pwm):
        duty = min(abs(pwm), p.PWM_MAX) * 65535 // p.PWM_MAX
        if pwm >= 0:
            self.a.duty_u16(duty)
            self.b.duty_u16(0)
        else:
            self.a.duty_u16(0)
            self.b.duty_u16(duty)


def battery_mv(adc):
    return min(0xFFFF, int(adc.read_u16() * 3300 * BATTERY_DIVIDER) // 65535)


def main():
    addr = read_address()
    uart = UART(UART_ID, baudrate=BAUD, tx=Pin(UART_TX), rx=Pin(UART_RX), rxbuf=256, timeout=0)
    left, right = Motor(LEFT_PINS), Motor(RIGHT_PINS)
    adc = ADC(BATTERY_ADC)
    led = Pin("LED", Pin.OUT)
    decoder = p.Decoder()
    pwm = [0, 0]
    last_valid = time.ticks_ms()
    hold_ms = TIMEOUT_MS  # how long the last frame may drive us: 500 ms, or a fleet frame's ttl
    timed_out = True
    unreported_timeout = False  # TIMED_OUT goes in the next reply, then clears
    reply_seq = 0
    while True:
        data = uart.read()
        now = time.ticks_ms()
        if data:
            for kind, dst, _seq, reply, values in decoder.feed(data):
                hold = TIMEOUT_MS
                if kind == p.T_STOP_ALL:
                    pwm = [0, 0]
                elif kind == p.T_FLEET:  # one broadcast, a slot per robot: take ours, if any
                    slot = p.fleet_slot(values, addr)
                    if slot is None:
                        continue
                    pwm = [slot[0], slot[1]]
                    hold = min(values[0], TIMEOUT_MS)
                elif dst != addr or kind not in (p.T_WHEELS, p.T_STOP):
                    continue
                elif kind == p.T_WHEELS:
                    pwm = [values[0], values[1]]
                else:
                    pwm = [0, 0]
                left.set(pwm[0])
                right.set(pwm[1])
                last_valid, hold_ms, timed_out = now, hold, False
                led.value(pwm != [0, 0])
                if reply and kind in (p.T_WHEELS, p.T_STOP):
                    mv = battery_mv(adc)
                    status = p.ST_LOW_BATTERY if mv < LOW_BATTERY_MV else 0
                    if unreported_timeout:
                        status |= p.ST_TIMED_OUT
                        unreported_timeout = False
                    values = (pwm[0], pwm[1], mv, status)
                    uart.write(p.encode(p.T_TELEMETRY, addr, reply_seq, values))
                    reply_seq = (reply_seq + 1) & 0xFF
        if not timed_out and time.ticks_diff(now, last_valid) > hold_ms:
            pwm = [0, 0]
            left.set(0)
            right.set(0)
            led.value(0)
            timed_out = unreported_timeout = True
        time.sleep_ms(1)  # the UART FIFO + IRQ buffer hold ~1 frame per ms at 115200 baud


main()
