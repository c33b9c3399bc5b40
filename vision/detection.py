"""What every detector returns and shares: ``Detection``, the ``Detector`` protocol, frame
and window checks, the mosaic that packs many windows into one image, and ``dedupe``.

Kept apart from the detectors so the tracker (and anything else that consumes detections)
depends on the types, not on OpenCV's ArUco module or the colour segmentation.

Coordinates: full-frame pixels (origin top-left, y down); headings are the coherent heading
of DESIGN.md §5, ``phi = atan2(-dy, dx)`` of the robot's forward direction as seen. ``roi`` is
one window ``(x0, y0, x1, y1)`` or a list of them; a list is packed into one small mosaic
image so that OpenCV runs once per frame instead of once per robot.

Pure: arrays in, lists out, no I/O and no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

Roi = tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive), full-frame pixels


@dataclass(frozen=True, slots=True)
class Detection:
    """One robot seen in one frame.

    ``marker_id`` is -1 when the detector cannot tell robots apart (colour bars). ``size`` is
    the apparent marker side in px (square root of the marker's image area; for colour bars
    the bar spacing times ``spacing_to_side``). ``quality`` is a 0..1 heuristic (contrast and
    size for ArUco, balance of the two bars for colour bars).
    """

    marker_id: int
    x: float
    y: float
    phi: float
    size: float
    quality: float
    mirrored: bool
    # ArUco: the marker's corners (4, 2) in marker order, frame px (lets the tracker follow
    # the marker from frame to frame without decoding it again).
    corners: np.ndarray | None = field(default=None, compare=False, repr=False)
    # Apparent marker shape (sxx, sxy, syy), px², as ``control.messages.Pose.shape``: under a
    # tilted view the extent along a direction, not sqrt(area), is what keeps robots apart.
    # None where the detector cannot tell (colour bars: the bars give one length only).
    shape: tuple[float, float, float] | None = None


class Detector(Protocol):
    kind: str
    anonymous: bool  # True: detections carry no identity (marker_id == -1)

    def detect(
        self, image: np.ndarray, roi: Roi | Sequence[Roi] | None = None
    ) -> list[Detection]: ...


# --- input checks and windows ----------------------------------------------------------------


def check_image(image: object, name: str = "image") -> np.ndarray:
    """A non-empty BGR uint8 frame, or ValueError naming what is wrong."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"{name}: expected dtype uint8, got {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name}: expected shape (H, W, 3), got {image.shape}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"{name}: frame too small ({image.shape[1]}x{image.shape[0]})")
    return image


def clip_rois(rois: Sequence[Roi], width: int, height: int) -> list[Roi]:
    """Windows cut to the frame; those left smaller than 8 px (nothing to find) dropped.
    (All windows in a few array operations: the tracker passes one per robot per frame.)"""
    try:
        a = np.array(rois, np.float64).reshape(len(rois), 4)
    except (TypeError, ValueError):
        a = None
    if a is not None and np.isfinite(a).all():
        lo = np.maximum(np.trunc(a[:, :2]), 0.0)  # int(): towards zero, then into the frame
        hi = np.minimum(np.ceil(a[:, 2:]), (width, height))
        ok = ((hi - lo) >= 8.0).all(axis=1)
        box = np.concatenate([lo[ok], hi[ok]], axis=1).astype(np.int64)
        return [tuple(r) for r in box.tolist()]
    return _clip_rois_checked(rois, width, height)


def _clip_rois_checked(rois: Sequence[Roi], width: int, height: int) -> list[Roi]:
    """``clip_rois`` one window at a time, naming the first malformed one."""
    out = []
    for r in rois:
        if len(r) != 4 or not all(math.isfinite(v) for v in r):
            raise ValueError(f"roi: expected finite (x0, y0, x1, y1), got {r!r}")
        x0, y0 = max(int(r[0]), 0), max(int(r[1]), 0)
        x1, y1 = min(math.ceil(r[2]), width), min(math.ceil(r[3]), height)
        if x1 - x0 >= 8 and y1 - y0 >= 8:
            out.append((x0, y0, x1, y1))
    return out


def as_roi_list(roi: Roi | Sequence[Roi] | None, width: int, height: int) -> list[Roi] | None:
    """A detector's ``roi`` argument (one window, a list, or None: the whole frame) as a
    clipped list, so both detectors accept the same forms."""
    if roi is None:
        return None
    if len(roi) == 4 and all(isinstance(v, int | float | np.integer | np.floating) for v in roi):
        roi = [roi]  # type: ignore[list-item]
    return clip_rois(roi, width, height)  # type: ignore[arg-type]


