"""The mission manager as a pure core: no zenoh, no clock (``now`` is an argument).

Inputs: submissions (raw JSON bytes or a Mission struct), cancellations, robot states, time.
Outputs, collected in an :class:`Outbox` drained by :meth:`MissionManager.tick`: changed
mission states, changed robot assignments, and mission ids whose state is forgotten.
``fleet.mission_service`` is the zenoh shell that feeds it and publishes the outbox.

Rules (docs/ZENOH_API.md, and the choices made here):

* Every field is validated; anything wrong gives a ``rejected`` state listing every error
  found, each naming its field. Rejected missions are not kept: their id stays free.
* Every PUT and DELETE is answered. A rejected PUT is published on its own state key (the
  submitter's channel back) unless that key belongs to a live (queued/underway) mission, or
  the id cannot be a key chunk (or is reserved: ids beginning with ``_``): those rejections
  go to :data:`REJECTED_ID`'s state key, ``P/mission/_rejected/state`` (``Outbox.rejections``),
  so a live mission's latched state is never overwritten. A rejected query is only answered.
* The id in the key (``P/mission/<mid>``) wins: a JSON ``id`` that differs is rejected
  (field ``id``); a JSON without ``id`` takes the key's. An id of a live mission is rejected
  as a duplicate; the id of a finished one may be reused (the new mission replaces the old
  one's history), so a script that submits the same id twice works.
* Admission, for submissions from the bus (JSON bytes; Mission structs from scenario files are
  trusted): a global token bucket (``submit_rate_hz``, ``submit_burst``) answers the excess
  with ``rate_limited`` before decoding anything, and at most ``max_queued`` missions wait
  (``queue_full``). Without identities a bucket cannot be fair per submitter; what it
  guarantees is O(1) work per excess PUT, no backlog, and recovery within
  ``burst / rate`` seconds once a flood stops. Cancels are never limited.
* Missions run in submission order per robot: a mission starts when none of its robots is
  used by an underway mission or claimed by an earlier queued one, and ``start`` (UNIX time)
  has come. Its trajectory time origin is ``t_start = max(now, start)``.
* An underway mission completes when ``duration`` has elapsed, or — finite references only
  (polynomial, non-looping waypoints, goto, swap, formation or convoy on such a leader) —
  when every robot's state reports ``mission_done`` for it. ``hold``, ``line`` and ``circle`` without a duration
  run until canceled.
* It fails when one of its robots has been ``lost`` or ``error``, or silent (no state at all),
  for ``fail_after_s`` (default 10 s), counted from no earlier than the mission's own start,
  and at once when one reports ``blocked`` for it (``robot_blocked``, the robot's ``detail``
  as the reason). A multi-robot mission starts, completes and fails as one. Safety first:
  all its robots are then unassigned, so their controllers stop.
* Cancel (DELETE on the mission key) ends a queued or underway mission as ``canceled``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from operator import attrgetter

import msgspec

from common.keys import NAME_MAX, NAME_RULE, spec, valid_name
from control.messages import (
    Assignment,
    BadMessage,
    FleetState,
    MissionError,
    MissionState,
    RobotState,
    decode,
)
from control.specs import (
    CircleSpec,
    FormationSpec,
    HoldSpec,
    LineSpec,
    Mission,
    PolynomialSpec,
    TrajectorySpec,
    WaypointsSpec,
    trajectory_points,
)
from control.trajectory import FormationRef, make_reference

DEFAULT_FAIL_AFTER_S = 10.0
DEFAULT_KEEP_FINISHED = 256
DEFAULT_MAX_QUEUED = 32  # missions waiting for their robots or start time, fleet-wide
DEFAULT_SUBMIT_RATE_HZ = 20.0  # token bucket for submissions from the bus
DEFAULT_SUBMIT_BURST = 100
DEFAULT_FLEET_MISSIONS = 64  # open missions listed in fleet/state (P/missions lists all)
REJECTED_ID = "_rejected"  # state key of rejections that cannot go on their own key
RESERVED_PREFIX = "_"  # mission ids beginning with it are the manager's
MAX_START_AHEAD_S = 24 * 3600.0  # a start further ahead is a typo, not a plan
OPEN = frozenset({"queued", "underway"})


class _IdProbe(msgspec.Struct):
    """Just the ``id`` of a submission (unknown fields ignored), to tell "absent" from "m"."""

    id: object = msgspec.UNSET


_BY_ORDER = attrgetter("order")  # entries in submission order


@dataclass
class Outbox:
    """What changed since the last drain: publish these (all latched)."""

    missions: list[MissionState] = field(default_factory=list)  # each on its own state key
    assignments: dict[int, Assignment | None] = field(default_factory=dict)
    forget: list[str] = field(default_factory=list)  # ids whose latched state is removed
    rejections: list[MissionState] = field(default_factory=list)  # on REJECTED_ID's key

    def __bool__(self) -> bool:
        return bool(self.missions or self.assignments or self.forget or self.rejections)


@dataclass
class _Entry:
    mission: Mission
    state: MissionState
    order: int
    started_at: float | None = None  # `now` when it went underway
    finite: bool = field(init=False)  # is_finite(mission): asked at every tick, fixed

    def __post_init__(self) -> None:
        self.finite = is_finite(self.mission)


def _cut(mid: str) -> str:
    """An id as a state may carry it: at most NAME_MAX characters (then "…")."""
    return mid if len(mid) <= NAME_MAX else mid[:NAME_MAX] + "…"


def _shown(mid: str) -> str:
    return repr(_cut(mid))


def _leader(mission: Mission) -> TrajectorySpec | None:
    """The one trajectory a mission's references derive from (None for goto and swap)."""
    if mission.trajectory is not None:
        return mission.trajectory
    if mission.formation is not None:
        return mission.formation.leader
    if mission.convoy is not None:
        return mission.convoy.leader
    return None


