"""ROI tracker: look for each robot where it should be, at the whole frame only when needed.

Every frame, in this order:

1. *Follow* (ArUco): each robot seen last frame is looked for at its predicted corners (last
   corners turned by the expected heading change and moved to the predicted position), by
   the detector's edge fit plus a check of the marker's own bits — no decoding. Predicted
   positions are the caller's (the lead's alpha-beta filters) when given, else a
   constant-velocity guess from the last sightings.
2. *Whole frame*, every ``full_scan_every`` frames (robots that appear; with
   ``marker_ids=None`` every decoded id becomes a track) and every ``lost_scan_every``
   frames while a configured robot is lost or not yet seen.
3. *Windows*: every other robot with a prediction is searched (decoded) in a window around
   it, all windows in one detector call; a lost robot's window stays at its last position
   (or the caller's prediction) and grows with every miss. For colour bars this is the only
   per-frame search.

A robot missed ``lost_after`` frames in a row is *lost* (counted in ``stats.losses``);
found again, it is counted in ``stats.reacquisitions``.

Identities: ArUco detections carry the marker id (and following checks the id's own bit
pattern). Colour-bar detections are anonymous and are assigned to tracks by a minimum-cost
matching (distance to the prediction in units of the apparent robot size, plus the heading
difference), gated, so two robots passing side by side in opposite directions cannot swap.
A lost anonymous robot takes the nearest unclaimed detection to its last position; robots
never seen take the remaining ones in reading order (so pass ``predicted`` on the first
frame when identities matter).

Bad frames (not an array, wrong dtype, wrong size, empty, NaN time — or ``None`` for a JPEG
that failed to decode) are counted in ``stats.corrupt_frames`` and skipped: tracks keep their
state and the next good frame carries on.

Pure: no I/O, no clock (``t`` is the frame's capture time, s).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from vision.detection import Detection, Detector, Roi, check_image, dedupe

STATES = ("unseen", "tracking", "lost")


@dataclass(slots=True)
class TrackerStats:
    """Counters, for logs, dashboards and tests."""

    frames: int = 0  # update() calls
    corrupt_frames: int = 0  # skipped: not a usable frame
    full_scans: int = 0  # whole-frame searches
    window_searches: int = 0  # frames with a decoding search through windows
    followed: int = 0  # sightings from following a known marker (no decoding)
    losses: int = 0  # tracking -> lost transitions
    reacquisitions: int = 0  # lost -> tracking transitions
    detections: int = 0  # robot sightings returned


@dataclass(slots=True)
class Track:
    rid: int
    state: str = "unseen"
    x: float = math.nan
    y: float = math.nan
    phi: float = 0.0
    size: float = math.nan
    t: float = math.nan  # time of the last sighting
    vx: float = 0.0  # px/s, smoothed
    vy: float = 0.0
    omega: float = 0.0  # rad/s, smoothed
    missed: int = 0  # frames in a row without a sighting
    last: Detection | None = None


@dataclass(slots=True)
class _Pred:
    x: float
    y: float
    half: float  # window half-size, px


@dataclass
class Tracker:
    """See the module docstring. ``marker_ids``: the robots' marker ids (ArUco) or robot ids
    (colour bars, whose detections carry none); ``None`` with an identifying detector: track
    every marker that shows up."""

    detector: Detector
    marker_ids: Iterable[int] | None
    window_scale: float = 0.9  # window half-size = window_scale * size + window_margin_px
    window_margin_px: float = 4.0
    window_growth_px: float = 8.0  # per missed frame
    min_half_px: float = 12.0
    max_half_px: float = 96.0
    lost_after: int = 3
    lost_scan_every: int = 2
    lost_fast_frames: int = 90  # frames a lost robot gets fast full scans; then full_scan_every
    full_scan_every: int = 30
    gate_sizes: float = 1.2  # anonymous matching: max distance to prediction, in sizes
    heading_weight: float = 1.0  # anonymous matching: cost of a 1 rad heading difference
    velocity_smoothing: float = 0.5  # weight of the newest velocity sample
    frame_shape: tuple[int, int] | None = None  # (height, width); None: the first good frame
    stats: TrackerStats = field(default_factory=TrackerStats)

    def __post_init__(self) -> None:
        if self.lost_after < 1 or self.lost_scan_every < 1 or self.full_scan_every < 1:
            raise ValueError("lost_after, lost_scan_every, full_scan_every: must be >= 1")
        if not 0.0 < self.velocity_smoothing <= 1.0:
            raise ValueError("velocity_smoothing: must be in (0, 1]")
        self.open_set = self.marker_ids is None
        if self.open_set and self.detector.anonymous:
            raise ValueError("marker_ids: required with an anonymous detector (colour bars)")
        ids = () if self.marker_ids is None else self.marker_ids
        self.tracks: dict[int, Track] = {int(r): Track(int(r)) for r in ids}
        self._since_full = 10**9  # force a full scan first

    # --- public ----------------------------------------------------------------------------
    def states(self) -> dict[int, str]:
        return {rid: tr.state for rid, tr in self.tracks.items()}

    def update(
        self,
        image: np.ndarray | None,
        t: float,
        predicted: Mapping[int, tuple[float, float]] | None = None,
    ) -> dict[int, Detection]:
        """Sightings of this frame, by robot id. ``predicted``: image positions (px) where
        the caller's filters expect robots at ``t``; missing or non-finite entries fall back
        to the tracker's own constant-velocity guess."""
        self.stats.frames += 1
        image = self._usable(image, t)
        if image is None:
            self.stats.corrupt_frames += 1
            return {}
        preds = self._predictions(t, predicted or {})
        # 1. Markers seen last frame: follow their edges and check their bits (no decoding).
        dets = self._follow(image, t, preds)
        done = {d.marker_id for d in dets}
        # 2. The whole frame, when due.
        # Fast rescans only for robots lost recently: a configured robot that never showed up,
        # or one gone for long, must not cost a whole-frame search every other frame.
        lost_any = any(
            tr.state == "lost" and tr.missed <= self.lost_fast_frames for tr in self.tracks.values()
        )
        # The periodic scan looks for robots that are not being tracked; with every robot
        # followed (and its bits checked each frame) there is nothing for it to find.
        missing = self.open_set or any(tr.state != "tracking" for tr in self.tracks.values())
        self._since_full += 1
        full = (missing and self._since_full >= self.full_scan_every) or (
            lost_any and self._since_full >= self.lost_scan_every
        )
        from_full: set[int] = set()
        if full:
            self._since_full = 0
            self.stats.full_scans += 1
            scan = self.detector.detect(image)
            from_full = {id(d) for d in scan}
            dets = dets + scan
            if self.detector.anonymous:
                done |= {
                    rid
                    for rid, p in preds.items()
                    if any(math.hypot(d.x - p.x, d.y - p.y) < p.half for d in scan)
                }
            else:
                done |= {d.marker_id for d in scan}
        # 3. Windows around the predictions of everyone else, decoded there (small markers
        # decode more reliably in a window than in the full scan).
        windows = [_window(p) for rid, p in preds.items() if rid not in done]
        if windows:
            self.stats.window_searches += 1
            dets = dets + self.detector.detect(image, windows)
        if self.detector.anonymous:
            matched = self._match_anonymous(dets, preds)
        else:
            matched = self._match_identified(dets, preds, from_full)
        self._advance(matched, t)
        self.stats.detections += len(matched)
        return matched

    # --- steps -------------------------------------------------------------------------------
    def _usable(self, image: object, t: float) -> np.ndarray | None:
        """The frame if it can be searched, else None (counted as corrupt by the caller)."""
        if image is None or not isinstance(t, numbers.Real) or not math.isfinite(t):
            return None
        try:
            img = check_image(image)
        except ValueError:
            return None
        if self.frame_shape is None:
            self.frame_shape = (img.shape[0], img.shape[1])
        return img if (img.shape[0], img.shape[1]) == self.frame_shape else None

    def _follow(self, image: np.ndarray, t: float, preds: dict[int, _Pred]) -> list[Detection]:
        """Robots tracked last frame, followed by their corners (detectors with ``track``)."""
        follow = getattr(self.detector, "track", None)
        if follow is None:
            return []
        rids, last, rot, move = [], [], [], []
        for rid, p in preds.items():
            tr = self.tracks[rid]
            if tr.state != "tracking" or tr.last is None or tr.last.corners is None:
                continue
            # Last corners turned by the expected heading change (CCW as seen: y is down)
            # and moved to the predicted centre: all robots in one array operation.
            a = tr.omega * (t - tr.t)
            rids.append(rid)
            last.append(tr.last.corners)
            rot.append((math.cos(a), math.sin(a)))
            move.append((tr.x, tr.y, p.x, p.y))
        if not rids:
            return []
        cs, mv = np.array(rot), np.array(move)
        rel = np.array(last, np.float64) - mv[:, None, :2]  # (M, 4, 2); np.stack costs more
        rx, ry = rel[..., 0], rel[..., 1]
        c, s = cs[:, :1], cs[:, 1:]
        turned = np.empty_like(rel)  # rel @ [[c, -s], [s, c]], + the predicted centre
        turned[..., 0] = rx * c + ry * s + mv[:, 2:3]
        turned[..., 1] = rx * -s + ry * c + mv[:, 3:4]
        found = [d for d in follow(image, list(zip(rids, turned, strict=True))) if d is not None]
        self.stats.followed += len(found)
        return found

    def _predictions(
        self, t: float, predicted: Mapping[int, tuple[float, float]]
    ) -> dict[int, _Pred]:
        out: dict[int, _Pred] = {}
        # A detector may know its robots need less room (colour bars) than the default.
        scale = min(self.window_scale, getattr(self.detector, "window_scale", self.window_scale))
        for rid, tr in self.tracks.items():
            size = tr.size if math.isfinite(tr.size) else 16.0
            half = scale * size + self.window_margin_px
            half += self.window_growth_px * tr.missed
            half = min(max(half, self.min_half_px), self.max_half_px)
            p = predicted.get(rid)
            if p is not None and len(p) >= 2 and math.isfinite(p[0]) and math.isfinite(p[1]):
                out[rid] = _Pred(float(p[0]), float(p[1]), half)
            elif tr.state == "tracking":
                dt = t - tr.t
                out[rid] = _Pred(tr.x + tr.vx * dt, tr.y + tr.vy * dt, half)
            elif tr.state == "lost":  # last position, a window growing with the misses
                out[rid] = _Pred(tr.x, tr.y, half)
        return out

    def _match_identified(
        self, dets: list[Detection], preds: dict[int, _Pred], from_full: set[int]
    ) -> dict[int, Detection]:
        by_id: dict[int, list[Detection]] = {}
        for d in dets:
            if d.marker_id in self.tracks or self.open_set:
                by_id.setdefault(d.marker_id, []).append(d)
        out = {}
        for rid, cands in by_id.items():
            if rid not in self.tracks:
                self.tracks[rid] = Track(rid)  # a robot that appeared (open set)
            p = preds.get(rid)
            if p is not None:
                # Window sightings far from the prediction are another copy of the id (a
                # misread marker elsewhere): only the full scan may move a robot that far.
                reach = 2.0 * p.half
                if len(cands) == 1:  # the usual case: the one marker followed there
                    best = cands[0]
                    if not (
                        math.hypot(best.x - p.x, best.y - p.y) <= reach or id(best) in from_full
                    ):
                        continue
                else:
                    cands = [
                        d
                        for d in cands
                        if id(d) in from_full or math.hypot(d.x - p.x, d.y - p.y) <= reach
                    ]
                    if not cands:
                        continue
                    best = min(cands, key=lambda d: math.hypot(d.x - p.x, d.y - p.y))
            else:
                best = max(cands, key=lambda d: d.quality)
            out[rid] = best
        return out

    def _match_anonymous(
        self, dets: list[Detection], preds: dict[int, _Pred]
    ) -> dict[int, Detection]:
        dets = dedupe(dets)
        out: dict[int, Detection] = {}
        free = list(range(len(dets)))
        active = list(preds)  # tracking robots, and others the caller predicted
        if active and free:
            dxy = np.array([(d.x, d.y) for d in dets])
            dphi = np.array([d.phi for d in dets])
            trs = [self.tracks[r] for r in active]
            pxy = np.array([(preds[r].x, preds[r].y) for r in active])
            tracking = np.array([tr.state == "tracking" for tr in trs])
            size = np.array([tr.size if math.isfinite(tr.size) else 16.0 for tr in trs])
            gate = self.gate_sizes * size
            # An older prediction (not tracking last frame): the whole window is the gate.
            gate = np.where(tracking, gate, np.maximum(gate, [preds[r].half for r in active]))
            dx, dy = (dxy[None, :, :] - pxy[:, None, :]).transpose(2, 0, 1)
            dist = np.sqrt(dx * dx + dy * dy)  # np.hypot is several times slower
            # heading difference wrapped to [-pi, pi) (complex exp and angle: far slower)
            turn = dphi[None, :] - np.array([tr.phi for tr in trs])[:, None] + math.pi
            turn = np.remainder(turn, math.tau) - math.pi
            cost = (dist / gate[:, None]) ** 2 + np.where(
                tracking[:, None], self.heading_weight * turn**2, 0.0
            )
            cost = np.where(dist <= gate[:, None], cost, 1e6)
            rows, cols = linear_sum_assignment(cost)
            taken = set()
            for a, k in zip(rows, cols, strict=True):
                if cost[a, k] < 1e6:
                    out[active[a]] = dets[k]
                    taken.add(int(k))
            free = [k for k in free if k not in taken]
        # Lost robots: the nearest unclaimed sighting to where they were last seen.
        lost = [
            rid
            for rid, tr in self.tracks.items()
            if tr.state == "lost" and rid not in out and math.isfinite(tr.x)
        ]
        if lost and free:
            cost = np.array(
                [
                    [
                        math.hypot(dets[k].x - self.tracks[r].x, dets[k].y - self.tracks[r].y)
                        for k in free
                    ]
                    for r in lost
                ]
            )
            rows, cols = linear_sum_assignment(cost)
            for a, k in zip(rows, cols, strict=True):
                out[lost[a]] = dets[free[k]]
            claimed = {free[k] for k in cols}
            free = [k for k in free if k not in claimed]
        # Robots never seen: remaining sightings in reading order (top to bottom, left to
        # right) for robots in id order; pass ``predicted`` on the first frame instead.
        unseen = sorted(
            rid for rid, tr in self.tracks.items() if tr.state == "unseen" and rid not in out
        )
        for rid, k in zip(unseen, sorted(free, key=lambda k: (dets[k].y, dets[k].x)), strict=False):
            out[rid] = dets[k]
        return out

    def _advance(self, matched: dict[int, Detection], t: float) -> None:
        a = self.velocity_smoothing
        for rid, tr in self.tracks.items():
            d = matched.get(rid)
            if d is None:
                tr.missed += 1
                if tr.state == "tracking" and tr.missed >= self.lost_after:
                    tr.state = "lost"
                    tr.vx = tr.vy = tr.omega = 0.0
                    self.stats.losses += 1
                continue
            if tr.state == "tracking" and t > tr.t:
                dt = t - tr.t
                tr.vx = (1 - a) * tr.vx + a * (d.x - tr.x) / dt
                tr.vy = (1 - a) * tr.vy + a * (d.y - tr.y) / dt
                tr.omega = (1 - a) * tr.omega + a * math.remainder(d.phi - tr.phi, math.tau) / dt
            else:
                tr.vx = tr.vy = tr.omega = 0.0
            if tr.state == "lost":
                self.stats.reacquisitions += 1
            tr.state = "tracking"
            tr.x, tr.y, tr.phi, tr.size, tr.t = d.x, d.y, d.phi, d.size, t
            tr.missed = 0
            tr.last = d


def _window(p: _Pred) -> Roi:
    h = p.half
    return (int(p.x - h), int(p.y - h), math.ceil(p.x + h) + 1, math.ceil(p.y + h) + 1)
