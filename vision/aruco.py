"""ArUco markers down to ~10 px a side (``ArucoMarkerDetector``) and square-marker geometry.

``cv2.aruco.ArucoDetector`` finds and decodes the markers (windows enlarged 2x first: markers
are only 10-25 px wide at the default camera). The four corners are then refined by fitting
straight lines to the marker's outer edges (sub-pixel edge points along each edge's normal;
a projected square keeps straight edges), because the corner refinements built into OpenCV
are off by 0.5-1 px on markers this small, and every decode is checked against the marker's
own 36 cells (``verify``), which drops misreads. The centre is the image of the marker
square's centre under the square-to-quad homography (where the diagonals meet) and the
heading is that homography's derivative there; so is the apparent shape (the images of the
marker's two sides at its centre). A marker seen through a mirrored view does
not decode (or decodes as another id): in ``mirror="auto"`` mode the detector reads the
flipped picture as well until one reading has won three full-frame scans, and reports
``mirrored`` from the corner order (counter-clockwise on the picture). ``track(image,
priors)`` follows markers already identified by their predicted corners — edge fit plus bit
check, no decoding — which is the tracker's fast path.

Pure: arrays in, lists out, no I/O and no clock.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import cv2
import numpy as np
from numba import njit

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

_NEXT = np.array([1, 2, 3, 0])
# Centres of a marker's 6 x 6 cells on the unit square, row-major (``verify``).
_CELL_U = (np.arange(36) % 6 + 0.5) / 6.0
_CELL_V = (np.arange(36) // 6 + 0.5) / 6.0
_PREV = np.array([3, 0, 1, 2])


def _square_to_quad(c: np.ndarray) -> tuple[np.ndarray, ...]:
    """Coefficients of the unit square -> quad homography of quads (M, 4, 2), Heckbert's
    closed form: x = (a u + b v + x0) / (g u + h v + 1), y = (d u + e v + y0) / (same).
    A degenerate quad (zero determinant) gets ``g = h = 0`` and is flagged. Returns ``ad, be,
    g, h, p0, degenerate`` (``ad`` = (a, d), ``be`` = (b, e), ``p0`` = (x0, y0), each
    (M, 2): x and y are computed together), one computation for both ``quad_poses`` and
    ``verify`` of a frame's quads."""
    p0, p1, p2, p3 = c[:, 0], c[:, 1], c[:, 2], c[:, 3]  # (M, 2) each: x and y together
    d1, d2, d3 = p1 - p2, p3 - p2, p0 - p1 + p2 - p3
    dx1, dx2, dx3 = d1[:, 0], d2[:, 0], d3[:, 0]
    dy1, dy2, dy3 = d1[:, 1], d2[:, 1], d3[:, 1]
    det = dx1 * dy2 - dx2 * dy1
    with np.errstate(divide="ignore", invalid="ignore"):
        degenerate = det == 0
        g = np.where(degenerate, 0.0, (dx3 * dy2 - dx2 * dy3) / det)
        h = np.where(degenerate, 0.0, (dx1 * dy3 - dx3 * dy1) / det)
    ad = p1 - p0 + g[:, None] * p1  # (a, d)
    be = p3 - p0 + h[:, None] * p3  # (b, e)
    return ad, be, g, h, p0, degenerate


def quad_poses(corners: np.ndarray) -> tuple[np.ndarray, ...]:
    """Image poses of square markers from their corners (M, 4, 2) in marker order (top-left,
    top-right, bottom-right, bottom-left of the printed marker, whose top is the robot's
    front).

    Returns ``x, y, phi, size, mirrored, shape``: the image of the square's centre, the
    coherent heading of the image of the marker's "up" at that centre (both from the
    square-to-quad homography, Heckbert's closed form), sqrt(area), whether the corners run
    counter-clockwise on the picture (each (M,)), and the apparent shape (M, 3) ``sxx, sxy,
    syy`` (px²) of S = J Jᵀ, J the homography's derivative at the centre (its columns: the
    images of the marker's two sides there). sqrt(nᵀ S n) is the marker's extent along the
    unit image direction n: a tilted view foreshortens one axis, which sqrt(area) averages
    away.
    """
    c = np.asarray(corners, np.float64).reshape(-1, 4, 2)
    return _poses(c, _square_to_quad(c))


