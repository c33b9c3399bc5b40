"""What the simulated camera sees: robots with markers on a textured, unevenly lit floor.

The renderer draws through the same pinhole model as the ground truth (``sim.camera``), so a
detector's error against ``PinholeCamera(geometry, plane_z=marker_height_m).project_pose`` is
the detector's own. Everything costly is done once at construction (floor texture and its
lighting, marker patches, a bank of sensor noise); a frame is a copy of the floor, a few
convex polygons and one small perspective warp per robot, and a random window of the noise
bank. Edges are anti-aliased by supersampling each robot's top face (warp at ``supersample``
times the resolution, then box-filter down), which is what sub-pixel detection relies on;
the warp reads the marker patch resampled to about one texel per supersample (along the
face's most foreshortened side), so bilinear interpolation fills in between supersamples:
3 a side give the detectors the accuracy 4 from the full patch gave, for 9/16 of the
warped pixels (edges a little softer).
The fleet's geometry (projections, boxes, homographies, lighting) is computed for all robots
at once; per robot only OpenCV calls and one compiled compositing pass remain, which release
the GIL while they run (the renderer shares its process with vision and the controllers).

Pure: numpy, OpenCV and numba on arrays, time is an argument, randomness from a seeded Generator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from sim.camera import CameraGeometry, PinholeCamera

STYLES = ("aruco", "colorbars")


@dataclass(frozen=True, slots=True)
class RenderStyle:
    """Looks of the scene; every length in metres, colours BGR."""

    style: str = "aruco"  # "aruco" | "colorbars"
    dictionary: str = "DICT_4X4_50"  # ArUco dictionary of the markers
    marker_side_m: float = 0.08  # ArUco side incl. its black border; colour-bar square side
    marker_height_m: float = 0.05  # top face of the body, where the marker lies
    body_size_m: float = 0.10  # side of a square body, diameter of a disc body
    body_shape: str = "square"  # "square" | "disc"
    body_bgr: tuple[int, int, int] = (60, 60, 70)
    top_bgr: tuple[int, int, int] = (235, 235, 235)  # marker paper / top plate
    front_bgr: tuple[int, int, int] = (40, 40, 210)  # colour bars: red at the front
    back_bgr: tuple[int, int, int] = (200, 110, 20)  # and blue at the back
    bar_length_frac: float = 0.8  # bar length across the robot, fraction of marker side
    obstacle_bgr: tuple[int, int, int] = (50, 160, 40)  # green discs
    noise_std: float = 2.0  # sensor noise, grey levels
    exposure_s: float = 0.0  # > 0: motion blur over this exposure time
    supersample: int = 3  # supersamples a side per pixel (module docstring)

    def __post_init__(self) -> None:
        if self.style not in STYLES:
            raise ValueError(f"style: expected one of {STYLES}, got {self.style!r}")
        if not self.dictionary.startswith("DICT_4X4_") or not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(
                f"dictionary: expected a DICT_4X4_* ArUco dictionary, got {self.dictionary!r}"
            )
        if self.body_shape not in ("square", "disc"):
            raise ValueError(f"body_shape: expected 'square' or 'disc', got {self.body_shape!r}")
        room = self.body_size_m / (np.sqrt(2.0) if self.body_shape == "disc" else 1.0)
        if not 0.0 < self.marker_side_m <= room:
            raise ValueError("marker_side_m: must be positive and fit on the body's top")
        if self.marker_height_m < 0.0:
            raise ValueError("marker_height_m: must be >= 0")
        if self.noise_std < 0.0 or self.exposure_s < 0.0:
            raise ValueError("noise_std, exposure_s: must be >= 0")
        if not 1 <= self.supersample <= 8:
            raise ValueError("supersample: must be in 1..8")


# Pixels per cell of the pre-rendered marker patches (the warp only ever shrinks them).
_PATCH_CELL_PX = 16


def marker_patch(marker_id: int, style: RenderStyle) -> np.ndarray:
    """Premultiplied BGRA image of a robot's top face, front (robot +x) at the top.

    The top face is ``body_size_m`` square (the paper around the marker is the white quiet
    zone ArUco needs); the marker proper is ``marker_side_m`` in its middle.
    """
    cells = 6  # DICT_4X4: 4 data bits + 1 border bit each side
    px_per_m = cells * _PATCH_CELL_PX / style.marker_side_m
    side = round(style.body_size_m * px_per_m)
    patch = np.empty((side, side, 4), np.uint8)
    patch[..., :3] = style.top_bgr
    patch[..., 3] = 255
    m = cells * _PATCH_CELL_PX
    o = (side - m) // 2
    if style.style == "aruco":
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, style.dictionary))
        img = cv2.aruco.generateImageMarker(d, int(marker_id), m, borderBits=1)
        dark = img < 128
        paper = np.array(style.top_bgr, np.uint8)
        block = np.where(dark[..., None], np.uint8(20), paper[None, None, :])
        patch[o : o + m, o : o + m, :3] = block
    else:
        # Front bar in the front third of the marker square, back bar in the back third.
        third = m // 3
        margin = round(m * (1.0 - style.bar_length_frac) / 2.0)  # symmetric about the axis
        c0, bl = o + margin, m - 2 * margin
        patch[o : o + third, c0 : c0 + bl, :3] = style.front_bgr
        patch[o + m - third : o + m, c0 : c0 + bl, :3] = style.back_bgr
    if style.body_shape == "disc":
        yy, xx = np.mgrid[0:side, 0:side]
        r = side / 2.0
        outside = (xx + 0.5 - r) ** 2 + (yy + 0.5 - r) ** 2 > r * r
        patch[outside] = 0  # premultiplied alpha: transparent texels carry no colour
    return patch


# Resampled patches: side / 2**(l / _LEVELS_PER_OCTAVE) texels, down to _SMALLEST_LEVEL_PX.
_LEVELS_PER_OCTAVE = 4
_SMALLEST_LEVEL_PX = 12


def _level_sides(side: int) -> list[int]:
    """Sides (texels) of a patch's resampled levels, the full patch first."""
    sides, level = [side], 1
    while (s := round(side / 2.0 ** (level / _LEVELS_PER_OCTAVE))) >= _SMALLEST_LEVEL_PX:
        if s < sides[-1]:
            sides.append(s)
        level += 1
    return sides


