"""The fleet's per-frame step, once for every driver: poses in, wheel commands and robot
states out.

``FleetCore`` owns everything between the poses and the paper's control law: the Pose ->
Measurement conversion (the filter's full image-plane velocity), dt, the "fresh" rule that
gates Jacobian learning, references from the mission manager's assignments, per-mission gain
overrides, modes, arrival, and the stop decisions for robots whose pose is stale. The
controller component is a thin zenoh shell around it and the lockstep runner calls the same
methods, so the same inputs give the same commands whichever driver runs them; recorded
inputs replay through it exactly (``control.replay``).

Pure: no I/O, no clock. ``now`` and every receive time are arguments on one clock (wall
time in the service, simulated seconds in lockstep).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import msgspec
import numpy as np

from common.keys import spec
from control.angles import heading_vector
from control.controller import FleetController, Measurement, Targets
from control.messages import Assignment, Obstacle, Pose, RobotState, WheelCommand
from control.params import ControllerParams, Gains
from control.passage import OneWayGates, find_gates
from control.plan import build_references
from control.safety import Bodies, widest
from control.specs import GainOverrides
from control.trajectory import BatchSampler, HoldRef, Reference, RefSample

FRESH_QUALITY = 0.99  # a pose at least this good was measured this frame, not predicted


@dataclass(frozen=True, slots=True)
class RobotSetup:
    """A robot the core drives, with its own initial Jacobian guesses (None: the model's)."""

    rid: int
    jv0: float | None = None
    jw0: float | None = None


@dataclass(frozen=True, slots=True)
class CoreSettings:
    """Timing and tolerance rules of the step (one block, units in the names)."""

    ttl_ms: float = 250.0  # commands are void after this (firmware and radio enforce it)
    arrive_tol_px: float = 5.0  # a finite reference is done within this distance of its end
    pose_stale_s: float = spec("robot_pose").stale_s or 0.25  # older poses do not count
    stop_resend_s: float = 0.1  # a stopped robot's stop is repeated this often
    dt_default_s: float = 0.05  # dt of the first frame
    dt_min_s: float = 0.005
    dt_max_s: float = 0.2
    max_ahead_s: float = 1.0  # a pose captured further in the future than this is refused
    wait_from_px: float = 20.0  # a waiting reference slows once the robot is this far behind
    wait_lead_px: float = 30.0  # ... and stops at this lead: it never runs further ahead
    wait_creep: float = 0.15  # slowest progress rate while the robot is held close behind
    wait_hard_lead_px: float = 90.0  # ... and the lead it never goes beyond
    wait_detour_rate: float = 0.5  # slowest shared progress while a member only follows its
    # avoidance detour (formation, convoy): the group slows for it, it does not freeze
    block_after_s: float = 20.0  # no progress this long: the robot is blocked
    progress_px: float = 20.0  # coming this much closer to the end counts as progress
    image_w_px: float = 0.0  # the picture's size: robots are kept inside it (0: unknown)
    image_h_px: float = 0.0
    stale_obstacle_s: float = 10.0  # a robot lost this recently is an obstacle where last seen
    max_seq_jump: int = 300  # frames: a larger jump of the sequence is not believed at once
    resync_s: float = 1.0  # without a step for this long, any sequence is believed again


class ReceivedPose(msgspec.Struct, frozen=True, gc=False):
    """A pose and when it arrived (on the core's clock): staleness is judged on arrival. A
    frozen struct: one is built per robot per frame, ~0.1 us against a frozen dataclass's
    ~1 us."""

    pose: Pose
    t_recv: float


@dataclass(frozen=True, slots=True)
class StepRecord:
    """What one fleet step saw and did (for reports and plots; arrays by robot slot)."""

    t_frame: float
    ref_p: np.ndarray  # NaN where the robot has no mission
    jv: np.ndarray
    jw: np.ndarray
    psi: np.ndarray
    force: np.ndarray
    u: np.ndarray  # (N, 2) left, right


@dataclass(slots=True)
class Output:
    """Commands to send and states to report, in robot order; ``record`` for a frame step."""

    commands: list[WheelCommand] = field(default_factory=list)
    states: list[RobotState] = field(default_factory=list)
    record: StepRecord | None = None


@dataclass(slots=True)
class _RefPlan:
    """Which robots run which reference (``FleetCore._make_plan``), by slot."""

    refs: list[Reference | None]
    have: list[int]  # robots with a reference, in slot order
    sampler: BatchSampler  # their references, sampled together
    waiting: list[int]  # the ones whose reference waits for them
    waiting_at: list[int]  # their places in ``have``
    timed: np.ndarray  # the ones on the clock
    timed_start: np.ndarray  # their assignments' t_start
    groups: list[list[int]]  # the robots of each mission that share one progress
    ending: list[tuple[int, int]]  # (place in ``have``, slot) of references with an end


class FrameGate:
    """Tells which pose sequence number is a new frame so that no single message can poison
    it: a number more than ``max_seq_jump`` ahead of the last frame stepped (a forged or
    corrupted ``seq = 10**9``) is not believed, and neither is one behind it. A source that
    restarts (its numbers start again) is believed after ``resync_s`` without a step, or at
    once after :meth:`reset` (for a new sender whose messages are known to be genuine, e.g.
    validly sealed: never on a liveliness token alone, which anyone can declare)."""

    def __init__(self, settings: CoreSettings | None = None) -> None:
        self.settings = settings or CoreSettings()
        self.last: int | None = None
        self.t_last = -math.inf
        self.refused = 0

    def reset(self) -> None:
        self.last = None

    def newest(self, seqs: Iterable[int], now: float) -> int | None:
        """The newest believable frame among ``seqs`` if it is newer than the last stepped."""
        s = self.settings
        free = self.last is None or now - self.t_last > s.resync_s
        best = None
        for seq in seqs:
            if free or self.last < seq <= self.last + s.max_seq_jump:
                best = seq if best is None else max(best, seq)
            elif seq > self.last + s.max_seq_jump:
                self.refused += 1
        return best if best is not None and (free or best > self.last) else None

    def stepped(self, seq: int, now: float) -> None:
        self.last, self.t_last = seq, now


class FleetCore:
    """State of the fleet step for ``robots`` (slot = position in the list)."""

    def __init__(
        self,
        robots: Sequence[RobotSetup],
        params: ControllerParams | None = None,
        *,
        measurement_gains: tuple[tuple[float, float], tuple[float, float]] | None = None,
        settings: CoreSettings | None = None,
    ) -> None:
        self.robots = [r.rid for r in robots]
        self.slot = {rid: i for i, rid in enumerate(self.robots)}
        self.params = params or ControllerParams()
        self.settings = settings or CoreSettings()
        n = len(self.robots)
        self.ctrl = FleetController(n, self.params)
        for i, r in enumerate(robots):
            m = self.params.model
            self.ctrl.set_jacobians(i, r.jv0 or m.jv0, r.jw0 or m.jw0)
        if measurement_gains is not None:
            self.ctrl.match_measurement_filter(*measurement_gains)
        self.ctrl.safety.rank = np.array(self.robots, float)  # one order across processes
        if self.settings.image_w_px > 0 and self.settings.image_h_px > 0:
            self.ctrl.safety.image = (self.settings.image_w_px, self.settings.image_h_px)
        self._seen_pos = np.full((n, 2), np.nan)  # last usable position (stale: an obstacle)
        self._seen_shape = np.ones((n, 3))
        self._seen_t = np.full(n, -np.inf)
        self._assignment: list[Assignment | None] = [None] * n
        self._refs: list[Reference | None] = [None] * n
        self._plan: _RefPlan | None = None  # who runs what (dropped when that changes)
        self._mission_refs: dict[tuple[str, float], dict[int, Reference]] = {}
        self._tau = np.full(n, np.nan)  # s, each robot's progress along its reference
        self._stalled = np.zeros(n)  # s without progress while its reference waits
        self._best_left = np.full(n, np.nan)  # px, closest it came to its reference's end
        self._path_px = np.zeros(n)  # px of path its waiting reference has run along
        self._t_progress = np.zeros(n)  # when it last came a robot size closer
        self.lag_s = np.zeros(n)  # how long the robot has made its reference wait
        self.blocked = np.zeros(n, bool)
        self._key: list[tuple[str, float] | None] = [None] * n  # (mission id, t_start)
        self._together_keys: list[tuple[str, float]] = []
        self._obstacles = np.zeros((0, 3))
        self._elsewhere: dict[int, tuple[float, float]] = {}
        self._no_others = Bodies.none()  # (the kernels only read it: not rebuilt per step)
        self._gates = OneWayGates()  # narrow gaps between obstacles: keep right, one way
        self._stopped = np.zeros(n, bool)  # the stale-pose stop is in force
        self._last_stop = np.full(n, -np.inf)
        self.halted = np.zeros(n, bool)  # an operator's stop-all holds it until a new mission
        self._halt_t = -np.inf  # when the last stop-all came (wall clock, as t_start)
        self._last_frame_t: float | None = None
        self._seq = 0
        self.steps = 0

    # -- inputs ------------------------------------------------------------------------

    def set_assignment(self, rid: int, assignment: Assignment | None) -> bool:
        """What the mission manager asks ``rid`` to run (None: nothing, so it stops).
        True when that changed what the robot runs."""
        i = self.slot.get(rid)
        if i is None:
            return False
        if assignment is not None and assignment.t_start <= self._halt_t:
            assignment = None  # began before a stop-all: the manager's null is on its way
        if assignment is not None:
            self.halted[i] = False
        key = None if assignment is None else (assignment.mission.id, assignment.t_start)
        if key == self._key[i]:
            return False
        self._assignment[i], self._key[i], self._refs[i] = assignment, key, None
        self._plan = None
        self._tau[i], self._stalled[i], self.lag_s[i] = np.nan, 0.0, 0.0
        self._best_left[i], self._path_px[i] = np.nan, 0.0
        self.blocked[i] = False
        self._gates.forget(i)
        live = set(self._key)
        for old in [k for k in self._mission_refs if k not in live]:
            del self._mission_refs[old]
        groups = {k: g for g, k in enumerate(sorted(
            {k for k, a in zip(self._key, self._assignment, strict=True)
             if k is not None and _together(a)}))}  # fmt: skip
        self.ctrl.safety.group = np.array([groups.get(k, -1) for k in self._key])
        self._together_keys = list(groups)  # the missions whose robots share one progress
        overrides = None if assignment is None else assignment.mission.gains
        self.ctrl.set_gains(i, _gains(self.params.gains, overrides))
        return True

    def set_obstacles(self, obstacles: Sequence[Obstacle] | np.ndarray) -> None:
        """The static obstacles (image circles, px) avoided from the next step on."""
        if isinstance(obstacles, np.ndarray):
            self._obstacles = np.asarray(obstacles, float).reshape(-1, 3)
        else:
            rows = [(o.x, o.y, o.radius) for o in obstacles]
            self._obstacles = np.array(rows, float).reshape(-1, 3)
        reach = self.params.avoidance.d_max  # a robot in a gate feels both obstacles
        if self._gates.set_gates(find_gates(self._obstacles, reach)):
            for i, ref in enumerate(self._refs):  # running paths stay; where they cross them
                if ref is not None and ref.waits and not _together(self._assignment[i]):
                    self._gates.plan(i, ref)

    # -- the frame step ----------------------------------------------------------------

    def update(self, poses: Mapping[int, ReceivedPose], seq: int, now: float) -> Output:
        """One control step for frame ``seq``: every robot with a usable pose gets a command
        and a state; robots without one are left to :meth:`watchdog`."""
        n = len(self.robots)
        seen, rows = [], []  # one row per usable pose, into the arrays at once
        for i, p in enumerate(self._usable_poses(poses, now)):
            if p is None:
                continue
            vx, vy, sz, sh = p.vx, p.vy, p.size, p.shape
            if vx is None or vy is None:  # a unicycle moves along its image heading
                vx, vy = p.v * heading_vector(np.array([p.phi]))[0]
            fresh_i = p.seq == seq and p.quality >= FRESH_QUALITY
            seen.append(i)
            rows.append((p.x, p.y, vx, vy, p.phi, p.omega, 1.0 if sz < 1.0 else sz,
                         *(sh if sh is not None else _shape_of(p)), p.t, fresh_i))  # fmt: skip
        a = np.array(rows, float).reshape(-1, 12)
        if len(seen) == n:  # the usual frame, every robot seen: the columns as they are
            pos, vel, shape = a[:, 0:2].copy(), a[:, 2:4].copy(), a[:, 7:10].copy()
            phi, omega, size = a[:, 4].copy(), a[:, 5].copy(), a[:, 6].copy()
            t_frame = a[:, 10].copy()
            fresh, lost = a[:, 11] > 0.5, np.zeros(n, bool)
            self._seen_pos[:], self._seen_shape[:], self._seen_t[:] = pos, shape, now
        else:  # the unseen robots' rows: at rest at the origin, round, lost
            pos, vel, phi, omega = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n), np.zeros(n)
            size, shape, t_frame = np.ones(n), np.ones((n, 3)), np.full(n, np.nan)
            fresh, lost = np.zeros(n, bool), np.ones(n, bool)
            pos[seen], vel[seen], phi[seen], omega[seen] = a[:, 0:2], a[:, 2:4], a[:, 4], a[:, 5]
            size[seen], shape[seen], t_frame[seen] = a[:, 6], a[:, 7:10], a[:, 10]
            fresh[seen], lost[seen] = a[:, 11] > 0.5, False
            self._seen_pos[seen], self._seen_shape[seen], self._seen_t[seen] = (
                pos[seen], shape[seen], now)  # fmt: skip
        here = ~lost
        others = self._others(poses, lost, now)
        s = self.settings
        frame_t = _newest(t_frame.tolist(), now)
        dt = s.dt_default_s if self._last_frame_t is None else frame_t - self._last_frame_t
        dt = min(max(dt, s.dt_min_s), s.dt_max_s)  # np.clip of one float, without its cost
        self._last_frame_t = frame_t
        # The reference is sampled at the capture time: error and measurement must agree.
        ref_p, ref_v, ref_a, active, finished = self._references(pos, vel, size, here, frame_t, dt)
        meas = Measurement(pos, vel, phi, omega, size, fresh, lost, shape)
        cmd = self.ctrl.step(
            meas, Targets(ref_p, ref_v, ref_a, active), self._obstacles, dt, others,
            self._gates.unfelt(n, len(self._obstacles)),
        )  # fmt: skip
        self.steps += 1
        c = self.ctrl
        u = np.column_stack([cmd.u_left, cmd.u_right])
        out = Output(
            record=StepRecord(
                frame_t,
                np.where(active[:, None], ref_p, np.nan),
                c.jv.copy(),
                c.jw.copy(),
                c.avoid.psi.copy(),
                c.avoid.force.copy(),
                u,
            )
        )
        self._stopped[here] = False
        ttl = s.ttl_ms
        u_l, t_l = u.tolist(), t_frame.tolist()  # Python floats once, not element by element
        for i in seen:
            self._seq += 1
            ul, ur = u_l[i]
            out.commands.append(WheelCommand(rid=self.robots[i], seq=self._seq, t=now,
                                             t_frame=t_l[i], u_left=ul, u_right=ur,
                                             ttl_ms=ttl))  # fmt: skip
        out.states = self._frame_states(seen, now, pos, ref_p, active, finished,
                                        cmd.avoiding, u_l, t_frame)  # fmt: skip
        return out

    # -- safety ------------------------------------------------------------------------

    def watchdog(self, poses: Mapping[int, ReceivedPose], now: float) -> Output:
        """Stop (repeated every ``stop_resend_s``) and ``lost`` for every robot whose pose is
        missing, stale or unusable; call it between frames, so a silent camera stops all."""
        out = Output()
        for i, p in enumerate(self._usable_poses(poses, now)):
            if p is not None:
                continue
            if self._stopped[i] and now - self._last_stop[i] < self.settings.stop_resend_s:
                continue
            self._stopped[i] = True
            self._last_stop[i] = now
            out.commands.append(self._stop(i, now))
            out.states.append(self._state(i, now, "lost"))
        return out

    def stop_all(self, now: float, mode: str = "stopped") -> Output:
        """Stop to every robot (shutdown, lost bus): any doubt ends in a stop."""
        out = Output()
        for i in range(len(self.robots)):
            out.commands.append(self._stop(i, now))
            out.states.append(self._state(i, now, mode))
        return out

    def halt(self, now: float) -> Output:
        """An operator's stop-all: every robot drops its mission and is commanded to stop;
        each stays ``stopped`` until an assignment that starts after ``now`` arrives (one
        from before it, still latched, is ignored)."""
        self._halt_t = max(self._halt_t, now)
        for rid in self.robots:
            self.set_assignment(rid, None)
        self.halted[:] = True
        return self.stop_all(now)

    def idle_states(self, now: float) -> list[RobotState]:
        """Every robot ``idle`` (what a controller reports before its first frame)."""
        return [self._state(i, now, "idle") for i in range(len(self.robots))]

    # -- internals ---------------------------------------------------------------------

    def _others(self, poses: Mapping[int, ReceivedPose], lost: np.ndarray, now: float) -> Bodies:
        """What the safety layer must keep clear of besides this core's robots: robots other
        controllers drive (their published poses; they run the same layer and take their
        share) and this core's robots whose pose went stale lately (where they were last
        seen, a grown margin, no share). Also notes where the other controllers' robots
        are (``_elsewhere``): a swap's goals may be their starts."""
        rows = []
        self._elsewhere = {}
        # (the usual frame has none but this core's robots: one set difference tells)
        foreign = poses.keys() - self.slot.keys()
        for rid, rp in poses.items() if foreign else ():
            if rid not in foreign or not self._usable(rid, rp, now):
                continue
            p = rp.pose
            self._elsewhere[rid] = (p.x, p.y)
            v = (p.vx, p.vy) if p.vx is not None and p.vy is not None else (
                p.v * np.cos(p.phi), -p.v * np.sin(p.phi))  # fmt: skip
            rows.append((p.x, p.y, *v, max(p.size, 1.0), True, rid, *_shape_of(p)))
        if lost.any():
            recent = lost & (now - self._seen_t <= self.settings.stale_obstacle_s)
            for i in np.flatnonzero(recent):
                x, y = self._seen_pos[i]
                sh = self._seen_shape[i]
                rows.append((x, y, 0.0, 0.0, widest(sh[None])[0], False, self.robots[i], *sh))
        if not rows:
            return self._no_others
        a = np.array(rows, float)
        return Bodies(a[:, 0:2], a[:, 2:4], a[:, 4], a[:, 5] > 0.5, a[:, 6], a[:, 7:10])

    def _usable_poses(self, poses: Mapping[int, ReceivedPose], now: float) -> list[Pose | None]:
        """Each robot's pose where :meth:`_usable` takes it, else None, in slot order: one
        pass over the fleet with the settings read once (every frame, for every robot)."""
        s = self.settings
        stale_s, latest = s.pose_stale_s, now + s.max_ahead_s
        out: list[Pose | None] = []
        for rid in self.robots:
            rp = poses.get(rid)
            p = None if rp is None else rp.pose
            if p is not None and not (
                p.rid == rid and now - rp.t_recv <= stale_s and p.t <= latest and p.quality > 0.0
            ):
                p = None
            out.append(p)
        return out

    def _usable(self, rid: int, rp: ReceivedPose | None, now: float) -> bool:
        """A pose that counts: this robot's, recent on arrival, not from the future, with a
        measurement behind it."""
        if rp is None:
            return False
        p = rp.pose
        s = self.settings
        return (
            p.rid == rid
            and now - rp.t_recv <= s.pose_stale_s
            and p.t <= now + s.max_ahead_s
            and p.quality > 0.0
        )

    def _stop(self, i: int, now: float) -> WheelCommand:
        self._seq += 1
        rid = self.robots[i]
        return WheelCommand(rid=rid, seq=self._seq, t=now, t_frame=now, u_left=0.0,
                            u_right=0.0, ttl_ms=self.settings.ttl_ms)  # fmt: skip

    def _references(self, pos, vel, size, usable, t: float, dt: float):
        """Every robot's reference at ``t``. A reference that ``waits`` (goto, waypoints,
        formation, convoy, …) runs on the robot's own progress ``tau``: at full speed while
        the robot keeps within ``wait_from_px`` of it along the path, slower behind, not at
        all beyond ``wait_lead_px`` (a detour sideways does not hold it), so a robot that
        yielded resumes instead of chasing. The members of a formation or convoy share the
        slowest member's progress. Timed ones keep the clock."""
        s = self.settings
        n = len(self.robots)
        ref_p, ref_v, ref_a = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2))
        active = np.zeros(n, bool)
        finished = np.zeros(n, bool)
        plan = self._plan if self._plan is not None else self._make_plan(pos, usable)
        refs = plan.refs
        if len(plan.timed):  # the clock's progress, all at once
            self._tau[plan.timed] = t - plan.timed_start
        rate = np.ones(n)
        behind_px = np.zeros(n)
        speed_px = np.zeros(n)
        for i in plan.waiting:
            ref, a = refs[i], self._assignment[i]
            if np.isnan(self._tau[i]):
                self._tau[i] = max(t - a.t_start, 0.0)
            here = ref.sample(self._tau[i])
            rate[i], behind_px[i], speed_px[i] = self._wait_rate(here, pos[i], usable[i])
            if _together(a) and a.mission.swap is None:
                # A member's avoidance detour shifts its reference back along the path
                # (control.avoidance's offset). Counted as lag it holds the whole group at a
                # creep while anyone avoids, and at a creep the detour itself crawls: a
                # member that keeps up with its shifted reference holds the group no slower
                # than wait_detour_rate; one held beyond its detour still stops it.
                own, _, _ = self._wait_rate(here, pos[i] - self.ctrl.avoid.offset[i], usable[i])
                rate[i] = max(rate[i], min(own, s.wait_detour_rate))
        for group in plan.groups:
            rate[group] = rate[group].min()
        # narrow gates: one way at a time, a queue on each side (control.passage)
        hold = self._gates.step(self._tau, pos, size, usable, self.ctrl.safety.rank, t)
        rate[hold] = 0.0
        for i in plan.waiting:
            ref, a = refs[i], self._assignment[i]
            self._tau[i] += rate[i] * dt
            self._path_px[i] += rate[i] * dt * speed_px[i]
            self.lag_s[i] = max(t - a.t_start - self._tau[i], 0.0)
            # how far along its path the robot itself is: where its reference is, less
            # what it lags behind (a curved path's end can stay as far while it goes);
            # waiting its turn at a gate (control.passage) is not being blocked
            waiting = speed_px[i] <= 1e-6 or hold[i]
            self._track_progress(i, ref, pos[i], t, usable[i], waiting,
                                 self._path_px[i] - behind_px[i])  # fmt: skip
        have = plan.have
        if not have:
            return ref_p, ref_v, ref_a, active, finished
        # every reference sampled at its progress at once; a timed one runs at rate 1
        at = slice(None) if len(have) == n else have  # every robot has one: no scatter
        tau = self._tau[at]
        p, v, acc = plan.sampler.sample(tau)
        if plan.waiting:
            k = np.ones(len(have))
            k[plan.waiting_at] = rate[plan.waiting]
            v, acc = k[:, None] * v, (k * k)[:, None] * acc
        ref_p[at], ref_v[at], ref_a[at] = p, v, acc
        active[at] = True
        # (a reference without an end never finishes: its finished() need not be asked)
        for j, i in plan.ending:
            finished[i] = refs[i].finished(float(tau[j]))
        return ref_p, ref_v, ref_a, active, finished

    def _make_plan(self, pos: np.ndarray, usable: np.ndarray) -> _RefPlan:
        """Which robots run which reference, as :meth:`_references` walks them every frame;
        the references not built yet are built now (``_build``). Kept until an assignment
        changes (``set_assignment`` drops it): a mission's references, once built, stay."""
        n = len(self.robots)
        refs: list[Reference | None] = [None] * n
        for i in range(n):
            a = self._assignment[i]
            if a is not None:
                refs[i] = self._refs[i] if self._refs[i] is not None else self._build(
                    i, a, pos, usable)  # fmt: skip
        have = [i for i in range(n) if refs[i] is not None]
        waiting = [i for i in have if refs[i].waits]
        timed = [i for i in have if not refs[i].waits]
        groups = [[i for i in have if self._key[i] == key] for key in self._together_keys]
        plan = _RefPlan(
            refs=refs, have=have, sampler=BatchSampler([refs[i] for i in have]), waiting=waiting,
            waiting_at=[j for j, i in enumerate(have) if refs[i].waits],
            timed=np.array(timed, np.intp),
            timed_start=np.array([self._assignment[i].t_start for i in timed], float),
            groups=groups, ending=[(j, i) for j, i in enumerate(have)
                                   if refs[i].end_time is not None],
        )  # fmt: skip
        # (a reference that could not be built yet is asked again next frame)
        pending = any(a is not None and refs[i] is None for i, a in enumerate(self._assignment))
        self._plan = None if pending else plan
        return plan

    def _wait_rate(self, here: RefSample, pos: np.ndarray, seen: bool):
        """``(rate, behind, speed)``: the progress rate of a waiting reference sampled
        ``here`` for a robot at ``pos``, how far (px) the robot is behind along the path (a
        sideways detour does not count), and the reference's speed there (px/s)."""
        s = self.settings
        speed = float(np.hypot(*here.v))
        behind = float((here.p - pos) @ here.v) / speed if speed > 1e-6 else 0.0
        behind = behind if seen else np.inf
        rate = float(np.clip((s.wait_lead_px - behind) / (s.wait_lead_px - s.wait_from_px), 0, 1))
        # it creeps on while the robot is held close behind, so the avoidance has a way
        # forward to turn around an obstacle; never beyond the hard lead
        rate = max(rate, s.wait_creep) if behind < s.wait_hard_lead_px else rate
        return rate, behind, speed

    def _track_progress(
        self, i: int, ref: Reference, pos: np.ndarray, t: float, seen: bool, waiting: bool,
        along: float,
    ) -> None:  # fmt: skip
        """Blocked: for ``block_after_s`` the robot got no robot size further along its
        waiting reference's path (``along``, px; wandering around does not count), or, its
        reference at its end, came no closer to it while held off beyond ``arrive_tol_px``.
        Unseen, or ``waiting`` (its reference holds still mid-way, e.g. for its turn at a
        gate): the clock restarts."""
        end = ref.end_time
        if end is not None and seen and ref.finished(self._tau[i]):
            off = float(np.hypot(*(ref.sample(end).p - pos)))
            if off <= self.settings.arrive_tol_px:
                end = None  # there: nothing to wait for
            else:
                along, waiting = self._path_px[i] - off, False
        if end is None or not seen or waiting:
            self._stalled[i] = 0.0
            self._t_progress[i] = t
            self.blocked[i] = False
            return
        left = -along
        if np.isnan(self._best_left[i]) or left < self._best_left[i] - self.settings.progress_px:
            self._best_left[i], self._t_progress[i] = left, t
        self._stalled[i] = t - self._t_progress[i]
        self.blocked[i] = self._stalled[i] >= self.settings.block_after_s

    def _build(self, i: int, a: Assignment, pos: np.ndarray, usable: np.ndarray):
        """This robot's reference of an assigned mission. A mission's references are built
        once, for all its robots together (``goto`` assigns goals from where the robots are
        at that moment; a robot without a pose counts as already at its goal)."""
        key = self._key[i]
        refs = self._mission_refs.get(key)
        if refs is None:
            here = {
                rid: tuple(pos[j])
                for rid in a.mission.robots
                if (j := self.slot.get(rid)) is not None and usable[j]
            }
            here.update({rid: self._elsewhere[rid] for rid in a.mission.robots
                         if rid not in self.slot and rid in self._elsewhere})  # fmt: skip
            refs = self._mission_refs[key] = build_references(
                a.mission, here, self._obstacles, self._gates.gates
            )
        self._refs[i] = refs.get(self.robots[i])
        if self._refs[i] is not None and self._refs[i].waits and not _together(a):
            self._gates.plan(i, self._refs[i])  # a formation or convoy keeps its own order
        return self._refs[i]

    def _frame_states(
        self, seen: list[int], now: float, pos: np.ndarray, ref_p: np.ndarray,
        active: np.ndarray, finished: np.ndarray, avoiding: np.ndarray, u: list,
        t_frame: np.ndarray,
    ) -> list[RobotState]:  # fmt: skip
        """The states of a frame step's robots (``seen``), as :meth:`_state` gives them: the
        numbers of every robot in one (N, 11) array, checked finite at once (a row with a
        NaN or inf goes the per-value way) and taken to Python floats in one ``tolist``;
        each state built positionally in ``_STATE_FIELDS`` order."""
        c, s = self.ctrl, self.settings
        err = np.hypot(ref_p[:, 0] - pos[:, 0], ref_p[:, 1] - pos[:, 1])
        cols = (err, ref_p[:, 0], ref_p[:, 1], c.jv, c.jw, (now - t_frame) * 1e3, pos[:, 0],
                pos[:, 1], self.lag_s, c.avoid.psi, c.avoid.force)  # fmt: skip
        table = np.empty((len(self.robots), len(cols)))
        for j, col in enumerate(cols):
            table[:, j] = col
        finite = np.isfinite(table).all(axis=1).tolist()
        rows = table.tolist()
        act_l, fin_l, avo_l = active.tolist(), finished.tolist(), avoiding.tolist()
        halted_l, blocked_l = self.halted.tolist(), self.blocked.tolist()
        states = []
        robots, keys, refs, tol = self.robots, self._key, self._refs, s.arrive_tol_px
        for i in seen:
            row = rows[i] if finite[i] else [_finite(x) for x in rows[i]]
            e, xd, yd, jv, jw, age, x, y, lag, psi, force = row
            if act_l[i]:  # the mode: blocked, avoiding, holding (its reference finished, or
                # a hold), tracking; without a reference stopped (a stop-all) or idle
                done = fin_l[i] and e is not None and e <= tol
                mode = ("blocked" if blocked_l[i] else "avoiding" if avo_l[i] else
                        "holding" if fin_l[i] or isinstance(refs[i], HoldRef) else "tracking")
            else:
                e = xd = yd = None
                done, mode = False, "stopped" if halted_l[i] else "idle"
            if age is not None and age < 0.0:
                age = 0.0
            key = keys[i]
            if key:
                mid = key[0]
            else:
                mid = lag = psi = force = None
            ul, ur = u[i]
            detail = self._detail(i, mode) if blocked_l[i] else ""
            states.append(RobotState(robots[i], now, mode, mid, e, xd, yd, jv, jw, ul, ur, age,
                                     age, done, x, y, detail, lag, psi, force))  # fmt: skip
        return states

    def _state(
        self, i: int, now: float, mode: str, *, err=None, ref=None, pos=None, u=(0.0, 0.0),
        pose_age_ms=None, latency_ms=None, done: bool = False,
    ) -> RobotState:  # fmt: skip
        """Robot ``i``'s state (a watchdog's, a stop's; :meth:`_frame_states` a frame's)."""
        key = self._key[i]
        c = self.ctrl
        jv, jw, lag = c.jv[i], c.jw[i], self.lag_s[i]
        psi, force = c.avoid.psi[i], c.avoid.force[i]
        return RobotState(  # positional, in _STATE_FIELDS order
            self.robots[i], now, mode, key[0] if key else None, _finite(err),
            _finite(ref[0]) if ref is not None else None,
            _finite(ref[1]) if ref is not None else None,
            _finite(jv), _finite(jw), float(u[0]), float(u[1]),
            _finite(pose_age_ms, lo=0.0), _finite(latency_ms, lo=0.0), done,
            _finite(pos[0]) if pos is not None else None,
            _finite(pos[1]) if pos is not None else None,
            self._detail(i, mode),
            _finite(lag) if key else None, _finite(psi) if key else None,
            _finite(force) if key else None,
        )  # fmt: skip

    def _detail(self, i: int, mode: str) -> str:
        if mode != "blocked":
            return ""
        gap = self.ctrl.safety.min_gap[i]
        near = f"; closest gap {gap:.0f} px" if np.isfinite(gap) else ""
        return f"no progress for {self._stalled[i]:.0f} s{near}"


