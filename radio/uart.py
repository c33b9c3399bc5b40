"""When bytes handed to a serial port are on the air: a model of the UART, a pure core.

Why: the gateway hands bytes to the OS in microseconds, but at 115200 baud each byte takes
87 us on the wire, and bytes queued ahead of a frame delay it further. A latency stamped at
the hand-over hides exactly the part the wire adds (16 frames of 11 B: 15 ms from the first
robot to the last). The gateway knows the baud, so it can tell when each frame's last byte
leaves: the line is a queue served at baud / 10 bytes per second (8N1).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from radio.scheduler import BITS_PER_BYTE, ConfigError


class UartModel:
    """``t_free = max(now, t_free) + bytes x 10 / baud``: the time the line becomes free.

    ``send(n, now)`` queues ``n`` bytes and returns when their last byte has left the wire;
    ``queued_s(now)`` is the time the bytes already queued still need. Time is an argument.
    """

    def __init__(self, baud: int) -> None:
        if not isinstance(baud, int) or isinstance(baud, bool) or baud <= 0:
            raise ConfigError("baud", f"must be a positive integer, got {baud!r}")
        self.baud = baud
        self.byte_s = BITS_PER_BYTE / baud
        self.t_free = -math.inf
        self.bytes = 0

    def wire_s(self, n: int) -> float:
        """Seconds ``n`` bytes take on the wire, with nothing queued ahead."""
        return n * self.byte_s

    def send(self, n: int, now: float) -> float:
        """Queues ``n`` bytes at ``now``; returns the time their last byte leaves."""
        if n < 0:
            raise ValueError(f"n: a byte count cannot be negative, got {n}")
        self.t_free = max(now, self.t_free) + n * self.byte_s
        self.bytes += n
        return self.t_free

    def send_frames(self, sizes: Iterable[int], now: float) -> list[float]:
        """Queues frames one after another; the time each one's last byte leaves."""
        return [self.send(n, now) for n in sizes]

    def queued_s(self, now: float) -> float:
        """How long the bytes already queued keep the line busy after ``now``."""
        return max(0.0, self.t_free - now)

    def unsend(self, n: int, now: float) -> None:
        """``n`` queued bytes were dropped before reaching the wire (a stop-all replaced
        them): the line is free that much earlier, never before ``now``."""
        self.t_free = max(now, self.t_free - n * self.byte_s)
        self.bytes -= n

    def restart(self, now: float) -> None:
        """The queue was emptied (a port reopened, a stop-all replaced what was queued):
        bytes that never reach the wire must not delay the next frame."""
        self.t_free = now
