"""A live view of the fleet in the terminal: one row per robot, refreshed a few times a second.

A lifecycle component reading ``P/robot/*/state`` (latest wins). In a terminal it is a rich
live table; ``headless`` prints one compact line every few seconds instead (logs, CI).
"""

from __future__ import annotations

import asyncio
import sys
import time

from control.messages import RobotState
from fleet.bus import Bus

LEGEND_LINES = (
    "mode: what the controller does (tracking its reference, avoiding,",
    "  holding, lost: no pose, blocked, stopped)",
    "err px: reference to where the camera sees the robot, image pixels",
    "Ĵ_v, Ĵ_ω: the online image-Jacobian estimates (px/s, rad/s per unit",
    "  of speed and turn command)",
    "u_L, u_R: the wheel commands (-1..+1)",
    "latency ms: camera frame to wheel command",
)
LEGEND = "\n".join(LEGEND_LINES)
HEADLESS_LEGEND = "each line: [time since start] robot:mode/err px (the live table's err px)"


def _f(x: float | None, fmt: str = "{:.1f}") -> str:
    return "–" if x is None else fmt.format(x)


class StatusView:
    name = "status"

    def __init__(self, bus: Bus, robots: list[int], *, headless: bool = False, title: str = "",
                 refresh_s: float = 0.25, line_every_s: float = 5.0) -> None:  # fmt: skip
        self.bus, self.robots, self.headless, self.title = bus, robots, headless, title
        self.refresh_s, self.line_every_s = refresh_s, line_every_s

    async def startup(self) -> None:
        self.states = self.bus.latest(self.bus.keys.robot_state("*"), RobotState, fetch=True)

    def _state(self, rid: int) -> RobotState | None:
        return self.states.get(self.bus.keys.robot_state(rid))

    def table(self):
        from rich.table import Table

        table = Table(
            title=self.title or None, caption=LEGEND, caption_justify="left", expand=False
        )
        for col in ("robot", "mode", "mission", "err px", "Ĵ_v", "Ĵ_ω", "u_L", "u_R", "latency ms"):
            table.add_column(col, justify="right")
        for rid in self.robots:
            s = self._state(rid)
            if s is None:
                table.add_row(str(rid), "–", "", "", "", "", "", "", "")
                continue
            style = {"lost": "red", "error": "red", "avoiding": "yellow", "stopped": "dim"}.get(
                s.mode
            )
            table.add_row(
                str(rid), s.mode, s.mission_id or "", _f(s.err_px), _f(s.jv), _f(s.jw, "{:.2f}"),
                _f(s.u_left, "{:+.2f}"), _f(s.u_right, "{:+.2f}"), _f(s.latency_ms),
                style=style,
            )  # fmt: skip
        return table

    async def run(self) -> None:
        t0 = time.monotonic()
        if self.headless or not sys.stderr.isatty():
            print(HEADLESS_LEGEND, file=sys.stderr)
            while True:
                await asyncio.sleep(self.line_every_s)
                parts = []
                for rid in self.robots:
                    s = self._state(rid)
                    parts.append(f"{rid}:{s.mode}/{_f(s.err_px)}px" if s else f"{rid}:–")
                print(f"[{time.monotonic() - t0:6.1f} s] " + "  ".join(parts), file=sys.stderr)
        from rich.console import Console
        from rich.live import Live

        with Live(self.table(), console=Console(stderr=True), refresh_per_second=4) as live:
            while True:
                await asyncio.sleep(self.refresh_s)
                live.update(self.table())

    async def shutdown(self) -> None:
        return None
