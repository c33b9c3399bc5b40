"""The paper's colour-bar robots (``ColorBarDetector``) and obstacle discs
(``detect_obstacles``): both are HSV segmentation of configured colours, so they share the
range helpers here.

Colour bars: HSV segmentation of a front and a back colour bar, centre of mass of each bar,
heading from the back bar's centroid to the front bar's. Colour bars carry no identity
(``marker_id = -1``); the tracker keeps identities. Centroids use a soft weight (chroma,
linear in how much of a pixel the bar covers) rather than the binary mask, which makes them
sub-pixel; the robot centre between the two centroids is corrected for perspective (see
``ColorBarDetector._pair``). Obstacles: discs of a configured colour -> image-plane circles.

Pure: arrays in, lists out, no I/O and no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from vision.detection import (
    Detection,
    Mosaic,
    Roi,
    as_roi_list,
    build_mosaic,
    check_image,
    clip_rois,
    dedupe,
)

HsvRange = tuple[tuple[int, int, int], tuple[int, int, int]]  # (lo, hi), OpenCV H in 0..180

# Default colours, matching sim.render.RenderStyle (red front, blue back, green obstacles).
FRONT_HSV: tuple[HsvRange, ...] = (
    ((0, 100, 45), (10, 255, 255)),
    ((170, 100, 45), (180, 255, 255)),
)
BACK_HSV: tuple[HsvRange, ...] = (((95, 100, 45), (125, 255, 255)),)
OBSTACLE_HSV: tuple[HsvRange, ...] = (((40, 90, 35), (85, 255, 255)),)


def _in_ranges(hsv: np.ndarray, ranges: Sequence[HsvRange]) -> np.ndarray:
    mask = None
    for lo, hi in ranges:
        m = cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
        mask = m if mask is None else cv2.bitwise_or(mask, m)
    return mask if mask is not None else np.zeros(hsv.shape[:2], np.uint8)


def _check_ranges(name: str, ranges: Sequence[HsvRange]) -> tuple[HsvRange, ...]:
    try:
        out = tuple(
            (tuple(int(v) for v in lo), tuple(int(v) for v in hi))  # type: ignore[misc]
            for lo, hi in ranges
        )
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a list of ((h, s, v), (h, s, v)) ranges") from None
    if not out or any(len(lo) != 3 or len(hi) != 3 for lo, hi in out):
        raise ValueError(f"{name}: expected a non-empty list of ((h, s, v), (h, s, v)) ranges")
    return out  # type: ignore[return-value]


@dataclass(slots=True)
class _Blobs:
    """Components of one colour mask: chroma-weighted centroids and soft areas (px)."""

    x: np.ndarray
    y: np.ndarray
    area: np.ndarray
    tile: np.ndarray  # window each component lies in


def _soft_blobs(
    front: np.ndarray, back: np.ndarray, chroma: np.ndarray, mosaic: Mosaic, min_area: float
) -> tuple[_Blobs, _Blobs]:
    """Chroma-weighted centroids (frame pixels) of the front and back bars.

    One labelling of both masks; each component is a front or a back bar by its pixels. The
    weight (chroma above the floor level) is linear in how much of a pixel the bar covers, so
    the rim of partly covered pixels, reached by growing each component by one pixel, moves
    the centroid by fractions of a pixel. Components touching their window's edge are cut by
    it and dropped; so are those smaller than ``min_area``.
    """
    empty = _Blobs(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, int))
    both = cv2.bitwise_or(front, back)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(both, connectivity=8)
    if n <= 1:
        return empty, empty
    x, y, w, h, area = (stats[1:, k] for k in range(5))
    tiles = mosaic.tile_of(np.stack([x + 0.5 * (w - 1), y + 0.5 * (h - 1)], axis=-1))
    r = mosaic.rects[np.maximum(tiles, 0)]
    ok = (area >= min_area) & (tiles >= 0)
    ok &= (x > r[:, 0]) & (y > r[:, 1]) & (x + w < r[:, 2]) & (y + h < r[:, 3])
    if not np.any(ok):
        return empty, empty
    grown = cv2.dilate(labels.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int32)
    # Everything below on the few pixels of the grown components only.
    idx = np.flatnonzero(grown)
    lab = grown.ravel()[idx]
    wgt = chroma.ravel()[idx].astype(np.float64)
    ys, xs = np.divmod(idx, labels.shape[1])
    m00 = np.bincount(lab, wgt, minlength=n)[1:]
    m10 = np.bincount(lab, wgt * xs, minlength=n)[1:]
    m01 = np.bincount(lab, wgt * ys, minlength=n)[1:]
    core_lab = labels.ravel()[idx]
    core = core_lab > 0
    peak = np.bincount(core_lab[core], wgt[core], minlength=n)[1:] / np.maximum(area, 1)
    in_front = core & (front.ravel()[idx] > 0)
    is_front = np.bincount(core_lab[in_front], minlength=n)[1:] * 2 > area
    ok &= m00 > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = np.stack([m10 / m00, m01 / m00], axis=-1)
    # Mosaic -> frame, vectorised over components (see Mosaic.to_frame).
    t = np.maximum(tiles, 0)
    roi0 = np.array([r_[:2] for r_ in mosaic.rois], float)[t]
    fr = (pts + 0.5) / mosaic.scale - 0.5 - mosaic.origin[t] + roi0
    soft_area = m00 / np.maximum(peak, 1.0) / float(mosaic.scale) ** 2
    out = []
    for sel in (ok & is_front, ok & ~is_front):
        out.append(_Blobs(fr[sel, 0], fr[sel, 1], soft_area[sel], tiles[sel]))
    return out[0], out[1]


class ColorBarDetector:
    """The paper's robots: a front and a back colour bar (defaults red and blue).

    ``window_scale``: the tracker's window half-size per apparent size (the bars lie within
    half a marker side of the centre, so windows can be tighter than for ArUco).

    Window search: the windows are packed into one mosaic, converted to HSV once,
    segmented with ``cv2.inRange`` and measured with one connected-components pass per
    colour. Full-frame search: one coarse segmentation of the whole frame finds the front
    bars, then windows around them go through the window search (same accuracy both ways).
    """

    kind = "colorbars"
    anonymous = True
    window_scale = 0.7

    def __init__(
        self,
        front_hsv: Sequence[HsvRange] = FRONT_HSV,
        back_hsv: Sequence[HsvRange] = BACK_HSV,
        *,
        min_area_px: float = 6.0,
        spacing_to_side: float = 1.5,
        spacing_per_sqrt_area: float = 1.29,
        chroma_floor: int = 10,
    ) -> None:
        self.front_hsv = _check_ranges("front_hsv", front_hsv)
        self.back_hsv = _check_ranges("back_hsv", back_hsv)
        if not min_area_px > 0 or not spacing_to_side > 0 or not spacing_per_sqrt_area > 0:
            raise ValueError("min_area_px, spacing_to_side, spacing_per_sqrt_area: must be > 0")
        self.min_area_px = float(min_area_px)
        # size = bar spacing * spacing_to_side (renderer: bar centres 2/3 of the side apart)
        self.spacing_to_side = float(spacing_to_side)
        # Bar centre spacing expected from a bar's area (renderer: bars 0.8 x 1/3 of the
        # marker side, centres 2/3 of the side apart -> spacing = 1.29 * sqrt(area)).
        self.spacing_per_sqrt_area = float(spacing_per_sqrt_area)
        self.chroma_floor = int(chroma_floor)

    def detect(self, image: np.ndarray, roi: Roi | Sequence[Roi] | None = None) -> list[Detection]:
        image = check_image(image)
        h, w = image.shape[:2]
        rois = as_roi_list(roi, w, h)
        if rois is None:
            rois = self._candidate_windows(image)
        if not rois:
            return []
        mosaic = build_mosaic(image, rois, code=None)
        hsv = cv2.cvtColor(mosaic.image, cv2.COLOR_BGR2HSV)
        front = _in_ranges(hsv, self.front_hsv)
        if not np.any(front):
            return []
        back = _in_ranges(hsv, self.back_hsv)
        b, g, r = cv2.split(mosaic.image)
        chroma = cv2.subtract(
            cv2.subtract(cv2.max(cv2.max(b, g), r), cv2.min(cv2.min(b, g), r)), self.chroma_floor
        )
        fb, bb = _soft_blobs(front, back, chroma, mosaic, self.min_area_px)
        return dedupe(self._pair(fb, bb))

    def _candidate_windows(self, image: np.ndarray) -> list[Roi]:
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        front = _in_ranges(hsv, self.front_hsv)
        n, _, stats, cents = cv2.connectedComponentsWithStats(front, connectivity=8)
        h, w = front.shape
        wins = []
        for k in range(1, n):
            area = float(stats[k, cv2.CC_STAT_AREA])
            if area < self.min_area_px:
                continue
            half = 2.5 * self.spacing_per_sqrt_area * math.sqrt(area) + 4.0
            cx, cy = cents[k]
            wins.append((int(cx - half), int(cy - half), int(cx + half) + 1, int(cy + half) + 1))
        return clip_rois(wins, w, h)

    def _pair(self, f: _Blobs, b: _Blobs) -> list[Detection]:
        """Greedy pairing of front and back bars of one window, by how well the spacing of
        their centres matches the bars' size."""
        if len(f.x) == 0 or len(b.x) == 0:
            return []
        dx = f.x[:, None] - b.x[None, :]
        dy = f.y[:, None] - b.y[None, :]
        d = np.sqrt(dx * dx + dy * dy)  # (np.hypot is several times slower)
        expect = self.spacing_per_sqrt_area * np.sqrt(0.5 * (f.area[:, None] + b.area[None, :]))
        ratio = d / np.maximum(expect, 1e-9)
        ok = (ratio > 0.6) & (ratio < 1.6) & (f.tile[:, None] == b.tile[None, :])
        cost = np.where(ok, np.abs(np.log(np.maximum(ratio, 1e-9))), np.inf)
        # Greedy: the cheapest pair first, then the cheapest of the rest, ... = the finite
        # costs in ascending order (ties in reading order, as argmin), each taken unless
        # one of its bars already is.
        flat = np.flatnonzero(np.isfinite(cost))
        order = flat[np.argsort(cost.ravel()[flat], kind="stable")]
        nb = cost.shape[1]
        used_f, used_b, fi, bj = set(), set(), [], []
        for k in order.tolist():
            i, j = divmod(k, nb)
            if i not in used_f and j not in used_b:
                used_f.add(i)
                used_b.add(j)
                fi.append(i)
                bj.append(j)
        if not fi:
            return []
        af, ab = f.area[fi], b.area[bj]
        # The robot centre between the bars' centres of mass. Perspective makes the nearer
        # bar bigger; the image of the midpoint divides the segment in the ratio
        # w_back / w_front of the homography's depths, and areas scale as w^-3. (The
        # area-weighted centre of mass of both bars is pulled the other way, towards the
        # near bar, by up to ~0.3 px at 2.5 m.)
        rho = (af / ab) ** (1.0 / 3.0)
        x = (f.x[fi] + rho * b.x[bj]) / (1.0 + rho)
        y = (f.y[fi] + rho * b.y[bj]) / (1.0 + rho)
        phi = np.arctan2(-(f.y[fi] - b.y[bj]), f.x[fi] - b.x[bj])
        quality = np.minimum(af, ab) / np.maximum(af, ab)
        size = d[fi, bj] * self.spacing_to_side
        rows = zip(
            x.tolist(), y.tolist(), phi.tolist(), size.tolist(), quality.tolist(), strict=True
        )
        return [Detection(-1, x_, y_, p, s, q, False) for x_, y_, p, s, q in rows]


def detect_obstacles(
    image: np.ndarray,
    hsv_range: HsvRange | Sequence[HsvRange] = OBSTACLE_HSV,
    *,
    min_area_px: float = 30.0,
) -> list[tuple[float, float, float]]:
    """Discs of one colour -> image-plane circles ``(cx, cy, r)`` in px (centroid, and the
    radius of the disc with the same area). Robots in front of a disc shrink it."""
    image = check_image(image)
    if (
        len(hsv_range) == 2
        and len(hsv_range[0]) == 3
        and isinstance(hsv_range[0][0], int | np.integer)
    ):
        ranges = _check_ranges("hsv_range", [hsv_range])  # type: ignore[list-item]
    else:
        ranges = _check_ranges("hsv_range", hsv_range)  # type: ignore[arg-type]
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    mask = _in_ranges(hsv, ranges)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, _, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    for k in range(1, n):
        area = float(stats[k, cv2.CC_STAT_AREA])
        if area >= min_area_px:
            out.append((float(cents[k, 0]), float(cents[k, 1]), math.sqrt(area / math.pi)))
    return out
