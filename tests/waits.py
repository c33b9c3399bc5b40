"""Bounded waits on state that no event announces (a counter another thread or task moves)."""

from __future__ import annotations

import asyncio
import time


async def until(predicate, what: str, timeout: float = 10.0, step: float = 0.005) -> None:
    """Returns once ``predicate()`` holds; fails the test after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
        await asyncio.sleep(step)