def _newest(times: list[float], default: float) -> float:
    """``float(np.nanmax(times))`` where a time is finite, else ``default`` (in Python: a
    fleet's few capture times cost less than numpy's NaN-aware reduction)."""
    if not any(-math.inf < x < math.inf for x in times):
        return default
    return max(x for x in times if x == x)


def _shape_of(pose: Pose) -> tuple[float, float, float]:
    """The pose's apparent marker shape, or a round one of its size where vision sent none."""
    if pose.shape is not None:
        return pose.shape
    s2 = max(pose.size, 1.0) ** 2
    return (s2, 0.0, s2)


def _together(a: Assignment | None) -> bool:
    """Missions whose robots share one progress: a formation, a convoy, a swap (its robots
    turn around one centre together, as one wheel, so none closes on the one ahead)."""
    m = None if a is None else a.mission
    return m is not None and (m.formation is not None or m.convoy is not None
                              or m.swap is not None)  # fmt: skip


def _gains(base: Gains, overrides: GainOverrides | None) -> Gains:
    """``base`` with a mission's overrides (None fields keep the controller's value)."""
    if overrides is None:
        return base
    return Gains(
        k1=overrides.k1 or base.k1,
        k2=overrides.k2 or base.k2,
        k3=overrides.k3 or base.k3,
        k=overrides.k or base.k,
        a=overrides.a or base.a,
        adapt=base.adapt,
    )


def _finite(x, lo: float | None = None) -> float | None:
    """``x`` as a float, None where it is not finite (msgspec's ranges reject NaN and inf),
    at least ``lo``. A chained comparison: np.isfinite on one float costs ~1 us, and this
    runs for a dozen fields of every robot state."""
    if x is None:
        return None
    x = float(x)
    if not -math.inf < x < math.inf:
        return None
    return max(x, lo) if lo is not None else x


# RobotState is built positionally in this order (msgspec matches keyword arguments one by
# one: ~1 us for twenty fields, positional ~0.15 us; one per robot per frame); the
# import-time check below keeps the order honest.
_STATE_FIELDS = (
    "rid", "t", "mode", "mission_id", "err_px", "x_d", "y_d", "jv", "jw", "u_left", "u_right",
    "pose_age_ms", "latency_ms", "mission_done", "x", "y", "detail", "lag_s", "psi", "force",
)  # fmt: skip
if RobotState.__struct_fields__[: len(_STATE_FIELDS)] != _STATE_FIELDS:  # pragma: no cover
    raise ImportError("control.messages.RobotState: fields moved; update _STATE_FIELDS")