@njit(cache=True, nogil=True, boundscheck=False)
def _composite(dst: np.ndarray, warped: np.ndarray, ss: int, gain: float) -> None:
    """``dst`` (uint8 BGR, in place) under the premultiplied BGRA ``warped`` (``ss`` times
    ``dst``'s size a side) box-filtered down and lit by ``gain``: dst * (1 - alpha) +
    patch * gain. One pass, no temporaries but a row of sums, no GIL; the same integers as
    the OpenCV calls it replaced (cv2.resize INTER_AREA: the mean of ss x ss, rounded half
    up for ss = 2 and half to even otherwise; then cv2.multiply and cv2.addWeighted in
    float32, half to even). OpenCV's area resize has a fast path for halving only."""
    g = np.float32(gain)
    scale = np.float32(1.0 / 255.0)
    inv_n = np.float32(1.0 / (ss * ss))
    row = warped.shape[1] * 4
    flat = warped.reshape(-1)
    sums = np.empty(row, np.int32)  # a row of supersamples, summed over ss rows
    px = np.empty(4, np.float32)
    for y in range(dst.shape[0]):
        first = flat[y * ss * row : (y * ss + 1) * row]
        for i in range(row):
            sums[i] = first[i]
        for sy in range(1, ss):
            more = flat[(y * ss + sy) * row : (y * ss + sy + 1) * row]
            for i in range(row):  # contiguous: vectorised
                sums[i] += more[i]
        for x in range(dst.shape[1]):
            for c in range(4):
                acc = 0
                for sx in range(ss):
                    acc += sums[(x * ss + sx) * 4 + c]
                if ss == 2:
                    px[c] = (acc + 2) // 4
                else:
                    px[c] = np.rint(np.float32(acc) * inv_n)
            keep = np.float32(255.0) - px[3]
            for c in range(3):
                v = np.float32(np.float32(dst[y, x, c]) * keep * scale)
                v = np.float32(v + px[c] * g)
                dst[y, x, c] = min(max(np.rint(v), np.float32(0.0)), np.float32(255.0))