@dataclass(slots=True)
class Mosaic:
    """Windows of a frame shelf-packed into one image, then enlarged ``scale`` times."""

    image: np.ndarray
    rois: list[Roi]
    scale: int
    origin: np.ndarray  # (T, 2) top-left of each window in the mosaic, before scaling
    rects: np.ndarray  # (T, 4) x0, y0, x1, y1 of each window in the (scaled) mosaic

    def tile_of(self, pts: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Index of the window each mosaic point (..., 2) lies in, at least ``margin``
        mosaic px inside it (-1: in a gap or too close to a window's edge)."""
        p = pts.reshape(-1, 1, 2)
        r = self.rects[None, :, :].astype(np.float64)
        inside = (
            (p[..., 0] >= r[..., 0] - 0.5 + margin)
            & (p[..., 0] <= r[..., 2] - 0.5 - margin)
            & (p[..., 1] >= r[..., 1] - 0.5 + margin)
            & (p[..., 1] <= r[..., 3] - 0.5 - margin)
        )
        idx = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
        return idx.reshape(pts.shape[:-1])

    def to_frame(self, idx: int, pts: np.ndarray) -> np.ndarray:
        """Mosaic points of window ``idx`` -> frame pixels (pixel-centre convention)."""
        x0, y0 = self.rois[idx][:2]
        return (pts + 0.5) / self.scale - 0.5 - self.origin[idx] + (x0, y0)


def build_mosaic(
    image: np.ndarray,
    rois: list[Roi],
    *,
    code: int | None,
    scale: int = 1,
    gap: int = 4,
    fill: int = 255,
) -> Mosaic:
    """Copies the windows into one image (shelf-packed in rows, ``gap`` px apart), then
    converts it with ``cv2.cvtColor(code)`` unless None and enlarges it ``scale`` times
    (bicubic): one conversion and one resize per frame, whatever the number of windows."""
    n = len(rois)
    sizes = np.array([[r[2] - r[0], r[3] - r[1]] for r in rois])
    target = max(
        int(sizes[:, 0].max()), int(math.sqrt(float((sizes + gap).prod(axis=1).sum())) * 1.2)
    )
    order = np.argsort(-sizes[:, 1], kind="stable")
    # The packing and the copies run on Python ints (numpy scalars cost more per window).
    dims = sizes.tolist()
    places: list[tuple[int, int]] = [(0, 0)] * n
    x = y = row_h = 0
    for i in order.tolist():
        w, h = dims[i]
        if x > 0 and x + w > target:
            x, y, row_h = 0, y + row_h + gap, 0
        places[i] = (x, y)
        x += w + gap
        row_h = max(row_h, h)
    origin = np.array(places, int).reshape(n, 2)
    height, width = y + row_h, int((origin[:, 0] + sizes[:, 0]).max())
    mos = np.full((height, width, image.shape[2]), fill, np.uint8)
    for (x0, y0, x1, y1), (ox, oy) in zip(rois, places, strict=True):
        mos[oy : oy + (y1 - y0), ox : ox + (x1 - x0)] = image[y0:y1, x0:x1]
    if code is not None:
        mos = cv2.cvtColor(mos, code)
    if scale > 1:
        mos = cv2.resize(mos, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    rects = np.concatenate([origin, origin + sizes], axis=1) * scale
    return Mosaic(mos, list(rois), int(scale), origin, rects)


def dedupe(dets: list[Detection]) -> list[Detection]:
    """One detection per robot: overlapping windows see the same marker more than once, at
    the same place to a fraction of a pixel. (Two robots side by side can be closer than a
    marker side on a tilted picture, so the merge radius is well below that.)"""
    if len(dets) < 2:
        return dets
    dets = sorted(dets, key=lambda d: -d.quality)
    x = np.array([d.x for d in dets])
    y = np.array([d.y for d in dets])
    mid = np.array([d.marker_id for d in dets])
    radius = 0.25 * np.maximum([d.size for d in dets], 8.0)
    dx, dy = x[:, None] - x[None, :], y[:, None] - y[None, :]
    near = dx * dx + dy * dy < (radius * radius)[:, None]  # squared: np.hypot is slow
    near &= mid[:, None] == mid[None, :]
    # Best first: each detection still kept drops the later ones near it (pairs (i, j),
    # i < j, come out of nonzero in order of i; there are few).
    ii, jj = np.nonzero(near)
    later = ii < jj
    keep = [True] * len(dets)
    for i, j in zip(ii[later].tolist(), jj[later].tolist(), strict=True):
        if keep[i]:
            keep[j] = False
    return [d for d, k in zip(dets, keep, strict=True) if k]