def _poses(
    c: np.ndarray, coef: tuple[np.ndarray, ...], area: np.ndarray | None = None
) -> tuple[np.ndarray, ...]:
    """``quad_poses`` of quads ``c`` (M, 4, 2) with their ``_square_to_quad`` coefficients
    (and ``_shoelace`` areas, if known). x and y go together through (M, 2) arrays."""
    ad, be, g, h, p0, _ = coef
    w = 0.5 * (g + h) + 1.0  # at the centre u = v = 1/2
    n = 0.5 * (ad + be) + p0  # (nx, ny)
    w1, ww = w[:, None], (w * w)[:, None]
    xy = n / w1
    # Forward is -v (towards the top edge): derivative of the projection w.r.t. v.
    f = -(be * w1 - n * h[:, None]) / ww  # (fx, fy)
    # Across (+u, towards the right edge): derivative w.r.t. u.
    r = (ad * w1 - n * g[:, None]) / ww  # (rx, ry)
    shape = np.empty((len(c), 3))  # sxx, sxy, syy
    shape[:, ::2] = r * r + f * f
    shape[:, 1] = r[:, 0] * r[:, 1] + f[:, 0] * f[:, 1]
    area2 = (_shoelace(c) if area is None else area) * 2.0
    size = np.sqrt(np.abs(area2) / 2.0)
    return xy[:, 0], xy[:, 1], np.arctan2(-f[:, 1], f[:, 0]), size, area2 < 0.0, shape


def quad_pose(
    corners: np.ndarray,
) -> tuple[float, float, float, float, bool, tuple[float, float, float]]:
    """``quad_poses`` for one marker (4, 2)."""
    x, y, phi, size, mirrored, shape = quad_poses(np.asarray(corners)[None])
    sxx, sxy, syy = (float(v) for v in shape[0])
    return float(x[0]), float(y[0]), float(phi[0]), float(size[0]), bool(mirrored[0]), (
        sxx, sxy, syy,
    )  # fmt: skip


def _shoelace(c: np.ndarray) -> np.ndarray:
    """Signed areas of quads (M, 4, 2): positive when the corners run clockwise on the
    picture (y down)."""
    x, y = c[..., 0], c[..., 1]
    return 0.5 * (x * y[..., _NEXT] - x[..., _NEXT] * y).sum(-1)


@functools.lru_cache(maxsize=16)
def _profile_grid(samples: int, steps: int, t_margin: float) -> tuple[np.ndarray, ...]:
    """Positions along an edge (S,) and across it (K,) of the profile samples, and the
    midpoints of the steps across (K - 1,): constants of a refinement, made once."""
    t = np.linspace(t_margin, 1.0 - t_margin, samples)
    u = np.linspace(-1.0, 1.0, steps + 1)
    um = 0.5 * (u[:-1] + u[1:])
    for a in (t, u, um):
        a.flags.writeable = False
    return t, u, um


def _frame(image: np.ndarray) -> np.ndarray:
    """``image`` as the kernels take it: C-contiguous and writeable (numba compiles one
    variant per layout and per read-only flag; ``warm_up`` compiles this one). A view or a
    read-only buffer (rare: frames come from the renderer or ``cv2.imdecode``) is copied."""
    if image.flags.c_contiguous and image.flags.writeable:
        return image
    return np.array(image, order="C")