def is_finite(mission: Mission) -> bool:
    """True when the reference has an end the controllers can report (``mission_done``)."""
    if mission.goto is not None or mission.swap is not None:
        return True
    ref = _leader(mission)
    return isinstance(ref, PolynomialSpec) or (isinstance(ref, WaypointsSpec) and not ref.loop)


def _ref_points(
    ref: TrajectorySpec, prefix: str, duration: float | None
) -> list[tuple[str, tuple[float, float]]]:
    """(field, pixel) pairs a reference passes through, for the image-bounds check."""
    match ref:
        case LineSpec():
            pts = [(f"{prefix}.start", ref.start)]
            if duration is not None:
                end = (
                    ref.start[0] + ref.velocity[0] * duration,
                    ref.start[1] + ref.velocity[1] * duration,
                )
                pts.append((f"{prefix}.velocity", end))
            return pts
        case CircleSpec():
            cx, cy = ref.center
            r = ref.radius
            return [(f"{prefix}.center", ref.center)] + [
                (f"{prefix}.radius", p) for p in ((cx - r, cy - r), (cx + r, cy + r))
            ]
        case PolynomialSpec():
            return [(f"{prefix}.coeffs", p) for p in trajectory_points(ref)]
        case WaypointsSpec():
            return [(f"{prefix}.points[{i}]", p) for i, p in enumerate(ref.points)]
        case HoldSpec():
            return [(f"{prefix}.point", ref.point)]
    return []


def _slot_times(ref: TrajectorySpec, duration: float | None, n: int = 256) -> list[float]:
    """Times at which a formation's slots are checked against the image: the leader's whole
    path once (a circle's or a loop's period; a line's until ``duration``), and both sides
    of every waypoint corner, where the slots turn at once."""
    corners: list[float] = []
    match ref:
        case CircleSpec():
            period = 2.0 * math.pi / abs(ref.omega)
        case PolynomialSpec():
            period = make_reference(ref).end_time or 0.0
        case WaypointsSpec():
            pts = list(ref.points) + (list(ref.points[:1]) if ref.loop else [])
            s = 0.0
            for k in range(1, len(pts)):
                s += math.dist(pts[k - 1], pts[k])
                corners.append(s / ref.speed)
            period = corners[-1]
        case _:  # line, hold
            period = 0.0 if duration is None else duration
    if duration is not None:
        period = min(period, duration)
    times = [period * k / n for k in range(n + 1)]
    for c in corners:
        times += [t for t in (c - 1e-6, c + 1e-6) if 0.0 <= t <= period]
    return times


