"""Vision's per-frame step, once: detections (or a frame through the ROI tracker) ->
alpha-beta filters -> one pose per tracked robot.

Used by the lockstep runner (ideal detections or rendered pixels) and by the vision
component, so a pose means the same thing whichever driver made it. Pure: time is an
argument, the image is an argument.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from control.messages import Pose
from vision.estimation import EstimatorConfig, PoseEstimator, track_lost, wrap_angle

if TYPE_CHECKING:  # the tracker pulls in scipy and OpenCV: only where frames are tracked
    from vision.tracker import Tracker

FOUND_QUALITY = 1.0  # a detection updated a running filter: rates are measured
RESTART_QUALITY = 0.75  # a first detection (or a reacquired track): rates not yet known
PREDICTED_QUALITY = 0.5  # the filter's prediction (missed detection)


@dataclass(frozen=True, slots=True)
class Sightings:
    """What a detector saw in one frame, by robot slot (NaN where not seen)."""

    found: np.ndarray  # (N,) bool
    pos: np.ndarray  # (N, 2) px
    phi: np.ndarray  # (N,) rad
    size: np.ndarray  # (N,) px
    mirrored: int = 0  # how many of the found markers were seen mirrored
    # (N, 3) apparent marker shape sxx, sxy, syy (px², ``Pose.shape``); NaN rows where not
    # seen or not known (colour bars), None: no detector of this frame knows shapes
    shape: np.ndarray | None = None

    @classmethod
    def empty(cls, n: int) -> Sightings:
        return cls(np.zeros(n, bool), np.full((n, 2), np.nan), np.full(n, np.nan),
                   np.full(n, np.nan), shape=np.full((n, 3), np.nan))  # fmt: skip

    @classmethod
    def from_detections(cls, markers: Sequence[int], dets) -> Sightings:
        """The tracker's ``{marker: Detection}`` in slot order."""
        s = cls.empty(len(markers))
        shapes = np.full((len(markers), 3), np.nan)
        mirrored = 0
        for i, m in enumerate(markers):
            d = dets.get(m)
            if d is None:
                continue
            s.found[i] = True
            s.pos[i] = (d.x, d.y)
            s.phi[i] = d.phi
            s.size[i] = d.size
            shape = getattr(d, "shape", None)
            if shape is not None:
                shapes[i] = shape
            mirrored += bool(d.mirrored)
        return cls(s.found, s.pos, s.phi, s.size, mirrored, shapes)


def tracker_for(
    detector: str, markers: Sequence[int], *, frame_shape: tuple[int, int] | None = None
) -> Tracker:
    """The ROI tracker every driver runs for a detector kind, so the service, the lockstep
    runner and the bench track alike. ``frame_shape`` (height, width): frames of any other
    size are unusable (``VisionStep.track`` returns None for them)."""
    from vision.aruco import dictionary_for
    from vision.detect import make_detector
    from vision.tracker import Tracker

    params = {"dictionary": dictionary_for(markers)} if detector == "aruco" else {}
    return Tracker(make_detector(detector, **params), list(markers), frame_shape=frame_shape)