def refine_corners(
    image: np.ndarray,
    corners: np.ndarray,
    *,
    samples: int = 10,
    widths_cells: Sequence[float] = (0.9, 0.55),
    steps: int = 8,
    cells: int = 6,
    t_margin: float = 0.12,
    max_move: float = 1.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel corners of dark quads on a bright surround, for many quads at once.

    ``corners`` (M, 4, 2) in either orientation, ``image`` BGR. Along each edge, ``samples``
    grey profiles across the edge locate the dark-to-bright step (centroid of the rising
    gradient); a line is fitted to each edge's points and neighbouring lines are intersected.
    Returns the corners and the edge contrast (grey levels, (M,)) of each quad. A quad whose
    refinement moves a corner by more than ``max_move`` px keeps its input corners (a bad
    fit is worse than none). Compiled (``_refine_kernel``): this is the tracker's hot path.
    """
    c0 = np.asarray(corners, np.float64).reshape(-1, 4, 2)
    if len(c0) == 0:
        return c0.copy(), np.zeros(0)
    if len(widths_cells) == 0:  # no pass: nothing measured
        return c0.copy(), np.zeros(len(c0))
    t, u, um = _profile_grid(int(samples), int(steps), float(t_margin))
    out, contrast = np.empty_like(c0), np.empty(len(c0))
    _refine_kernel(
        _frame(image), c0, np.asarray(widths_cells, np.float64), t, u, um,
        float(cells), float(max_move), out, contrast,
    )  # fmt: skip
    return out, contrast


_DICTS = {
    name: getattr(cv2.aruco, name)
    for name in ("DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000")
}


def dictionary_for(marker_ids) -> str:
    """The smallest 4x4 ArUco dictionary holding every id of ``marker_ids``. The predefined
    dictionaries are nested (DICT_4X4_100 begins with DICT_4X4_50's markers), so a fleet
    that grows keeps its printed markers; fewer markers means fewer false decodes."""
    top = max((int(m) for m in marker_ids), default=0)
    for name in _DICTS:
        if top < int(name.rsplit("_", 1)[1]):
            return name
    raise ValueError(f"marker id {top}: the 4x4 ArUco dictionaries hold ids 0..999")


class ArucoMarkerDetector:
    """ArUco markers (default DICT_4X4_50) down to ~10 px a side; see the module docstring.

    Window search (``roi`` given): the windows go into one mosaic, small ones (<=
    ``upscale_below_px``) enlarged ``roi_upscale`` x: markers of 10-12 px then decode
    reliably (about 95 % instead of 65 % at the far side of a 45-degree view) and the
    decoder's corners start closer to the truth. Full-frame search: decode at native
    resolution, then re-read every decoded marker and every undecoded square candidate of
    marker size through the window search, so both paths give the same accuracy and small
    markers missed at native resolution are rescued.

    Mirrored views (``mirror="auto"``): some markers of a mirrored view decode as other ids,
    so the orientation is decided by votes: the first full-frame scans decode both the
    picture and its mirror image and keep the one with more markers; once three scans agree
    the orientation is settled and re-checked every ``recheck_every`` full scans.
    """

    kind = "aruco"
    anonymous = False

    def __init__(
        self,
        dictionary: str = "DICT_4X4_50",
        *,
        mirror: str = "auto",
        refine: bool = True,
        min_side_px: float = 7.0,
        roi_upscale: int = 2,
        upscale_below_px: int = 64,
        marker_ids: Sequence[int] | None = None,
        recheck_every: int = 20,
    ) -> None:
        if dictionary not in _DICTS:
            raise ValueError(f"dictionary: expected one of {sorted(_DICTS)}, got {dictionary!r}")
        if mirror not in ("auto", "never", "always"):
            raise ValueError(f"mirror: expected 'auto', 'never' or 'always', got {mirror!r}")
        if not min_side_px > 0:
            raise ValueError("min_side_px: must be positive")
        if roi_upscale not in (1, 2, 3):
            raise ValueError("roi_upscale: expected 1, 2 or 3")
        if recheck_every < 1:
            raise ValueError("recheck_every: must be >= 1")
        self.dictionary = cv2.aruco.getPredefinedDictionary(_DICTS[dictionary])
        self.mirror = mirror
        self.refine = refine
        self.min_side_px = float(min_side_px)
        self.roi_upscale = int(roi_upscale)
        self.upscale_below_px = int(upscale_below_px)
        self.marker_ids = None if marker_ids is None else frozenset(int(i) for i in marker_ids)
        self.recheck_every = int(recheck_every)
        warm_up()
        # Adaptive-threshold windows (min, max, step) for mosaics, whose markers are ~20-40 px
        # after enlarging: one window is enough there.
        self.mosaic_thresholds = (7, 7, 10)
        self.flipped = mirror == "always"  # current belief about the view
        self.settled = mirror != "auto"
        self._votes = [0, 0]  # full scans won by the unflipped / flipped reading
        self._full_scans = 0
        self._detectors: dict[tuple[int, bool], cv2.aruco.ArucoDetector] = {}
        self._bit_cache: dict[int, np.ndarray] = {}
        self._ids_key: tuple[int, ...] | None = None
        self._ids_bits = np.zeros((0, 36), bool)

    # --- OpenCV --------------------------------------------------------------------------
    def _detector_for(self, img: np.ndarray, mosaic: bool) -> cv2.aruco.ArucoDetector:
        # minMarkerPerimeterRate is relative to the image's larger side: keep the absolute
        # limit (4 * min_side_px) whatever the window or mosaic size.
        key = (max(img.shape[:2]), mosaic)
        det = self._detectors.get(key)
        if det is None:
            p = cv2.aruco.DetectorParameters()
            p.minMarkerPerimeterRate = min(0.9, 4.0 * self.min_side_px / key[0])
            p.maxMarkerPerimeterRate = 4.0
            p.minCornerDistanceRate = 0.05
            p.minDistanceToBorder = 1
            # Default 0.125 of the perimeter: would drop one of two robots side by side (and
            # neighbouring windows of a mosaic).
            p.minMarkerDistanceRate = 0.02
            if mosaic:
                lo, hi, step = self.mosaic_thresholds
                p.adaptiveThreshWinSizeMin = lo
                p.adaptiveThreshWinSizeMax = hi
                p.adaptiveThreshWinSizeStep = step
            else:  # small markers need a small window, large ones a larger one
                p.adaptiveThreshWinSizeMin = 5
                p.adaptiveThreshWinSizeMax = 15
                p.adaptiveThreshWinSizeStep = 10
            p.polygonalApproxAccuracyRate = 0.05
            p.perspectiveRemovePixelPerCell = 6
            p.perspectiveRemoveIgnoredMarginPerCell = 0.15
            p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
            det = self._detectors[key] = cv2.aruco.ArucoDetector(self.dictionary, p)
        return det

    def _find(
        self, gray: np.ndarray, flipped: bool, mosaic: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Corners (marker order, in ``gray``'s pixels), ids and undecoded square
        candidates of ``gray``, decoded from its mirror image if ``flipped``."""
        img = cv2.flip(gray, 1) if flipped else gray
        corners, ids, rejected = self._detector_for(img, mosaic).detectMarkers(img)
        c = np.asarray(corners, np.float64).reshape(-1, 4, 2)
        r = np.asarray(rejected, np.float64).reshape(-1, 4, 2)
        ids = np.zeros(0, int) if ids is None else ids.reshape(-1).astype(int)
        if flipped:  # back to the unflipped picture: x -> W - 1 - x (pixel centres)
            c[..., 0] = gray.shape[1] - 1 - c[..., 0]
            r[..., 0] = gray.shape[1] - 1 - r[..., 0]
        if self.marker_ids is not None and len(ids):
            keep = np.array([i in self.marker_ids for i in ids], bool)
            c, ids = c[keep], ids[keep]
        return c, ids, r

    # --- searches ------------------------------------------------------------------------
    def detect(self, image: np.ndarray, roi: Roi | Sequence[Roi] | None = None) -> list[Detection]:
        image = check_image(image)
        h, w = image.shape[:2]
        rois = as_roi_list(roi, w, h)
        if rois is None:
            return self._detect_full(image)
        corners, ids = self._search_windows(image, rois)
        return self._finish(image, corners, ids)

    def _search_windows(self, image: np.ndarray, rois: list[Roi]) -> tuple[np.ndarray, np.ndarray]:
        if not rois:
            return np.zeros((0, 4, 2)), np.zeros(0, int)
        small = [r for r in rois if max(r[2] - r[0], r[3] - r[1]) <= self.upscale_below_px]
        large = [r for r in rois if max(r[2] - r[0], r[3] - r[1]) > self.upscale_below_px]
        orientations = [self.flipped, not self.flipped] if self.mirror == "auto" else [self.flipped]
        cs, ids = [np.zeros((0, 4, 2))], [np.zeros(0, int)]
        for group, scale in ((small, self.roi_upscale), (large, 1)):
            if not group:
                continue
            mosaic = build_mosaic(image, group, code=cv2.COLOR_BGR2GRAY, scale=scale)
            for flipped in orientations:  # the other reading only when this one finds none
                c, i, _ = self._find(mosaic.image, flipped, mosaic=True)
                if len(i):
                    c, i = _mosaic_to_frame(mosaic, c, i)
                    cs.append(c)
                    ids.append(i)
                    break
        return np.concatenate(cs), np.concatenate(ids)

    def _detect_full(self, image: np.ndarray) -> list[Detection]:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        self._full_scans += 1
        both = not self.settled or self._full_scans % self.recheck_every == 0
        c, ids, rej = self._find(gray, self.flipped)
        if both:
            c2, ids2, rej2 = self._find(gray, not self.flipped)
            if len(ids2) > len(ids):
                self._votes[int(not self.flipped)] += 1
                self.flipped = not self.flipped
                c, ids, rej = c2, ids2, rej2
            elif len(ids) > len(ids2):
                self._votes[int(self.flipped)] += 1
            if self.mirror == "auto" and max(self._votes) >= 3:
                self.settled = True
        h, w = gray.shape
        windows: list[Roi] = []
        queued: list[tuple[float, float, float]] = []
        for quad in np.concatenate([c, rej]):
            side = math.sqrt(abs(float(_shoelace(quad))))
            cx, cy = quad.mean(axis=0)
            if not self.min_side_px - 1.0 <= side <= 2.0 * self.upscale_below_px:
                continue
            if any(math.hypot(cx - ox, cy - oy) < 0.6 * os_ for ox, oy, os_ in queued):
                continue  # inside a marker already queued (the inner squares of markers)
            half = 0.9 * side + 4.0
            queued.append((cx, cy, side))
            windows.append((int(cx - half), int(cy - half), int(cx + half) + 1, int(cy + half) + 1))
        found_c, found_ids = self._search_windows(image, clip_rois(windows, w, h))
        # A marker decoded at native resolution but not re-read in its window keeps its
        # native corners.
        centres = found_c.mean(axis=1) if len(found_c) else np.zeros((0, 2))
        extra = [
            k
            for k, (q, i) in enumerate(zip(c, ids, strict=True))
            if not np.any((found_ids == i) & (np.hypot(*(centres - q.mean(axis=0)).T) < 4.0))
        ]
        if extra:
            found_c = np.concatenate([found_c, c[extra]])
            found_ids = np.concatenate([found_ids, ids[extra]])
        return self._finish(image, found_c, found_ids)

    def _finish(self, image: np.ndarray, corners: np.ndarray, ids: np.ndarray) -> list[Detection]:
        if len(ids) == 0:
            return []
        contrast = np.full(len(ids), 100.0)
        if self.refine:
            corners, contrast = refine_corners(image, corners)
        # The decoder tolerates bit errors; a quad that is not clearly its marker (a misread
        # of texture, a square around a marker) is dropped.
        ok = self.verify(image, corners, ids)
        return dedupe(self._detections(corners[ok], ids[ok], contrast[ok]))

    def _detections(
        self,
        corners: np.ndarray,
        ids: np.ndarray,
        contrast: np.ndarray,
        coef: tuple[np.ndarray, ...] | None = None,
        area: np.ndarray | None = None,
    ) -> list[Detection]:
        """Detections of quads ``corners`` (M, 4, 2); ``coef``, ``area``: their homographies
        and signed areas, if known."""
        c = np.asarray(corners, np.float64).reshape(-1, 4, 2)
        xs, ys, phis, sizes, mirrored, shapes = _poses(
            c, _square_to_quad(c) if coef is None else coef, area
        )
        quality = np.clip(contrast / 80.0, 0.0, 1.0) * np.clip(
            sizes / (2.0 * self.min_side_px), 0.0, 1.0
        )
        # Python scalars in bulk (``tolist``): per-element float() of numpy scalars cost more
        # than the geometry for a frame of 16 markers.
        known = np.isfinite(shapes).all(axis=1).tolist()
        rows = zip(
            ids.tolist(), xs.tolist(), ys.tolist(), phis.tolist(), sizes.tolist(),
            quality.tolist(), mirrored.tolist(), corners, shapes.tolist(), known, strict=True,
        )  # fmt: skip
        return [
            Detection(i, x, y, p, s, q, m, c, tuple(sh) if k else None)
            for i, x, y, p, s, q, m, c, sh, k in rows
            if math.isfinite(x) and math.isfinite(y) and math.isfinite(p)
        ]

    # --- following known markers ---------------------------------------------------------
    def track(
        self, image: np.ndarray, priors: Sequence[tuple[int, np.ndarray]]
    ) -> list[Detection | None]:
        """Follows markers already identified: for each ``(marker_id, corners)`` (corners
        predicted for this frame, marker order), fits the marker's edges near the prediction
        and checks the marker's own bit pattern through the fitted homography. No decoding:
        the cheap path of the tracker. ``None`` where the marker is not (verifiably) there."""
        image = check_image(image)
        if not priors:
            return []
        ids = np.array([int(i) for i, _ in priors])
        try:
            c0 = np.array([c for _, c in priors], np.float64).reshape(len(ids), 4, 2)
        except ValueError:
            raise ValueError("priors: corners must be (4, 2) each") from None
        if not np.all(np.isfinite(c0)):
            raise ValueError("priors: corners must be finite")
        # One narrow pass is enough from a good prediction; quads that still moved go on
        # from where the pass left them, until they settle (at most three passes).
        corners, contrast = refine_corners(image, c0, widths_cells=(0.8,), max_move=3.0)
        todo = np.flatnonzero(~(_moved(corners, c0) <= 0.5))
        for width in (0.6, 0.55):
            if not len(todo):
                break
            start = corners[todo]
            new, con = refine_corners(image, start, widths_cells=(width,), max_move=3.0)
            corners[todo], contrast[todo] = new, con
            todo = todo[~(_moved(new, start) <= 0.5)]
        signed = _shoelace(corners)
        area0, area = np.abs(_shoelace(c0)), np.abs(signed)
        ok = (area > 0.6 * area0) & (area < 1.6 * area0) & (contrast > 20.0)
        ok &= self.verify(image, corners, ids)
        dets = self._detections(corners, ids, contrast, None, signed)
        by_id = {d.marker_id: d for d in dets}
        return [
            by_id.get(i) if good else None
            for i, good in zip(ids.tolist(), ok.tolist(), strict=True)
        ]

    def _bits(self, marker_id: int) -> np.ndarray:
        """(36,) True where the 6 x 6 cells of marker ``marker_id`` are white (row-major)."""
        b = self._bit_cache.get(marker_id)
        if b is None:
            img = cv2.aruco.generateImageMarker(self.dictionary, int(marker_id), 6, borderBits=1)
            b = self._bit_cache[marker_id] = img.reshape(-1) > 127
        return b

    def _bits_of(self, ids: np.ndarray) -> np.ndarray:
        """(M, 36) cell patterns of markers ``ids``, True where white; kept for the frame's
        ids (the tracker checks the same markers frame after frame)."""
        key = tuple(ids.tolist())
        if key != self._ids_key:
            bits = [self._bits(i) for i in key]
            self._ids_key = key
            self._ids_bits = np.stack(bits) if bits else np.zeros((0, 36), bool)
        return self._ids_bits

    def verify(self, image: np.ndarray, corners: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Whether each quad shows its marker: the grey level at every cell centre, mapped
        through the quad's homography, is on the right side of the midpoint between the
        marker's dark and bright cells (at most one wrong cell of 36). A degenerate quad
        (or one mapping a cell to infinity) in the batch: none verified."""
        c = np.ascontiguousarray(corners, np.float64).reshape(-1, 4, 2)
        ok = np.zeros(len(c), bool)
        bits = self._bits_of(ids)
        if len(c) and not _verify_kernel(_frame(image), c, bits, _CELL_U, _CELL_V, ok):
            ok[:] = False
        return ok


def _moved(c: np.ndarray, c0: np.ndarray) -> np.ndarray:
    """How far the farthest corner of each quad (M, 4, 2) moved from ``c0``, px."""
    d = c - c0
    return np.sqrt((d * d).sum(-1)).max(axis=1)  # (np.hypot is several times slower)


def _mosaic_to_frame(
    mosaic: Mosaic, corners: np.ndarray, ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Frame coordinates of quads found in a mosaic. Quads not wholly inside one window (at
    least one mosaic px from its edges: a marker cut by the window) are dropped."""
    tiles = mosaic.tile_of(corners, margin=1.0)  # (M, 4)
    keep = np.all(tiles == tiles[:, :1], axis=1) & (tiles[:, 0] >= 0)
    out = [mosaic.to_frame(int(tiles[k, 0]), corners[k]) for k in np.flatnonzero(keep)]
    if not out:
        return np.zeros((0, 4, 2)), np.zeros(0, int)
    return np.stack(out), ids[keep]


# --- compiled kernels --------------------------------------------------------------------
# The per-quad arithmetic of ``refine_corners`` and ``verify``: a few hundred grey samples per
# quad. As numpy it was ~60 calls per pass whatever the number of quads, and that per-call
# overhead, not arithmetic, was the tracker's cost. ``error_model="numpy"``: a division by
# zero gives inf/nan, as it did vectorised, and the finiteness checks catch it.


@njit(cache=True, inline="always")
def _grey14(b: int, g: int, r: int) -> int:
    """Grey level x 2**14 of a BGR pixel, cv2.COLOR_BGR2GRAY's weights in integers (as
    OpenCV's own conversion; 1e-4 from the float weights): integer arithmetic per pixel and
    one conversion to float per sample instead of three."""
    return 1868 * np.int32(b) + 9617 * np.int32(g) + 4899 * np.int32(r)


@njit(cache=True, inline="always")
def _gray_at(image: np.ndarray, x: float, y: float) -> float:
    """Bilinear grey level (``_grey14``) of a BGR uint8 image at (x, y), pixel
    centres at integers, edges replicated: ``cv2.remap`` with BORDER_REPLICATE, without its
    1/32 px quantisation of the position and its rounding to uint8."""
    h, w = image.shape[0], image.shape[1]
    fx0, fy0 = math.floor(x), math.floor(y)
    fx, fy = x - fx0, y - fy0
    x0, y0 = int(fx0), int(fy0)
    xa, xb = min(max(x0, 0), w - 1), min(max(x0 + 1, 0), w - 1)
    ya, yb = min(max(y0, 0), h - 1), min(max(y0 + 1, 0), h - 1)
    ga = _grey14(image[ya, xa, 0], image[ya, xa, 1], image[ya, xa, 2])
    gb = _grey14(image[ya, xb, 0], image[ya, xb, 1], image[ya, xb, 2])
    gc = _grey14(image[yb, xa, 0], image[yb, xa, 1], image[yb, xa, 2])
    gd = _grey14(image[yb, xb, 0], image[yb, xb, 1], image[yb, xb, 2])
    top = ga + (gb - ga) * fx
    return (top + (gc + (gd - gc) * fx - top) * fy) * (1.0 / 16384.0)


@njit(cache=True, inline="always")
def _gray_inside(flat: np.ndarray, row: int, x: float, y: float) -> float:
    """``_gray_at`` for (x, y) known to be at least one pixel inside the image (no edge
    handling: most samples are), ``flat`` the image's bytes, ``row`` its bytes per row."""
    x0, y0 = int(x), int(y)  # trunc = floor: non-negative here
    fx, fy = x - x0, y - y0
    i = y0 * row + 3 * x0
    j = i + row
    ga = _grey14(flat[i], flat[i + 1], flat[i + 2])
    gb = _grey14(flat[i + 3], flat[i + 4], flat[i + 5])
    gc = _grey14(flat[j], flat[j + 1], flat[j + 2])
    gd = _grey14(flat[j + 3], flat[j + 4], flat[j + 5])
    top = ga + (gb - ga) * fx
    return (top + (gc + (gd - gc) * fx - top) * fy) * (1.0 / 16384.0)


@njit(cache=True, nogil=True)
def _touch(image: np.ndarray, quads: np.ndarray, margin: float) -> int:
    """Reads one byte per cache line of every quad's box (``margin`` px around it) and
    returns their sum (so that the reads stay). A frame fresh from the camera is not in
    the cache; these loads are independent of each other, so the memory system serves
    many at once, where the bilinear samples' own loads would come a few at a time."""
    h, w = image.shape[0], image.shape[1]
    flat, row = image.reshape(-1), 3 * w
    total = 0
    for m in range(quads.shape[0]):
        x0, x1 = quads[m, 0, 0], quads[m, 0, 0]
        y0, y1 = quads[m, 0, 1], quads[m, 0, 1]
        for k in range(1, 4):
            x0, x1 = min(x0, quads[m, k, 0]), max(x1, quads[m, k, 0])
            y0, y1 = min(y0, quads[m, k, 1]), max(y1, quads[m, k, 1])
        if not (
            math.isfinite(x0) and math.isfinite(x1) and math.isfinite(y0) and math.isfinite(y1)
        ):
            continue
        c0 = 3 * min(max(int(x0 - margin), 0), w - 1)
        c1 = 3 * min(max(int(x1 + margin) + 1, 0), w - 1)
        for y in range(min(max(int(y0 - margin), 0), h - 1), min(max(int(y1 + margin) + 1, 0), h)):
            for i in range(y * row + c0, y * row + c1 + 1, 64):
                total += flat[i]
    return total


@njit(cache=True, nogil=True, error_model="numpy")
def _refine_kernel(
    image: np.ndarray,
    c0: np.ndarray,
    widths: np.ndarray,
    t: np.ndarray,
    u: np.ndarray,
    um: np.ndarray,
    cells: float,
    max_move: float,
    out: np.ndarray,
    contrast: np.ndarray,
) -> int:
    """``refine_corners`` of quads ``c0`` (M, 4, 2) into ``out`` (M, 4, 2) and ``contrast``
    (M,): per quad, per pass (``widths``), per edge, ``len(t)`` profiles of ``len(u)`` samples
    across the edge; the rising-gradient centroid of each profile is an edge point, a line is
    fitted to each edge's points (principal axis) and neighbouring lines are intersected."""
    n_s, n_u = t.shape[0], u.shape[0]
    prof = np.empty((4, n_s, n_u))
    ex, ey = np.empty(n_s), np.empty(n_s)
    lx, ly, lc = np.empty(4), np.empty(4), np.empty(4)
    c, new = np.empty((4, 2)), np.empty((4, 2))
    flat, row = image.reshape(-1), 3 * image.shape[1]
    reach = 2.0 * max(abs(u[0]), abs(u[-1]))  # px beyond the quad a sample may fall
    touched = _touch(image, c0, reach + 2.0)
    for m in range(c0.shape[0]):
        area = 0.0
        for k in range(4):
            j = (k + 1) % 4
            area += c0[m, k, 0] * c0[m, j, 1] - c0[m, j, 0] * c0[m, k, 1]
            c[k, 0], c[k, 1] = c0[m, k, 0], c0[m, k, 1]
        side = math.sqrt(abs(0.5 * area))
        for width in widths:
            half = min(max(width * side / cells, 0.9), 2.0)
            mx = 0.25 * (c[0, 0] + c[1, 0] + c[2, 0] + c[3, 0])
            my = 0.25 * (c[0, 1] + c[1, 1] + c[2, 1] + c[3, 1])
            min_wsum = np.inf
            # Quads well inside the image (most): samples need no edge handling.
            inside = min(c[0, 0], c[1, 0], c[2, 0], c[3, 0]) - reach >= 1.0
            inside &= min(c[0, 1], c[1, 1], c[2, 1], c[3, 1]) - reach >= 1.0
            inside &= max(c[0, 0], c[1, 0], c[2, 0], c[3, 0]) + reach <= image.shape[1] - 2.0
            inside &= max(c[0, 1], c[1, 1], c[2, 1], c[3, 1]) + reach <= image.shape[0] - 2.0
            for k in range(4):
                ax, ay = c[k, 0], c[k, 1]
                dx, dy = c[(k + 1) % 4, 0] - ax, c[(k + 1) % 4, 1] - ay
                inv = 1.0 / max(math.hypot(dx, dy), 1e-9)
                nx, ny = dy * inv, -dx * inv
                if (ax + 0.5 * dx - mx) * nx + (ay + 0.5 * dy - my) * ny < 0.0:
                    nx, ny = -nx, -ny  # pointing outwards
                sx = sy = 0.0
                for s in range(n_s):
                    bx, by = ax + dx * t[s], ay + dy * t[s]
                    for j in range(n_u):
                        o = half * u[j]
                        px, py = bx + o * nx, by + o * ny
                        if inside:
                            prof[k, s, j] = _gray_inside(flat, row, px, py)
                        else:
                            prof[k, s, j] = _gray_at(image, px, py)
                    wsum = wu = 0.0
                    for j in range(n_u - 1):
                        g = prof[k, s, j + 1] - prof[k, s, j]
                        if g > 0.0:
                            wsum += g
                            wu += g * um[j]
                    min_wsum = min(min_wsum, wsum)
                    off = wu / max(wsum, 1e-9) * half
                    ex[s], ey[s] = bx + off * nx, by + off * ny
                    sx += ex[s]
                    sy += ey[s]
                sx /= n_s
                sy /= n_s
                sxx = syy = sxy = 0.0
                for s in range(n_s):
                    qx, qy = ex[s] - sx, ey[s] - sy
                    sxx += qx * qx
                    syy += qy * qy
                    sxy += qx * qy
                ang = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
                lx[k], ly[k] = -math.sin(ang), math.cos(ang)  # normal of the principal axis
                lc[k] = -(lx[k] * sx + ly[k] * sy)
            ok = min_wsum > 0.0
            for k in range(4):  # corner k: where edge k - 1 meets edge k
                p = (k + 3) % 4
                den = 1.0 / (lx[p] * ly[k] - ly[p] * lx[k])
                new[k, 0] = (ly[p] * lc[k] - lc[p] * ly[k]) * den
                new[k, 1] = (lc[p] * lx[k] - lx[p] * lc[k]) * den
                ok &= math.isfinite(new[k, 0]) and math.isfinite(new[k, 1])
            if ok:
                c[:] = new
        rise = 0.0
        for k in range(4):
            for s in range(n_s):
                rise += prof[k, s, n_u - 2] + prof[k, s, n_u - 1] - prof[k, s, 0] - prof[k, s, 1]
        contrast[m] = 0.5 * rise / (4 * n_s)
        moved = 0.0
        for k in range(4):
            moved = max(moved, math.hypot(c[k, 0] - c0[m, k, 0], c[k, 1] - c0[m, k, 1]))
        keep = moved <= max_move  # False for nan: a bad fit is worse than none
        for k in range(4):
            out[m, k, 0] = c[k, 0] if keep else c0[m, k, 0]
            out[m, k, 1] = c[k, 1] if keep else c0[m, k, 1]
    return touched


@njit(cache=True, nogil=True, error_model="numpy")
def _verify_kernel(
    image: np.ndarray,
    corners: np.ndarray,
    white: np.ndarray,
    cell_u: np.ndarray,
    cell_v: np.ndarray,
    ok: np.ndarray,
) -> bool:
    """``verify`` into ``ok`` (M,): the grey level at each cell centre (``cell_u``,
    ``cell_v`` on the unit square), mapped through the quad's square-to-quad homography
    (Heckbert's closed form, as ``_square_to_quad``), on the side of its marker's cell
    (``white`` (M, 36)) of the midpoint between the bright and dark cells' means, at most
    one cell wrong, a contrast above 10. Returns False if a quad is degenerate or maps a
    cell off the finite plane (the caller then verifies none, as before)."""
    n_c = cell_u.shape[0]
    vals = np.empty(n_c)
    for m in range(corners.shape[0]):
        x0, y0 = corners[m, 0, 0], corners[m, 0, 1]
        x1, y1 = corners[m, 1, 0], corners[m, 1, 1]
        x2, y2 = corners[m, 2, 0], corners[m, 2, 1]
        x3, y3 = corners[m, 3, 0], corners[m, 3, 1]
        dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
        dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
        det = dx1 * dy2 - dx2 * dy1
        if det == 0.0:
            return False
        g = (dx3 * dy2 - dx2 * dy3) / det
        h = (dx1 * dy3 - dx3 * dy1) / det
        a, d = x1 - x0 + g * x1, y1 - y0 + g * y1
        b, e = x3 - x0 + h * x3, y3 - y0 + h * y3
        sw = sd = 0.0
        nw = 0
        for j in range(n_c):
            w = g * cell_u[j] + h * cell_v[j] + 1.0
            px = (a * cell_u[j] + b * cell_v[j] + x0) / w
            py = (d * cell_u[j] + e * cell_v[j] + y0) / w
            if not (math.isfinite(px) and math.isfinite(py)):
                return False
            vals[j] = _gray_at(image, px, py)
            if white[m, j]:
                sw += vals[j]
                nw += 1
            else:
                sd += vals[j]
        mean_w, mean_d = sw / max(nw, 1), sd / max(n_c - nw, 1)
        thr = 0.5 * (mean_w + mean_d)
        wrong = 0
        for j in range(n_c):
            wrong += (vals[j] > thr) != white[m, j]
        ok[m] = wrong <= 1 and mean_w - mean_d > 10.0
    return True


_warm = False


def warm_up() -> None:
    """Loads the kernels' machine code (compiles it the first time on a machine: seconds),
    so that no frame pays for it; once per process, from the detector's constructor."""
    global _warm
    if _warm:
        return
    image = np.full((8, 8, 3), 128, np.uint8)
    quad = np.array([[[2.0, 2.0], [5.0, 2.0], [5.0, 5.0], [2.0, 5.0]]])
    refine_corners(image, quad)
    _verify_kernel(image, quad, np.zeros((1, 36), bool), _CELL_U, _CELL_V, np.zeros(1, bool))
    _warm = True