def _floor_texture(rng: np.random.Generator, size_px: int) -> np.ndarray:
    """Concrete-like grey with a faint warm tint and tile joints (low saturation, no dark
    squares that could pass for markers)."""
    small = rng.normal(0.0, 1.0, (size_px // 16, size_px // 16)).astype(np.float32)
    mid = rng.normal(0.0, 1.0, (size_px // 4, size_px // 4)).astype(np.float32)
    fine = rng.normal(0.0, 1.0, (size_px, size_px)).astype(np.float32)
    tex = (
        cv2.resize(small, (size_px, size_px), interpolation=cv2.INTER_CUBIC) * 10.0
        + cv2.resize(mid, (size_px, size_px), interpolation=cv2.INTER_LINEAR) * 5.0
        + fine * 3.0
        + 150.0
    )
    tile = size_px // 8
    tex[::tile, :] -= 25.0
    tex[:, ::tile] -= 25.0
    bgr = np.stack([tex * 0.95, tex * 1.0, tex * 1.06], axis=-1)
    return np.clip(bgr, 0, 255).astype(np.uint8)


def _lighting(width: int, height: int) -> np.ndarray:
    """Multiplicative gain (H, W): a lamp off-centre, vignetting, a gradient (0.6..1.15)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    xn, yn = xx / width - 0.5, yy / height - 0.5
    lamp = np.exp(-((xn - 0.18) ** 2 + (yn + 0.12) ** 2) / 0.08)
    vignette = 1.0 - 0.35 * (xn**2 + yn**2)
    gain = (0.72 + 0.35 * lamp - 0.12 * xn) * vignette
    return np.clip(gain, 0.55, 1.2).astype(np.float32)


class FrameRenderer:
    """Renders camera frames of robots (poses on the floor) and image-plane obstacle discs."""

    def __init__(
        self,
        geometry: CameraGeometry,
        style: RenderStyle | str = "aruco",
        *,
        rng: np.random.Generator | None = None,
        seed: int = 0,
        floor_extent_m: float = 12.0,
        **style_overrides: object,
    ) -> None:
        if isinstance(style, str):
            style = RenderStyle(style=style, **style_overrides)  # type: ignore[arg-type]
        elif style_overrides:
            raise TypeError("pass style overrides only with a style name")
        self.geometry = geometry
        self.style = style
        self.width, self.height = geometry.width, geometry.height
        self.rng = rng if rng is not None else np.random.default_rng(seed)
        self.camera = PinholeCamera(geometry)  # floor plane, for the texture
        self.marker_camera = PinholeCamera(geometry, plane_z=style.marker_height_m)
        self._patches: dict[int, list[np.ndarray]] = {}
        warm_up()
        self._discs: dict[tuple[float, float, float], tuple | None] = {}
        self._gain = _lighting(self.width, self.height)
        self._base = self._render_floor(floor_extent_m)
        pad = 64
        self._pad = pad
        if style.noise_std > 0.0:
            n = self.rng.normal(0.0, style.noise_std, (self.height + pad, self.width + pad, 3))
            n = np.rint(n).clip(-255, 255)
            self._noise_pos = np.clip(n, 0, 255).astype(np.uint8)
            self._noise_neg = np.clip(-n, 0, 255).astype(np.uint8)
        self._prev: tuple[float, np.ndarray] | None = None
        half = style.body_size_m / 2.0
        if style.body_shape == "square":
            ring = np.array([[half, half], [-half, half], [-half, -half], [half, -half]])
        else:
            a = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
            ring = half * np.stack([np.cos(a), np.sin(a)], axis=-1)
        self._ring = ring  # body outline, robot frame (x forward, y left)
        # Top-face corners (robot frame) in patch order: front-left, front-right,
        # back-right, back-left = patch top-left, top-right, bottom-right, bottom-left.
        self._top = np.array([[half, half], [half, -half], [-half, -half], [-half, half]])
        # Patch texel (column, row, 1) -> robot frame (x, y, 1), texel centres at +0.5: the
        # patch's outer corners are the top face's corners in the order above. One matrix
        # per resampled level of the patch (``_patch``).
        self._patch_px = marker_patch(0, style).shape[0]
        self._sides = np.array(_level_sides(self._patch_px))
        self._texel_to_robot = np.empty((len(self._sides), 3, 3))
        for level, side in enumerate(self._sides.tolist()):
            k = style.body_size_m / side
            self._texel_to_robot[level] = [
                [0.0, -k, half - 0.5 * k], [-k, 0.0, half - 0.5 * k], [0.0, 0.0, 1.0]
            ]  # fmt: skip

    # --- one-off -------------------------------------------------------------------------
    def _render_floor(self, extent_m: float) -> np.ndarray:
        size_px = 2048
        tex = _floor_texture(self.rng, size_px)
        s = size_px / extent_m  # texture px per metre, texture centred on the origin
        tex_from_floor = np.array(
            [[s, 0.0, size_px / 2.0], [0.0, -s, size_px / 2.0], [0.0, 0.0, 1.0]]
        )
        img_from_tex = self.camera.H @ np.linalg.inv(tex_from_floor)
        floor = cv2.warpPerspective(
            tex,
            img_from_tex,
            (self.width, self.height),
            flags=cv2.INTER_AREA,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(110, 110, 110),
        )
        return np.clip(floor.astype(np.float32) * self._gain[..., None], 0, 255).astype(np.uint8)

    def _patch(self, marker_id: int) -> list[np.ndarray]:
        """The marker's patch and its resampled levels (``_level_sides``; area-averaged:
        premultiplied colours average right)."""
        p = self._patches.get(marker_id)
        if p is None:
            full = marker_patch(marker_id, self.style)
            p = [full] + [
                cv2.resize(full, (side, side), interpolation=cv2.INTER_AREA)
                for side in self._sides[1:].tolist()
            ]
            self._patches[marker_id] = p
        return p

    @property
    def floor(self) -> np.ndarray:
        """The empty, lit floor (read-only view), e.g. as a detector background."""
        v = self._base.view()
        v.flags.writeable = False
        return v

    # --- per frame -----------------------------------------------------------------------
    def render(
        self,
        x: Sequence[float] | np.ndarray,
        y: Sequence[float] | np.ndarray,
        theta: Sequence[float] | np.ndarray,
        marker_ids: Sequence[int] | np.ndarray,
        obstacles_px: Sequence[tuple[float, float, float]] = (),
        t: float = 0.0,
    ) -> np.ndarray:
        """One BGR uint8 frame (height, width, 3) of robots at floor poses (m, m, rad).

        ``t`` (s) only matters for motion blur, which needs the previous call's poses.
        """
        x = np.atleast_1d(np.asarray(x, float))
        y = np.atleast_1d(np.asarray(y, float))
        theta = np.atleast_1d(np.asarray(theta, float))
        ids = np.atleast_1d(np.asarray(marker_ids, int))
        if not (x.shape == y.shape == theta.shape == ids.shape) or x.ndim != 1:
            raise ValueError("x, y, theta, marker_ids: expected equal-length 1-D sequences")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(np.isfinite(theta))):
            raise ValueError("x, y, theta: must be finite")
        img = self._base.copy()
        st = self.style
        for disc in obstacles_px:
            self._draw_disc(img, *disc)
        if len(x):
            self._draw_robots(img, x, y, theta, ids, self._image_velocities(x, y, theta, t))
        if st.noise_std > 0.0:
            ox, oy = self.rng.integers(0, self._pad, 2)
            sl = (slice(oy, oy + self.height), slice(ox, ox + self.width))
            cv2.add(img, self._noise_pos[sl], dst=img)
            cv2.subtract(img, self._noise_neg[sl], dst=img)
        return img

    def _draw_disc(self, img: np.ndarray, cx: float, cy: float, r: float) -> None:
        """A flat disc, anti-aliased by pixel coverage (1-px ramp across the rim), so its
        area is right to a fraction of a pixel (cv2.circle's LINE_AA draws ~0.5 px wide).
        Obstacles stand still: each disc's coverage is computed once, then composited with
        two OpenCV calls a frame."""
        key = (cx, cy, r)
        disc = self._discs.get(key)
        if disc is None:
            if len(self._discs) >= 256:  # moving obstacles: keep the cache bounded
                self._discs.clear()
            disc = self._discs[key] = self._disc(cx, cy, r)
        if disc is not None:
            y0, y1, x0, x1, keep, paint = disc
            roi = img[y0:y1, x0:x1]
            under = cv2.multiply(roi, keep, dtype=cv2.CV_32F)
            cv2.add(under, paint, dst=roi, dtype=cv2.CV_8U)

    def _disc(self, cx: float, cy: float, r: float) -> tuple | None:
        """``_draw_disc``'s box and its (1 - coverage), colour x coverage (float32 BGR)."""
        if not (np.isfinite(cx) and np.isfinite(cy) and np.isfinite(r)) or r <= 0.0:
            raise ValueError("obstacles_px: expected finite (cx, cy, r) with r > 0")
        x0, y0 = max(int(cx - r - 2), 0), max(int(cy - r - 2), 0)
        x1, y1 = min(int(cx + r + 3), self.width), min(int(cy + r + 3), self.height)
        if x1 <= x0 or y1 <= y0:
            return None
        yy, xx = np.mgrid[y0:y1, x0:x1]
        cover = np.clip(r - np.hypot(xx - cx, yy - cy) + 0.5, 0.0, 1.0)[..., None]
        color = np.array(self.style.obstacle_bgr, np.float32) * self._gain_at(cx, cy)
        keep = np.repeat(1.0 - cover, 3, axis=-1).astype(np.float32)
        return y0, y1, x0, x1, keep, (color * cover).astype(np.float32)

    def _image_velocities(
        self, x: np.ndarray, y: np.ndarray, theta: np.ndarray, t: float
    ) -> np.ndarray:
        """Image displacement (px) of each robot during the exposure (zeros without blur)."""
        uv = self.marker_camera.project(np.stack([x, y], axis=-1))
        out = np.zeros_like(uv)
        if self.style.exposure_s > 0.0 and self._prev is not None:
            t0, uv0 = self._prev
            if uv0.shape == uv.shape and t > t0:
                out = (uv - uv0) * (self.style.exposure_s / (t - t0))
        self._prev = (t, uv)
        return out

    def _gain_at(self, u: float, v: float) -> float:
        iu = min(max(int(u), 0), self.width - 1)
        iv = min(max(int(v), 0), self.height - 1)
        return float(self._gain[iv, iu])

    def _draw_robots(
        self,
        img: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        theta: np.ndarray,
        ids: np.ndarray,
        blur: np.ndarray,
    ) -> None:
        """Every robot, far ones first: the geometry of the whole fleet in a few array
        operations (one projection, one batch of homographies), then per robot only OpenCV
        calls (which release the GIL) on its small region of interest."""
        st = self.style
        ss = st.supersample
        n, k = len(x), len(self._ring)
        c, s = np.cos(theta), np.sin(theta)
        rot = np.empty((n, 2, 2))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
        xy = np.stack([x, y], axis=-1)
        # Points per robot: body ring on the floor, ring at the top, top-face corners, centre.
        local = np.concatenate([self._ring, self._ring, self._top, np.zeros((1, 2))])
        pts = np.empty((n, len(local), 3))
        pts[..., :2] = local @ rot.transpose(0, 2, 1) + xy[:, None, :]
        pts[..., 2] = st.marker_height_m
        pts[:, :k, 2] = 0.0
        uv, depth = self.marker_camera.project_3d(pts)
        body, top = uv[:, : 2 * k], uv[:, 2 * k : 2 * k + 4]
        visible = np.all(depth[:, : 2 * k] > 0.0, axis=1)
        spread = np.ceil(np.abs(blur)).astype(int)
        lo = np.floor(body.min(axis=1)).astype(int) - 2 - spread
        hi = np.ceil(body.max(axis=1)).astype(int) + 3 + spread
        size = np.array([self.width, self.height])
        b0, b1 = np.maximum(lo, 0), np.minimum(hi, size)
        edges = np.linalg.norm(top - np.roll(top, 1, axis=1), axis=-1)
        sides = edges.max(axis=1)
        # Patch level: the one whose texels come closest to the supersample spacing along
        # the face's shortest projected side (the direction squeezed most: as mipmapping
        # picks its level, so no direction has texels finer than the supersamples). Then
        # bilinear interpolation between texels is a tent as wide as the spacing, and the
        # supersamples of a pixel add up to its coverage without locking edges to the
        # supersample grid. Warping costs per output pixel, whatever the level.
        want = ss * np.maximum(edges.min(axis=1), 1e-9)  # patch side: a texel a supersample
        level = np.abs(np.log(self._sides[None, :] / want[:, None])).argmin(axis=1)
        # The top face's own box, inside the body's: only there is the patch warped and
        # composited. A pixel gets coverage if one of its supersamples (the outermost 0.5/ss
        # inside its edge) falls within bilinear reach of the quad: half a texel, bounded
        # here by a whole one (the longest projected side over the level's texels).
        reach = sides / self._sides[level]
        margin = (0.5 - 0.5 / ss + reach + 1.0 / 16.0)[:, None]
        t0 = np.clip(np.floor(top.min(axis=1) - margin).astype(int), b0, b1)
        t1 = np.clip(np.floor(top.max(axis=1) + margin).astype(int) + 1, t0, b1)
        mean = body.mean(axis=1)
        iu = np.clip(np.trunc(mean[:, 0]), 0, self.width - 1).astype(int)
        iv = np.clip(np.trunc(mean[:, 1]), 0, self.height - 1).astype(int)
        gain = self._gain[iv, iu].astype(float)
        colour = (gain[:, None] * np.asarray(st.body_bgr, float)).tolist()
        hull_pts = np.round((body - b0[:, None, :]) * 16).astype(np.int32)
        # Patch texel -> supersampled top-face box: box scale o image from plane o robot pose
        # o patch-to-robot (the same homography the four projected corners define).
        pose = np.zeros((n, 3, 3))
        pose[:, :2, :2], pose[:, :2, 2], pose[:, 2, 2] = rot, xy, 1.0
        box = np.zeros((n, 3, 3))
        box[:, 0, 0] = box[:, 1, 1] = ss
        box[:, :2, 2] = (0.5 - t0) * ss - 0.5
        box[:, 2, 2] = 1.0
        warp = box @ self.marker_camera.H @ pose @ self._texel_to_robot[level]
        # Python scalars in bulk: the loop below indexes lists, not arrays.
        blurred = np.any(np.abs(blur) > 0.25, axis=1).tolist()
        visible, gains, markers = visible.tolist(), gain.tolist(), ids.tolist()
        levels = level.tolist()
        b0, b1, t0, t1 = b0.tolist(), b1.tolist(), t0.tolist(), t1.tolist()
        linear, constant, area = cv2.INTER_LINEAR, cv2.BORDER_CONSTANT, cv2.INTER_AREA
        for i in np.argsort(-depth[:, -1]).tolist():  # far robots first, near ones on top
            (x0, y0), (x1, y1) = b0[i], b1[i]
            if not visible[i] or x1 <= x0 or y1 <= y0:
                continue
            roi = img[y0:y1, x0:x1]
            cv2.fillConvexPoly(roi, cv2.convexHull(hull_pts[i]), colour[i], cv2.LINE_AA, 4)
            (tx0, ty0), (tx1, ty1) = t0[i], t1[i]
            tw, th = tx1 - tx0, ty1 - ty0
            if tw <= 0 or th <= 0:
                continue
            tex = self._patch(markers[i])[levels[i]]
            warped = cv2.warpPerspective(tex, warp[i], (tw * ss, th * ss), None, linear, constant)
            face = (slice(ty0 - y0, ty1 - y0), slice(tx0 - x0, tx1 - x0))
            if blurred[i]:
                small = cv2.resize(warped, (tw, th), interpolation=area)
                comp = roi.astype(np.float32)
                sf = small.astype(np.float32)
                a = sf[..., 3:4] * (1.0 / 255.0)
                comp[face] = comp[face] * (1.0 - a) + sf[..., :3] * gains[i]
                comp = self._motion_blur(comp, blur[i])
                roi[...] = np.clip(comp + 0.5, 0, 255).astype(np.uint8)
            else:
                _composite(roi[face], warped, ss, gains[i])

    @staticmethod
    def _motion_blur(img: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Box blur along the displacement ``d`` (px) over the exposure, centred at mid-exposure
        (the reported pose is the frame's time stamp; the blur trails both ways). The kernel is
        the segment from -d/2 to +d/2, splatted bilinearly at 1/16 px steps."""
        length = float(np.hypot(*d))
        size = 2 * int(np.ceil(length / 2.0)) + 3  # odd: the anchor is the centre pixel
        c = (size - 1) / 2.0
        s = np.linspace(-0.5, 0.5, max(int(length * 16), 2))
        px, py = c + s * d[0], c + s * d[1]
        x0, y0 = np.floor(px).astype(int), np.floor(py).astype(int)
        fx, fy = px - x0, py - y0
        k = np.zeros((size, size), np.float64)
        for dx, dy, w in (
            (0, 0, (1 - fx) * (1 - fy)),
            (1, 0, fx * (1 - fy)),
            (0, 1, (1 - fx) * fy),
            (1, 1, fx * fy),
        ):
            np.add.at(k, (y0 + dy, x0 + dx), w)
        k /= k.sum()
        return cv2.filter2D(img, -1, k.astype(np.float32), borderType=cv2.BORDER_REPLICATE)


_warm = False


def warm_up() -> None:
    """Loads the compositing kernel's machine code (compiles it the first time on a
    machine), for the argument layouts ``_draw_robots`` passes, so no frame pays for it."""
    global _warm
    if not _warm:
        frame = np.zeros((4, 4, 3), np.uint8)
        _composite(frame[1:3, 1:3], np.zeros((6, 6, 4), np.uint8), 3, 1.0)
        _warm = True