def _slot_points(
    formation: FormationSpec, duration: float | None
) -> list[tuple[str, tuple[float, float]]]:
    """(field, pixel) pairs of the formation's slots along the leader's path: the slots turn
    with the leader's heading, so offsets added to the leader's points would not do."""
    leader = FormationRef(make_reference(formation.leader), (0.0, 0.0))
    pts: list[tuple[str, tuple[float, float]]] = []
    for t in _slot_times(formation.leader, duration):
        p, h = leader.sample(t).p, leader.heading(t)
        for i, (dx, dy) in enumerate(formation.offsets):
            pts.append(
                (
                    f"formation.offsets[{i}]",
                    (p[0] + dx * h[0] + dy * h[1], p[1] + dx * h[1] - dy * h[0]),
                )
            )
    return pts


def image_errors(mission: Mission, width: float, height: float) -> list[MissionError]:
    """Every field of ``mission`` that puts a reference outside the ``width`` x ``height`` image."""

    def inside(p: tuple[float, float]) -> bool:
        return 0.0 <= p[0] <= width and 0.0 <= p[1] <= height

    errors: dict[str, MissionError] = {}

    def flag(name: str, p: tuple[float, float]) -> None:
        if not inside(p) and name not in errors:
            errors[name] = MissionError(
                "out_of_image",
                name,
                f"({p[0]:.0f}, {p[1]:.0f}) px is outside the {width:.0f}x{height:.0f} image",
            )

    if mission.trajectory is not None:
        for name, p in _ref_points(mission.trajectory, "trajectory", mission.duration):
            flag(name, p)
    elif mission.formation is not None:
        for name, p in _ref_points(mission.formation.leader, "formation.leader", mission.duration):
            flag(name, p)
        for name, p in _slot_points(mission.formation, mission.duration):
            flag(name, p)
    elif mission.convoy is not None:  # every member runs the leader's path, later
        for name, p in _ref_points(mission.convoy.leader, "convoy.leader", mission.duration):
            flag(name, p)
        # ...after a run-up on the start's tangent: the last member's is the longest
        first = make_reference(mission.convoy.leader).sample(1e-9)
        back = (len(mission.robots) - 1) * mission.convoy.gap_px / math.hypot(*first.v)
        flag("convoy.gap_px", (first.p[0] - first.v[0] * back, first.p[1] - first.v[1] * back))
    elif mission.goto is not None:
        for i, goal in enumerate(mission.goto.goals):
            flag(f"goto.goals[{i}]", goal)
    return list(errors.values())


DEFAULT_MIN_GOAL_SPACING_PX = 40.0  # two robot sizes of the default camera (~20 px markers)


def _too_close(
    points: Sequence[tuple[float, float]], field: str, spacing: float, what: str
) -> list[MissionError]:
    """One error for each point closer than ``spacing`` to an earlier one."""
    errors = []
    for j, q in enumerate(points):
        for i in range(j):
            d = math.dist(points[i], q)
            if d < spacing:
                errors.append(
                    MissionError(
                        "too_close",
                        f"{field}[{j}]",
                        f"{what} ({q[0]:.0f}, {q[1]:.0f}) px is {d:.0f} px from {field}[{i}]; "
                        f"they must be at least {spacing:g} px apart (two robot sizes)",
                    )
                )
                break
    return errors


def _in_obstacle(
    points: Sequence[tuple[str, tuple[float, float]]],
    obstacles: Sequence[tuple[float, float, float]],
) -> list[MissionError]:
    """One error for each (field, point) inside a static obstacle (a circle, px)."""
    errors = []
    for name, (x, y) in points:
        for k, (cx, cy, r) in enumerate(obstacles):
            if math.hypot(x - cx, y - cy) < r:
                errors.append(
                    MissionError(
                        "in_obstacle",
                        name,
                        f"({x:.0f}, {y:.0f}) px is inside obstacle {k} "
                        f"(centre ({cx:.0f}, {cy:.0f}) px, radius {r:.0f} px)",
                    )
                )
                break
    return errors