class VisionStep:
    """Filters of ``rids`` (with ``markers``, in the same order); ``tracker`` for frames."""

    def __init__(
        self,
        rids: Sequence[int],
        cfg: EstimatorConfig,
        *,
        markers: Sequence[int] | None = None,
        tracker: Tracker | None = None,
        cam: str = "cam0",
    ) -> None:
        self.rids = list(rids)
        self.markers = list(markers) if markers is not None else list(self.rids)
        self.cam = cam
        self.est = PoseEstimator(len(self.rids), cfg)
        self.tracker = tracker
        self.found = np.zeros(len(self.rids), bool)
        warm_up()  # the publishing kernel's machine code loaded now, not in the first frame

    @property
    def measurement_gains(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The alpha-beta gains the controllers' Jacobian estimator must match."""
        return self.est.cfg.gains()

    def predicted(self, t: float) -> dict[int, tuple[float, float]]:
        """Where the filters expect each robot that is not lost (marker -> px), at ``t``."""
        pos, _ = self.est.predict(t)
        lost = self.est.lost
        return {
            m: (float(pos[i, 0]), float(pos[i, 1]))
            for i, m in enumerate(self.markers)
            if not lost[i] and np.isfinite(pos[i]).all()
        }

    def track(self, image: np.ndarray | None, t: float) -> Sightings | None:
        """The ROI tracker on ``image`` around the predictions; None for an unusable frame
        (the tracker counts it and nothing changes, so the caller just skips ``observe``)."""
        tracker = self.tracker
        if tracker is None:
            raise RuntimeError("VisionStep.track: this step was built without a tracker")
        corrupt = tracker.stats.corrupt_frames
        dets = tracker.update(image, t, self.predicted(t))
        if tracker.stats.corrupt_frames > corrupt:
            return None
        return Sightings.from_detections(self.markers, dets)

    def observe(self, t: float, s: Sightings, seq: int) -> list[Pose]:
        """One filter step with this frame's sightings; the poses of every robot not lost."""
        est = self.est
        est.update(t, s.found, s.pos, s.phi, s.size, s.shape)
        self.found = est.measured  # what the filter took (it ignores non-finite sightings)
        cols, every = _published(est.pos, est.vel, est.phi, est.omega, est.size, est.shape,
                                 est.fresh, self.found, est.initialised, est.t, est.t_seen,
                                 est.cfg.lost_after_s)  # fmt: skip
        # Python scalars in bulk (``tolist``): per-element float() of numpy scalars cost more
        # than the filters for a fleet (the lockstep runner does this every simulated frame).
        x, y, phi, v, omega, size, quality, vx, vy, sxx, sxy, syy, state, lost = cols.tolist()
        shapes: list = list(zip(sxx, sxy, syy, strict=True))
        if not every:  # unknown shapes, or a value only Python rounds right
            shapes = [
                sh if st == _ROUNDED else None if st == _UNKNOWN else _published_shape(*raw)
                for sh, st, raw in zip(shapes, state, est.shape.tolist(), strict=True)
            ]
        rows = zip(self.rids, lost, x, y, phi, v, omega, size, quality, vx, vy, shapes,
                   strict=True)  # fmt: skip
        cam = self.cam
        # Pose's fields in ``_POSE_FIELDS``'s order, positional and named (msgspec matches
        # keyword arguments one by one; a starred row costs a list): a cost per field that
        # a fleet's poses pay every frame
        return [
            Pose(rid, cam, seq, t, px, py, ph, vv, om, sz, q, vel_x, vel_y, sh)
            for rid, gone, px, py, ph, vv, om, sz, q, vel_x, vel_y, sh in rows
            if not gone
        ]


_POSE_FIELDS = ("rid", "cam", "seq", "t", "x", "y", "phi", "v", "omega", "size", "quality",
                "vx", "vy", "shape")  # fmt: skip
if Pose.__struct_fields__[: len(_POSE_FIELDS)] != _POSE_FIELDS:  # pragma: no cover
    raise ImportError("control.messages.Pose: fields moved; update _POSE_FIELDS")


def _published_shape(sxx: float, sxy: float, syy: float) -> tuple[float, float, float]:
    """A filter's shape as a ``Pose.shape`` value: rounded to 0.01 px² (the measurement is
    good to a few percent), the diagonal at least 0 and ``sxy`` kept within sqrt(sxx syy)
    so the rounded matrix stays positive semi-definite. The definition ``_published``
    follows (and calls on for the values it cannot round); a negative zero is 0.0 (as
    ``np.maximum(s, 0.0)`` gives it, where ``max`` keeps -0.0)."""
    sxx, syy = round(sxx if sxx > 0.0 else 0.0, 2), round(syy if syy > 0.0 else 0.0, 2)
    bound = math.sqrt(sxx * syy)
    return sxx, min(max(round(sxy, 2), -bound), bound), syy


_UNKNOWN, _ROUNDED, _BY_PYTHON = 0.0, 1.0, 2.0  # ``_published``'s shape states


@njit(cache=True)
def _published(pos, vel, phi_unwrapped, omega, size, shape, fresh, found, initialised, t,
               t_seen, lost_after):  # fmt: skip
    """What ``observe`` publishes of each filter, rows (14, N): ``x, y, phi, v, omega,
    size, quality, vx, vy`` (phi wrapped, v along it, size at least 0), the shape rounded as
    ``_published_shape`` (``round(s, 2)`` as ``rint(100 s) / 100``: the correctly rounded
    decimal wherever ``100 s`` is neither within rounding of a half, where the exact value
    decides, nor huge) and its state: ``_UNKNOWN`` (a non-finite value), ``_ROUNDED``, or
    ``_BY_PYTHON`` (left to ``_published_shape``), 1.0 where the track is lost; and whether
    every shape is ``_ROUNDED``. One loop for what took forty numpy calls on a fleet's few
    rows."""
    n = phi_unwrapped.shape[0]
    out = np.empty((14, n))
    every = True
    for i in range(n):
        phi = wrap_angle(phi_unwrapped[i])
        out[0, i], out[1, i], out[2, i] = pos[i, 0], pos[i, 1], phi
        out[3, i] = vel[i, 0] * math.cos(phi) + vel[i, 1] * -math.sin(phi)
        out[4, i] = omega[i]
        out[5, i] = size[i] if size[i] > 0.0 or size[i] != size[i] else 0.0  # np.maximum
        restart = RESTART_QUALITY if found[i] else PREDICTED_QUALITY
        out[6, i] = FOUND_QUALITY if fresh[i] else restart
        out[7, i], out[8, i] = vel[i, 0], vel[i, 1]
        state = _ROUNDED
        for c in range(3):
            s = shape[i, c]
            if not abs(s) < math.inf:
                state = _UNKNOWN
                break
            if c != 1 and not s > 0.0:
                s = 0.0
            y = s * 100.0
            if not (abs(abs(y - np.trunc(y)) - 0.5) > 1e-6 and abs(y) < 1e9):
                state = _BY_PYTHON
            out[9 + c, i] = np.rint(y) / 100.0
        bound = math.sqrt(out[9, i] * out[11, i])
        sxy = out[10, i]
        sxy = -bound if -bound > sxy else sxy
        out[10, i] = bound if bound < sxy else sxy
        out[12, i] = state
        out[13, i] = track_lost(initialised[i], t[i], t_seen[i], lost_after)
        every = every and state == _ROUNDED
    return out, every


_warm = False


def warm_up() -> None:
    """Loads (the first time on a machine: compiles) the publishing kernel, once per
    process."""
    global _warm
    if not _warm:
        one, two = np.zeros(1), np.zeros((1, 2))
        flag = np.zeros(1, np.bool_)
        _published(two, two, one, one, one, np.zeros((1, 3)), flag, flag, flag, one, one, 0.5)
        _warm = True
