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

from control.messages import Pose
from vision.estimation import EstimatorConfig, PoseEstimator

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
        lost = est.lost
        phi = est.phi_wrapped
        heading_x, heading_y = np.cos(phi), -np.sin(phi)
        v = est.vel[:, 0] * heading_x + est.vel[:, 1] * heading_y
        quality = np.where(est.fresh, FOUND_QUALITY,
                           np.where(self.found, RESTART_QUALITY, PREDICTED_QUALITY))  # fmt: skip
        shapes = _published_shapes(est.shape)
        # Python scalars in bulk (``tolist``): per-element float() of numpy scalars cost more
        # than the filters for a fleet (the lockstep runner does this every simulated frame).
        rows = zip(
            self.rids, lost.tolist(), est.pos.tolist(), phi.tolist(), v.tolist(),
            est.omega.tolist(), np.maximum(est.size, 0.0).tolist(), quality.tolist(),
            est.vel.tolist(), shapes, strict=True,
        )  # fmt: skip
        cam = self.cam
        return [
            _pose(rid, cam, seq, t, p[0], p[1], ph, vv, om, sz, q, vel[0], vel[1], sh)
            for rid, gone, p, ph, vv, om, sz, q, vel, sh in rows
            if not gone
        ]


_POSE_FIELDS = ("rid", "cam", "seq", "t", "x", "y", "phi", "v", "omega", "size", "quality",
                "vx", "vy", "shape")  # fmt: skip
if Pose.__struct_fields__[: len(_POSE_FIELDS)] != _POSE_FIELDS:  # pragma: no cover
    raise ImportError("control.messages.Pose: fields moved; update _POSE_FIELDS")


def _pose(*values) -> Pose:
    """A Pose from the values of ``_POSE_FIELDS`` in order: msgspec matches keyword
    arguments one by one, a cost per field that a fleet's poses pay every frame; the
    import-time check above keeps the order honest."""
    return Pose(*values)


def _published_shapes(shape: np.ndarray) -> list[tuple[float, float, float] | None]:
    """The filters' shapes (N, 3) as ``Pose.shape`` values: rounded to 0.01 px² (the
    measurement is good to a few percent), with ``sxy`` kept within sqrt(sxx syy) so the
    rounded matrix stays positive semi-definite; None where unknown."""
    finite = np.isfinite(shape)
    every = bool(finite.all())  # the usual frame: every shape known
    known = None if every else finite.all(axis=1)
    if known is not None and not known.any():
        return [None] * len(shape)
    out = np.where(finite, shape, 0.0)  # (unknown rows: None below, rounded as zeros)
    # max(s, 0) of the diagonal (np.maximum keeps max()'s result, -0.0 included), then all
    # rounded at once
    out[:, ::2] = np.maximum(out[:, ::2], 0.0)
    out = round2(out)
    sxy, bound = out[:, 1], np.sqrt(out[:, 0] * out[:, 2])
    # min(max(sxy, -bound), bound) as Python gives it: of two equal values (0.0 and -0.0)
    # the first, where np.minimum would give the second
    sxy = np.where(-bound > sxy, -bound, sxy)
    out[:, 1] = np.where(bound < sxy, bound, sxy)
    rows = out.tolist()
    if every:
        return list(map(tuple, rows))
    return [tuple(r) if ok else None for r, ok in zip(rows, known.tolist(), strict=True)]


def round2(x: np.ndarray) -> np.ndarray:
    """Python's ``round(v, 2)`` of every element, the same floats: ``rint(100 v) / 100`` is
    the correctly rounded decimal wherever ``100 v`` is not within rounding of a half
    (a tie, where the exact decimal value of ``v`` decides) nor huge; those few elements
    (and non-finite ones) are rounded by Python."""
    y = x * 100.0
    out = np.rint(y) / 100.0
    frac = np.abs(y - np.trunc(y))
    odd = ~((np.abs(frac - 0.5) > 1e-6) & (np.abs(y) < 1e9))
    if odd.any():
        flat, src = out.reshape(-1), x.reshape(-1)
        for i in np.flatnonzero(odd).tolist():
            v = float(src[i])
            flat[i] = round(v, 2) if math.isfinite(v) else v
    return out