def feasibility_errors(
    mission: Mission,
    min_goal_spacing_px: float = DEFAULT_MIN_GOAL_SPACING_PX,
    obstacles: Sequence[tuple[float, float, float]] = (),
) -> list[MissionError]:
    """Requests no fleet can fulfil: goals (or formation slots, or convoy gaps) closer than
    two robot sizes, goals or hold points inside a static obstacle. A swap's goals are the
    robots' own starts, feasible by construction."""
    errors: list[MissionError] = []
    spacing = min_goal_spacing_px
    if mission.goto is not None:
        goals = mission.goto.goals
        errors += _too_close(goals, "goto.goals", spacing, "goal")
        errors += _in_obstacle([(f"goto.goals[{i}]", g) for i, g in enumerate(goals)], obstacles)
    elif mission.formation is not None:
        offsets = mission.formation.offsets
        errors += _too_close(offsets, "formation.offsets", spacing, "slot")
    elif mission.convoy is not None and mission.convoy.gap_px < spacing:
        errors.append(
            MissionError(
                "too_close",
                "convoy.gap_px",
                f"gap_px {mission.convoy.gap_px:g} is less than {spacing:g} px (two robot sizes)",
            )
        )
    elif isinstance(mission.trajectory, HoldSpec):
        errors += _in_obstacle([("trajectory.point", mission.trajectory.point)], obstacles)
    return errors


def check_mission(
    mission: Mission,
    robots: Collection[int],
    cameras: Mapping[str, tuple[float, float]],
    now: float | None = None,
    *,
    min_goal_spacing_px: float = DEFAULT_MIN_GOAL_SPACING_PX,
    obstacles: Sequence[tuple[float, float, float]] = (),
) -> list[MissionError]:
    """The one validator of a decoded mission against a fleet: every robot known, the camera
    known, every reference point inside its image, ``start`` not absurdly far ahead of
    ``now``, no infeasible goals (:func:`feasibility_errors`). Used for zenoh puts and
    queries, CLI submissions and scenario files alike.

    ``min_goal_spacing_px``: two apparent robot sizes, i.e. twice the largest ``Pose.size``
    (marker side on the picture, px) of the fleet's robots; a caller that has not seen
    poses yet takes 2 x its configured marker size in px, or the default (40 px: the
    default camera sees the robots ~20 px wide). ``obstacles``: the static obstacles
    ``(cx, cy, r)`` px the fleet avoids (the mission service's ``P/obstacle/*``, a
    scenario's ``[[obstacles]]``).

    What needs no fleet is checked when the mission is decoded (``Mission.__post_init__``,
    so no invalid Mission exists): one kind, a count of goals/offsets per robot,
    ``swap.shift`` not 0 mod the number of robots, ``convoy.gap_px`` > 0."""
    errors: list[MissionError] = []
    for i, rid in enumerate(mission.robots):
        if rid not in robots:
            known = ", ".join(map(str, sorted(robots))) or "none"
            errors.append(
                MissionError(
                    "unknown_robot",
                    f"robots[{i}]",
                    f"robot {rid} is not in the fleet (robots: {known})",
                )
            )
    size = cameras.get(mission.cam)
    if size is None:
        known = ", ".join(sorted(cameras)) or "none"
        errors.append(
            MissionError(
                "unknown_camera", "cam", f"camera {mission.cam!r} is unknown (cameras: {known})"
            )
        )
    else:
        errors += image_errors(mission, *size)
    if now is not None and mission.start is not None and mission.start > now + MAX_START_AHEAD_S:
        errors.append(MissionError("invalid", "start", "start is more than 24 h ahead of now (s)"))
    return errors + feasibility_errors(mission, min_goal_spacing_px, obstacles)


