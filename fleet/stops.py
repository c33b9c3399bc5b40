"""The operator's stop-all on ``P/fleet/stop``, as every component that acts on it hears it.

The mission manager cancels every open mission, each controller stops its robots and each
radio puts stop-all on the air: three independent paths, so a stop still reaches the wheels
when one of them is down. Any PUT on the key stops, a payload that fails to decode included
(its problem is logged, naming the field): stopping is the safe reading of a doubtful
request. A flood of stops costs one stop each and at most one log line a second.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from control.messages import BadMessage, FleetStop, decode
from fleet.bus import Bus, Received

log = logging.getLogger("cellfleet.stop")


def stop_reason(payload: bytes) -> str:
    """The text a stop is reported with: its ``reason`` (and ``by``), or what is wrong with
    the payload."""
    msg = decode(FleetStop, payload)
    if isinstance(msg, BadMessage):
        return f"stop-all (payload not understood: {msg.field or 'payload'}: {msg.detail})"
    by = f" by {msg.by}" if msg.by else ""
    return f"stop-all{by}: {msg.reason}" if msg.reason else f"stop-all{by}"


def on_fleet_stop(bus: Bus, component: str, act: Callable[[str], None]) -> None:
    """Subscribes to ``P/fleet/stop``; ``act(reason)`` runs on the loop for every PUT."""
    last_log = [-1e18, 0]  # time of the last log line, stops since

    def deliver(item: Received[bytes]) -> None:
        if item.deleted:
            return
        reason = stop_reason(item.payload)
        now = time.monotonic()
        last_log[1] += 1
        if now - last_log[0] >= 1.0:
            more = f" ({last_log[1] - 1} more in the last second)" if last_log[1] > 1 else ""
            log.warning("%s: %s%s", component, reason, more)
            last_log[:] = [now, 0]
        try:
            act(reason)
        except Exception:  # a stop must never take the component down
            log.exception("%s: acting on a stop-all failed", component)

    bus.subscribe(bus.keys.fleet_stop(), bytes, deliver)