class MissionManager:
    """Queues, starts, ends and rejects missions; see the module docstring for the rules."""

    def __init__(
        self,
        robots: Iterable[int],
        cameras: Mapping[str, tuple[int, int]],
        *,
        fail_after_s: float = DEFAULT_FAIL_AFTER_S,
        keep_finished: int = DEFAULT_KEEP_FINISHED,
        max_queued: int = DEFAULT_MAX_QUEUED,
        submit_rate_hz: float = DEFAULT_SUBMIT_RATE_HZ,
        submit_burst: int = DEFAULT_SUBMIT_BURST,
        fleet_missions: int = DEFAULT_FLEET_MISSIONS,
    ) -> None:
        if not (fail_after_s > 0.0 and math.isfinite(fail_after_s)):
            raise ValueError("fail_after_s must be a positive number of seconds")
        if not (submit_rate_hz > 0.0 and math.isfinite(submit_rate_hz)) or submit_burst < 1:
            raise ValueError("submit_rate_hz must be > 0 and submit_burst >= 1")
        if max_queued < 0 or fleet_missions < 0:
            raise ValueError("max_queued and fleet_missions must be >= 0")
        self.max_queued, self.fleet_missions = max_queued, fleet_missions
        self.submit_rate_hz, self.submit_burst = submit_rate_hz, submit_burst
        self._tokens = float(submit_burst)
        self._t_tokens: float | None = None
        self.robots = frozenset(robots)
        self.cameras: dict[str, tuple[int, int]] = dict(cameras)
        self.fail_after_s = fail_after_s
        self.keep_finished = keep_finished
        self._entries: dict[str, _Entry] = {}  # open and finished missions, by id
        self._finished: list[str] = []  # finished ids, oldest first (history pruning)
        self._order = 0
        self._last: dict[int, RobotState] = {}
        self._heard: dict[int, float] = {}  # rid -> `now` of its last state
        self._trouble: dict[int, float] = {}  # rid -> since when lost/error
        self._out = Outbox()
        self._rejected_ids: deque[str] = deque()  # published rejections, oldest first
        self.rejected = 0
        self.rate_limited = 0
        self.ignored_states = 0

    # -- inputs -------------------------------------------------------------------------

    def set_camera(self, cam: str, width: int, height: int) -> None:
        """Image size of ``cam`` (from config, then from its latched ``camera/<cam>/info``)."""
        self.cameras[cam] = (width, height)

    def submit(
        self, data: bytes | Mission, now: float, *, key_id: str | None = None, auto_id: bool = False
    ) -> MissionState:
        """Validates and queues a mission; returns its state (rejected, queued or underway).

        ``key_id`` is the id from ``P/mission/<mid>``. ``auto_id``: a JSON without ``id``
        gets a fresh one (query submissions) instead of the struct default. JSON bytes come
        from the bus and pass admission (rate, queue cap); Mission structs are trusted.
        """
        mission: Mission | None = None
        given_id: str | None = None
        publish = key_id is not None
        if isinstance(data, Mission):
            mission, given_id = data, data.id
        else:
            if not self._take_token(now):
                return self.refuse(key_id or "", now) if publish else self._rate_limited("", now)
            if key_id is not None and (problem := self._id_problem(key_id)) is not None:
                return self._reject(key_id, [problem], now, publish=True)
            probe = decode(_IdProbe, data)
            if not isinstance(probe, BadMessage) and isinstance(probe.id, str):
                given_id = probe.id
            decoded = decode(Mission, data)
            if isinstance(decoded, BadMessage):
                mid = key_id or given_id or ""
                return self._reject(
                    mid,
                    [MissionError(decoded.code, decoded.field, decoded.detail)],
                    now,
                    publish=publish,
                )
            mission = decoded
        errors: list[MissionError] = []
        mid = mission.id
        if key_id is not None:
            if given_id is not None and given_id != key_id:
                errors.append(
                    MissionError(
                        "id_mismatch", "id", f"id {given_id!r} differs from the key's {key_id!r}"
                    )
                )
            mid = key_id
        elif given_id is None and auto_id:
            mid = f"m-{int(now)}-{self._order + 1}"
        if mid != mission.id:
            mission = msgspec.structs.replace(mission, id=mid)
        if not isinstance(data, Mission) and mid.startswith(RESERVED_PREFIX):
            errors.append(
                MissionError(
                    "invalid", "id", f"ids beginning with {RESERVED_PREFIX!r} are reserved"
                )
            )
        errors += self._check(mission, now)
        if not errors and not isinstance(data, Mission) and self._would_wait(mission, now):
            queued = sum(1 for e in self._entries.values() if e.state.status == "queued")
            if queued >= self.max_queued:
                errors.append(
                    MissionError(
                        "queue_full",
                        "robots",
                        f"{queued} missions are already waiting (limit {self.max_queued}): "
                        "cancel one or submit when its robots are free",
                    )
                )
        if errors:
            return self._reject(mid, errors, now, robots=mission.robots, publish=publish)
        self._forget_finished(mid)  # a finished mission's id may be reused
        self._order += 1
        state = MissionState(
            id=mid,
            status="queued",
            robots=list(mission.robots),
            t_submit=now,
            detail="waiting for its robots",
        )
        self._entries[mid] = _Entry(mission, state, self._order)
        self._out.missions.append(state)
        self._schedule(now)
        return self._entries[mid].state

    def cancel(
        self, mid: str, now: float, detail: str = "canceled by request", *, answer: bool = False
    ) -> MissionState | None:
        """Ends a queued/underway mission; the current state if already finished; None if unknown.

        ``answer`` (a DELETE from the bus): every cancel gets a state in the outbox — the
        canceled one, a finished mission's state again, or a ``rejected`` one saying there
        is no such mission (``unknown_mission``; on REJECTED_ID's key if ``mid`` cannot be a
        key chunk). Never rate-limited: canceling is how an operator stops the fleet."""
        entry = self._entries.get(mid)
        if entry is None:
            if answer:
                error = self._id_problem(mid) or MissionError(
                    "unknown_mission", "id", f"no mission {mid!r} to cancel"
                )
                self._reject(mid, [error], now, publish=True)
            return None
        if entry.state.status in OPEN:
            self._finish(entry, "canceled", now, detail)
            self._schedule(now)
        elif answer:
            self._out.missions.append(entry.state)
        return entry.state

    def refuse(self, mid: str, now: float, detail: str = "") -> MissionState:
        """Answers a PUT that is not taken at all (rate limit, a full inbox) with a
        ``rate_limited`` rejection, published like any other; costs no decoding."""
        return self._rate_limited(mid, now, detail, publish=True)

    def on_robot_state(self, state: RobotState, now: float) -> None:
        """Records a controller's state (``now`` = arrival time on this manager's clock)."""
        self.on_robot_states((state,), now)

    def on_robot_states(self, states: Iterable[RobotState], now: float) -> None:
        """:meth:`on_robot_state` of several states that arrived at ``now``, in order (a
        lockstep step's: one call for the fleet)."""
        robots, last, heard, trouble = self.robots, self._last, self._heard, self._trouble
        for state in states:
            rid = state.rid
            if rid not in robots:
                self.ignored_states += 1
                continue
            last[rid] = state
            heard[rid] = now
            if state.mode in ("lost", "error"):
                trouble.setdefault(rid, now)
            else:
                trouble.pop(rid, None)

    def tick(self, now: float) -> Outbox:
        """Applies time (durations, failures, start times) and drains the outbox."""
        for entry in self._open("underway"):
            self._check_running(entry, now)
        self._schedule(now)
        out, self._out = self._out, Outbox()
        return out

    def stop_all(self, now: float, detail: str = "stop-all") -> list[str]:
        """An operator's stop-all: every queued and underway mission is canceled with
        ``detail`` (their robots are unassigned, so their controllers stop them). Returns
        the ids canceled; the states are in the outbox."""
        ids = []
        for entry in self._open():
            self._finish(entry, "canceled", now, detail)
            ids.append(entry.state.id)
        return ids

    def shutdown(self, now: float, detail: str = "mission manager shut down") -> Outbox:
        """Cancels every open mission (their robots are unassigned) and drains the outbox."""
        self.stop_all(now, detail)
        out, self._out = self._out, Outbox()
        return out

    # -- queries ------------------------------------------------------------------------

    def state(self, mid: str) -> MissionState | None:
        entry = self._entries.get(mid)
        return None if entry is None else entry.state

    def states(self) -> list[MissionState]:
        return [e.state for e in sorted(self._entries.values(), key=lambda e: e.order)]

    def current(self, rid: int) -> str | None:
        """Id of the mission underway on ``rid``, if any."""
        for entry in self._open("underway"):
            if rid in entry.mission.robots:
                return entry.state.id
        return None

    def fleet_state(self, now: float, t: float | None = None) -> FleetState:
        """Every configured robot's last state; ``stale`` per the key table's limit."""
        stale_s = spec("robot_state").stale_s or math.inf
        stale = sorted(
            r for r in self.robots if r not in self._heard or now - self._heard[r] > stale_s
        )
        return FleetState(
            t=now if t is None else t,
            robots={r: self._last[r] for r in sorted(self._last)},
            stale=stale,
            missions=[e.state for e in self._listed()],
        )

    def _listed(self) -> list[_Entry]:
        """Open missions for fleet/state: underway first, then the oldest queued, capped."""
        return (self._open("underway") + self._open("queued"))[: self.fleet_missions]

    def open_count(self) -> int:
        """Queued and underway missions (fleet/state lists at most ``fleet_missions``)."""
        return sum(1 for e in self._entries.values() if e.state.status in OPEN)

    # -- internals ----------------------------------------------------------------------

    def _open(self, status: str | None = None) -> list[_Entry]:
        wanted = OPEN if status is None else {status}
        return sorted(
            (e for e in self._entries.values() if e.state.status in wanted), key=_BY_ORDER
        )

    def _reject(
        self,
        mid: str,
        errors: list[MissionError],
        now: float,
        *,
        robots: Iterable[int] = (),
        publish: bool,
    ) -> MissionState:
        """A rejected state. Put submissions (``publish``) also get it published: on their
        own state key (latched, forgotten like finished missions; a finished mission's
        history under that id gives way to it), or, if that key belongs to a live mission
        or cannot exist, on REJECTED_ID's key. Query submitters have the reply."""
        self.rejected += 1
        detail = "; ".join(f"{e.field}: {e.detail}" for e in errors)
        own_key = self._id_problem(mid) is None
        state = MissionState(
            id=mid if own_key else _cut(mid),
            status="rejected",
            detail=detail,
            errors=errors,
            robots=list(robots),
            t_submit=now,
            t_end=now,
        )
        if not publish:
            return state
        entry = self._entries.get(mid)
        if not own_key or (entry is not None and entry.state.status in OPEN):
            self._out.rejections.append(state)
        else:
            self._forget_finished(mid)
            self._out.missions.append(state)
            if mid in self._rejected_ids:
                self._rejected_ids.remove(mid)
            self._rejected_ids.append(mid)
            while len(self._rejected_ids) > self.keep_finished:
                old = self._rejected_ids.popleft()
                if old not in self._entries:  # a real mission may have taken the id since
                    self._out.forget.append(old)
        return state

    def _rate_limited(
        self, mid: str, now: float, detail: str = "", *, publish: bool = False
    ) -> MissionState:
        self.rate_limited += 1
        # out of tokens: until the next one; refused for another reason: one token's time
        wait = (max(0.0, 1.0 - self._tokens) if not detail else 1.0) / self.submit_rate_hz
        why = detail or (
            f"more than {self.submit_rate_hz:g} submissions/s (burst {self.submit_burst})"
        )
        error = MissionError("rate_limited", "<root>", f"{why}: submit again in {wait:.2g} s")
        return self._reject(mid, [error], now, publish=publish)

    def _take_token(self, now: float) -> bool:
        """Global token bucket; a clock that steps back adds nothing."""
        if self._t_tokens is not None and now > self._t_tokens:
            refill = (now - self._t_tokens) * self.submit_rate_hz
            self._tokens = min(float(self.submit_burst), self._tokens + refill)
        if self._t_tokens is None or now > self._t_tokens:
            self._t_tokens = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False

    @staticmethod
    def _id_problem(mid: str) -> MissionError | None:
        """Why ``mid`` cannot have a state key of its own (or is reserved), if it cannot."""
        if not valid_name(mid):
            return MissionError(
                "invalid", "id", f"{_shown(mid)} is not a valid mission id ({NAME_RULE})"
            )
        if mid.startswith(RESERVED_PREFIX):
            return MissionError(
                "invalid", "id", f"ids beginning with {RESERVED_PREFIX!r} are reserved"
            )
        return None

    def _would_wait(self, mission: Mission, now: float) -> bool:
        """True when ``mission`` would be queued rather than start at once."""
        if mission.start is not None and mission.start > now:
            return True
        busy = {
            r for e in self._entries.values() if e.state.status in OPEN for r in e.mission.robots
        }
        return bool(busy & set(mission.robots))

    def _forget_finished(self, mid: str) -> None:
        """Drops a finished mission (or a published rejection) so that ``mid`` can be reused."""
        entry = self._entries.get(mid)
        if entry is not None and entry.state.status not in OPEN:
            del self._entries[mid]
            if mid in self._finished:
                self._finished.remove(mid)
        if mid in self._rejected_ids:
            self._rejected_ids.remove(mid)

    def _check(self, mission: Mission, now: float) -> list[MissionError]:
        errors: list[MissionError] = []
        entry = self._entries.get(mission.id)
        if entry is not None and entry.state.status in OPEN:
            errors.append(
                MissionError(
                    "duplicate",
                    "id",
                    f"mission {mission.id!r} already exists ({entry.state.status}); "
                    "its state stays on its key",
                )
            )
        return errors + check_mission(mission, self.robots, self.cameras, now)

    def _schedule(self, now: float) -> None:
        """Starts queued missions whose robots are free, in submission order per robot."""
        if not any(e.state.status == "queued" for e in self._entries.values()):
            return  # nothing waits to start (the usual tick; asked before any sorting)
        opened = self._open()
        busy: set[int] = set()
        for entry in opened:
            robots = set(entry.mission.robots)
            if entry.state.status == "queued" and not robots & busy:
                start = entry.mission.start
                if start is None or start <= now:
                    self._start(entry, now)
            busy |= robots

    def _start(self, entry: _Entry, now: float) -> None:
        t_start = max(now, entry.mission.start or now)
        entry.started_at = now
        self._set(
            entry,
            msgspec.structs.replace(entry.state, status="underway", t_start=t_start, detail=""),
        )
        for rid in entry.mission.robots:
            self._out.assignments[rid] = Assignment(rid=rid, mission=entry.mission, t_start=t_start)

    def _finish(
        self,
        entry: _Entry,
        status: str,
        now: float,
        detail: str,
        errors: list[MissionError] | None = None,
    ) -> None:
        was_underway = entry.state.status == "underway"
        self._set(
            entry,
            msgspec.structs.replace(
                entry.state, status=status, t_end=now, detail=detail, errors=errors or []
            ),
        )
        if was_underway:
            for rid in entry.mission.robots:
                self._out.assignments[rid] = None  # a following mission may overwrite it
        self._finished.append(entry.state.id)
        while len(self._finished) > self.keep_finished:
            old = self._finished.pop(0)
            self._entries.pop(old, None)
            self._out.forget.append(old)

    def _set(self, entry: _Entry, state: MissionState) -> None:
        entry.state = state
        self._out.missions.append(state)

    def _check_running(self, entry: _Entry, now: float) -> None:
        mission, mid = entry.mission, entry.state.id
        started = entry.started_at if entry.started_at is not None else now
        if mission.duration is not None and now >= entry.state.t_start + mission.duration:
            self._finish(entry, "completed", now, f"duration of {mission.duration:g} s elapsed")
            return
        if entry.finite and all(
            (s := self._last.get(r)) is not None and s.mission_id == mid and s.mission_done
            for r in mission.robots
        ):
            self._finish(entry, "completed", now, "every robot reached the end of its reference")
            return
        errors = []
        last = self._last
        for i, rid in enumerate(mission.robots):
            s = last.get(rid)  # (the usual robot is not blocked: asked before the call)
            if (
                s is not None
                and s.mode == "blocked"
                and (blocked := self._blocked(rid, mid)) is not None
            ):
                errors.append(MissionError("robot_blocked", f"robots[{i}]", blocked))
                continue
            heard = self._heard.get(rid, started)
            silent_for = now - max(heard, started)
            if silent_for > self.fail_after_s:
                errors.append(
                    MissionError(
                        "robot_silent",
                        f"robots[{i}]",
                        f"no state from robot {rid} for {silent_for:.1f} s",
                    )
                )
                continue
            since = self._trouble.get(rid)
            if since is not None and now - max(since, started) >= self.fail_after_s:
                mode = self._last[rid].mode
                errors.append(
                    MissionError(
                        f"robot_{mode}",
                        f"robots[{i}]",
                        f"robot {rid} {mode} for {now - max(since, started):.1f} s",
                    )
                )
        if errors:
            self._finish(entry, "failed", now, "; ".join(e.detail for e in errors), errors)

    def _blocked(self, rid: int, mid: str) -> str | None:
        """Why ``rid`` is blocked on mission ``mid``, if its last state says so: a blocked
        member fails a mission at once (waiting longer only keeps the others waiting). A
        blocked state about another mission (an earlier one's, latched) does not count."""
        s = self._last.get(rid)
        if s is None or s.mode != "blocked" or s.mission_id != mid:
            return None
        return f"robot {rid} blocked: {s.detail or 'no progress'}"
