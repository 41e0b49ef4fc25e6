"""DWA-NMPC's camera obstacle detector: classical image processing on the front camera's frames.

The paper's DWA-NMPC takes its obstacles from YOLOv3; there are no detector weights here, so this
module finds them with OpenCV instead. It uses only the camera's geometry (intrinsics and mount),
never the simulator's lighting: every colour model is estimated from the frame itself.

Per frame (640x360 RGB; 4-9 ms of CPU on one core of the shared 2-core machine, bench/detector.py):

1. Downscale by 2 (area averaging: the sensor noise of up to 8 grey levels halves).
2. Background colour models, estimated from the frame:
   - road: of the medians of the bottom strip's left, middle and right thirds, the one most of the
     strip agrees with (the vehicle stands on the road; an obstacle right ahead may cover a third);
     markings: much brighter than the road and low in chroma;
   - the road region: the road-like connected component under the vehicle, and its extent
     (leftmost and rightmost pixel) per row;
   - sky: a per-row median above the horizon (the sky is a vertical gradient);
   - grass: per row, the medians of the pixels left and right of the road's extent, taken apart
     (a big obstacle beside the road fills one side); rows where both sides agree make the model,
     interpolated over rows, the previous frame's model where no row agrees; a running median
     over rows smooths it;
   - the dark edge band: the median colour just outside the road's extent in the near rows.
3. Obstacle pixels: far (L1 RGB distance) from the road and marking colours and from the row's
   sky or grass colour, and (near the road's sides only) from the edge band's colour; the band's
   blurred borders just outside the road's extent are left out. An opening (2x2) removes slivers,
   a closing (3x3) joins the faces of one box.
4. Connected components; each is split where its per-column lowest pixel jumps (obstacles of one
   colour one behind the other); kept when big enough, not a flat sliver, wide enough (0.25 camera
   heights), standing on the ground below the horizon and meeting the road's extent in the row
   below it (obstacles stand on the road; what stands beside it is no obstacle for the planner).
5. Ground contact: the contact row (nearly the lowest of the columns' lowest pixels) and the
   segment's middle and end columns are back-projected onto the ground plane through the
   intrinsics and the mount: position (vehicle frame, x forward, y left, the near face's middle)
   and width.

`to_obstacles` turns detections into the circles `control.dwa.Dwa.plan` takes ([K, 3]: x, y,
radius, in the map frame when given the vehicle pose): each circle touches the detected near face
and spans the detected width.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from vehicle.camera import CameraGeometry

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]


class DetectorSettings(BaseModel):
    """Thresholds of the detector. Colour distances are L1 over RGB (grey levels, of the frame
    downscaled by `downscale`, whose averaging shrinks the sensor noise); pixel sizes are at the
    working resolution."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    downscale: int = Field(default=2, ge=1, le=4, description="work at 1/downscale of the frame size")
    road_tolerance: float = Field(default=24.0, gt=0, description="L1 distance to the road colour still road")
    grass_tolerance: float = Field(default=40.0, gt=0, description="L1 distance to the row's grass colour")
    sky_tolerance: float = Field(default=36.0, gt=0, description="L1 distance to the row's sky colour")
    edge_tolerance: float = Field(default=30.0, gt=0, description="L1 distance to the edge band colour")
    marking_gain: float = Field(default=1.6, gt=1, description="markings are this much brighter than the road")
    marking_chroma: float = Field(default=0.22, gt=0, description="max (max-min)/max of a marking pixel")
    edge_range: float = Field(
        default=12.0, gt=0, description="edge band sampled in rows nearer than this, camera heights"
    )
    min_area: int = Field(default=6, ge=1, description="pixels of a component")
    open_size: int = Field(default=2, ge=1, description="side of the opening rectangle, pixels")
    close_size: int = Field(default=3, ge=1, description="side of the closing rectangle, pixels")
    max_aspect: float = Field(default=12.0, gt=1, description="width / height above this is a sliver, not a box")
    max_range: float = Field(default=0.0, ge=0, description="m; drop detections beyond; 0 = 90 camera heights")
    min_width: float = Field(default=0.25, ge=0, description="camera heights; narrower is a line, not an obstacle")
    split_rows: int = Field(default=2, ge=1, description="a blob's bottom jumping more rows than this splits it")
    grass_window: int = Field(default=5, ge=1, description="rows of the running median of the grass model")


@dataclass(frozen=True)
class Detection:
    """One obstacle seen by the camera.

    x, y: ground contact of the near face's middle in the vehicle frame (m, x forward, y left);
    width: its lateral extent (m); range: its distance from the camera (m); box: pixel box
    (u0, v0, u1, v1) in the frame, exclusive ends; score: 0..1, how clearly it stands out (fill
    ratio of the box times a size factor).
    """

    x: float
    y: float
    width: float
    range: float
    box: tuple[int, int, int, int]
    score: float


class ObstacleDetector:
    """Finds obstacles on the ground in the camera's RGB frames; see the module docstring."""

    def __init__(self, camera: CameraGeometry, settings: DetectorSettings | None = None) -> None:
        self.camera = camera
        self.settings = s = settings or DetectorSettings()
        k = camera.intrinsics
        self.width, self.height = k.width, k.height
        self.scale = s.downscale
        self.w, self.h = k.width // s.downscale, k.height // s.downscale  # working size
        self.horizon = camera.horizon_row
        self._open = cv2.getStructuringElement(cv2.MORPH_RECT, (s.open_size, s.open_size))
        self._close = cv2.getStructuringElement(cv2.MORPH_RECT, (s.close_size, s.close_size))
        self._max_range = s.max_range if s.max_range > 0 else 90.0 * camera.mount.height
        self._min_width = s.min_width * camera.mount.height
        # The last mask row of a box is partly covered (downscaling mixes it with the ground below):
        # its contact lies 3/4 of a working pixel above that row's lower edge (measured: median
        # range bias under 1 % from 8 to 60 m).
        self._bottom_offset = 0.75
        # rows [0, sky) of the working image see only sky, rows [ground, h) only ground
        hz = self.horizon / self.scale
        self._sky = max(0, min(self.h, math.floor(hz)))
        self._ground = max(0, min(self.h, math.ceil(hz)))
        # range of each working row's centre pixel (edge band rows: near ones only)
        rows = (np.arange(self.h, dtype=np.float64) + 0.5) * self.scale
        gx, gy = self.ground_point(np.full(self.h, k.cx), rows)
        self._row_range = np.where(np.isfinite(gx), np.hypot(gx - camera.mount.forward, gy), np.inf)
        self._edge_rows = self._row_range < s.edge_range * camera.mount.height
        # the edge band's width in working pixels per row (at most 0.2 camera heights wide)
        band = 0.2 * camera.mount.height * k.fx / self.scale / np.maximum(self._row_range, 1e-6)
        self._band_px = np.minimum(np.ceil(band), 8).astype(np.intp)
        y0 = max(self._ground, self.h - max(2, round(0.08 * self.h)))
        self._strip = (y0, self.h)  # rows of the bottom strip: the road under the vehicle
        self._last_grass: FloatArray | None = None  # the last grass model both road sides agreed on
        self._extent: tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.bool_]] | None = None
        self.frames = 0
        self.rejected = 0  # frames of the wrong shape or type

    # -- public ------------------------------------------------------------------------------------
    def detect(self, image_rgb: NDArray[np.uint8]) -> list[Detection]:
        """Obstacles in one RGB frame of the camera's size (a wrong frame: ValueError, counted)."""
        img = np.asarray(image_rgb)
        if img.dtype != np.uint8 or img.shape != (self.height, self.width, 3):
            self.rejected += 1
            raise ValueError(
                f"expected a {self.width}x{self.height} RGB uint8 frame, got shape {img.shape} dtype {img.dtype}"
            )
        self.frames += 1
        return self._components(self.obstacle_mask(img))

    def ground_point(self, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Vehicle-frame ground point (X, Y) seen at frame pixel coordinates (u, v) (continuous,
        pixel centres at +0.5); NaN at or above the horizon."""
        k = self.camera.intrinsics
        m = self.camera.mount
        c, s = math.cos(m.pitch), math.sin(m.pitch)
        xc = (np.asarray(u, dtype=float) - k.cx) / k.fx  # camera ray (x right, y down, z forward)
        yc = (np.asarray(v, dtype=float) - k.cy) / k.fy
        # camera -> vehicle: X = c z - s y, Y = -x, Z = -s z - c y   (z = 1)
        rx, ry, rz = c - s * yc, -xc, -s - c * yc
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(rz < -1e-9, -m.height / rz, np.nan)
        return m.forward + t * rx, t * ry

    def obstacle_mask(self, image_rgb: NDArray[np.uint8]) -> Image:
        """The cleaned 0/255 mask of obstacle pixels at the working resolution."""
        s = self.settings
        h, w = self.h, self.w
        small = image_rgb if self.scale == 1 else cv2.resize(image_rgb, (w, h), interpolation=cv2.INTER_AREA)
        img: Image = np.asarray(small, dtype=np.uint8)
        g0 = self._ground

        road = self._road_colour(img)
        hi = np.asarray(cv2.max(cv2.max(img[..., 0], img[..., 1]), img[..., 2]), dtype=np.uint8)
        lo = np.asarray(cv2.min(cv2.min(img[..., 0], img[..., 1]), img[..., 2]), dtype=np.uint8)
        marking = (hi >= s.marking_gain * max(float(road.max()), 1.0)) & (
            (hi.astype(np.int16) - lo) <= s.marking_chroma * hi
        )
        road_like = (_l1(img, road) <= s.road_tolerance) | marking

        # the road region: the road-like component under the vehicle; its row extent
        _, labels = cv2.connectedComponents(road_like.view(np.uint8), connectivity=4)
        y0, y1 = self._strip
        patch_labels = labels[y0:y1]
        ids, counts = np.unique(patch_labels[patch_labels > 0], return_counts=True)
        region: NDArray[np.bool_] = np.asarray(labels == ids[np.argmax(counts)] if ids.size else road_like.copy())
        region[:g0] = False
        any_road: NDArray[np.bool_] = np.asarray(region.any(axis=1))
        left = np.where(any_road, region.argmax(axis=1), w)
        right = np.where(any_road, w - 1 - region[:, ::-1].argmax(axis=1), -1)
        # signed column offsets from the road's left and right ends, per row
        cols = np.arange(w, dtype=np.int32)
        dl = cols[None, :] - left[:, None].astype(np.int32)
        dr = cols[None, :] - right[:, None].astype(np.int32)

        # per-row background: sky above the horizon, grass (outside the road) below it
        background = np.empty((h, 3))
        # (on every 4th column: a median needs no more)
        background[:g0] = _row_median(img[:g0, ::4], np.ones((g0, len(range(0, w, 4))), dtype=bool), 1)
        # a row without road is taken up by an obstacle (or the road has left the view): its
        # "outside" is no evidence of the grass colour
        side_left = (dl[g0:, ::4] < 0) & any_road[g0:, None]
        side_right = (dr[g0:, ::4] > 0) & any_road[g0:, None]
        grass, reliable = _grass_model(
            img[g0:, ::4], side_left, side_right, s.grass_tolerance, s.grass_window, self._last_grass
        )
        if reliable:
            self._last_grass = grass
        background[g0:] = grass
        tolerance = np.full(h, s.grass_tolerance)
        tolerance[: self._sky] = s.sky_tolerance
        obstacle = (_l1_rows(img, background) > tolerance[:, None]) & ~road_like
        # the edge band's blurred borders (line / band / grass mixtures) just outside the extent
        reach = self._band_px + 2
        r1 = reach[:, None].astype(np.int32)
        near_edge = ((dl >= -r1) & (dl <= 1)) | ((dr <= r1) & (dr >= -1))
        obstacle &= ~near_edge
        # the edge band's colour counts as background only near the road's sides (a dark obstacle
        # in the middle of the road may have the band's colour)
        edge = _edge_colour(img, left, right, any_road & self._edge_rows)
        if edge is not None:
            r3 = 3 * r1
            band_zone = (np.abs(dl) <= r3) | (np.abs(dr) <= r3)
            obstacle &= ~(band_zone & (_l1(img, edge) <= s.edge_tolerance))
        self._extent = (left - reach, right + reach, any_road)
        out: Image = np.asarray(obstacle, dtype=np.uint8) * np.uint8(255)
        return self._clean(out)

    def _clean(self, mask: Image) -> Image:
        """Opening then closing. An even-sized rectangle has no centre pixel: OpenCV would shift
        the result by a pixel, so erode and dilate take opposite anchors."""
        n = self.settings.open_size
        out = cv2.dilate(cv2.erode(mask, self._open, anchor=(0, 0)), self._open, anchor=(n - 1, n - 1))
        m = self.settings.close_size
        result = cv2.erode(cv2.dilate(out, self._close, anchor=(0, 0)), self._close, anchor=(m - 1, m - 1))
        return np.asarray(result, dtype=np.uint8)

    # -- internals ---------------------------------------------------------------------------------
    def _road_colour(self, img: Image) -> FloatArray:
        """The road's colour: of the medians of the bottom strip's left, middle and right thirds,
        the one most of the strip agrees with (an obstacle right ahead may cover one or two)."""
        y0, y1 = self._strip
        strip = img[y0:y1]
        w = strip.shape[1]
        best, support = np.zeros(3), -1
        for a, b in ((w // 3, 2 * w // 3), (0, w // 3), (2 * w // 3, w)):
            colour = np.median(strip[:, a:b].reshape(-1, 3), axis=0)
            n = int(np.count_nonzero(_l1(strip, colour) <= self.settings.road_tolerance))
            if n > support:
                best, support = colour, n
        out: FloatArray = best
        return out

    def _on_road(self, u0: int, u1: int, row: int) -> bool:
        """Whether columns u0..u1 meet the road's extent in working row `row` (just below a box):
        obstacles stand on the road; what stands beside it cannot be in the way."""
        if self._extent is None or row >= self.h:
            return True  # cut off by the image's bottom: right in front
        left, right, any_road = self._extent
        if not any_road[row]:
            return False
        return bool(u1 >= left[row] and u0 <= right[row])

    def _components(self, mask: Image) -> list[Detection]:
        s = self.settings
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        found: list[Detection] = []
        for i in range(1, n):
            u0, v0, bw, bh, area = (int(v) for v in stats[i])
            # no aspect test here: a far box touching the horizon's seam in the mask makes one wide,
            # flat blob with it; the split below takes the box apart, and each part is tested
            if area < s.min_area or bw < 2 or bh < 2:
                continue
            if (u0 == 0 or u0 + bw == self.w) and bw < 2 * s.close_size:
                continue  # a sliver at the image's side: the road edge leaving the frame
            crop = labels[v0 : v0 + bh, u0 : u0 + bw] == i
            # per column, the lowest pixel: one blob may be several obstacles one behind the other
            # (same colour, overlapping in the image); they stand on the ground at different rows
            has = crop.any(axis=0)
            bottom = np.where(has, bh - 1 - crop[::-1].argmax(axis=0), -1)
            runs = _runs(bottom, has, s.split_rows)
            # the contact row of each run: nearly the lowest of its columns' lowest pixels (the
            # side faces seen beside a box rise towards the horizon; a marking under a few columns
            # is left out)
            contacts = [int(np.percentile(bottom[c0:c1], 85, method="lower")) for c0, c1 in runs]
            for k, (c0, c1) in enumerate(runs):
                seg = crop[:, c0:c1]
                seg_area = int(seg.sum())
                if c1 - c0 < 2 or seg_area < s.min_area:
                    continue
                if _side_face(runs, contacts, k, bw):
                    continue
                rows = np.nonzero(seg.any(axis=1))[0]
                box = (u0 + c0, v0 + int(rows[0]), u0 + c1, v0 + contacts[k] + 1)
                det = self._detection(box, seg_area)
                if det is not None:
                    found.append(det)
        found.sort(key=lambda d: d.range)
        return found

    def _detection(self, box: tuple[int, int, int, int], area: int) -> Detection | None:
        """A detection from a working-resolution pixel box standing on the ground, or None."""
        s = self.settings
        f = self.scale
        fx = self.camera.intrinsics.fx
        u0, v0, u1, v1 = box
        bw, bh = u1 - u0, v1 - v0
        if bh < 2 or bw > s.max_aspect * bh or not self._on_road(u0, u1 - 1, v1):
            return None
        v_bottom = v1 * f - self._bottom_offset * f  # frame row of the ground contact
        if v_bottom <= self.horizon:
            return None  # not standing on the ground in view
        us = np.array([u0 * f, 0.5 * (u0 + u1) * f, u1 * f], dtype=float)
        gx, gy = self.ground_point(us, np.full(3, v_bottom))
        if not np.all(np.isfinite(gx)):
            return None
        x, y = float(gx[1]), float(gy[1])
        cam_range = math.hypot(x - self.camera.mount.forward, y)
        if cam_range > self._max_range:
            return None
        width = max(float(abs(gy[0] - gy[2])), bw * f * cam_range / fx)
        if width < self._min_width:
            return None
        fill = area / float(bw * bh)
        score = float(min(1.0, fill) * min(1.0, area / (4.0 * s.min_area)))
        return Detection(x, y, width, cam_range, (u0 * f, v0 * f, u1 * f, v1 * f), score)


def _runs(bottom: NDArray[np.intp], has: NDArray[np.bool_], jump: int) -> list[tuple[int, int]]:
    """Column ranges [c0, c1) of a blob whose lowest pixel rows change by at most `jump` from
    column to column (empty columns end a run)."""
    out: list[tuple[int, int]] = []
    start = -1
    for c in range(len(bottom)):
        if not has[c]:
            if start >= 0:
                out.append((start, c))
            start = -1
            continue
        if start >= 0 and abs(int(bottom[c]) - int(bottom[c - 1])) > jump:
            out.append((start, c))
            start = c
        elif start < 0:
            start = c
    if start >= 0:
        out.append((start, len(bottom)))
    return out


def _side_face(runs: list[tuple[int, int]], contacts: list[int], k: int, width: int) -> bool:
    """Whether run k of a blob is a narrow strip (under a quarter of the blob) standing farther
    than a neighbouring run: the side face of the same obstacle, whose bottom edge rises away from
    the camera, rather than something of its own behind it."""
    c0, c1 = runs[k]
    if c1 - c0 >= 0.25 * width:
        return False
    neighbours = [j for j in (k - 1, k + 1) if 0 <= j < len(runs)]
    return any(contacts[j] > contacts[k] and runs[j][1] - runs[j][0] > c1 - c0 for j in neighbours)


def to_obstacles(
    detections: Sequence[Detection], pose: tuple[float, float, float] | None = None, margin: float = 0.0
) -> FloatArray:
    """Circles for `control.dwa.Dwa.plan`: [K, 3] (x, y, radius), in the map frame of `pose`
    (x, y, heading) if given, else the vehicle frame. Each circle has the detection's half width
    (plus `margin`) as radius and its centre one radius behind the near face along the line of
    sight, so it touches the face the camera saw."""
    out = np.zeros((len(detections), 3))
    for i, d in enumerate(detections):
        r = 0.5 * d.width + margin
        bearing = math.atan2(d.y, max(d.x, 1e-6))
        out[i] = (d.x + r * math.cos(bearing), d.y + r * math.sin(bearing), r)
    if pose is not None and len(out):
        x, y, rho = pose
        c, s = math.cos(rho), math.sin(rho)
        vx, vy = out[:, 0].copy(), out[:, 1].copy()
        out[:, 0] = x + c * vx - s * vy
        out[:, 1] = y + s * vx + c * vy
    return out


# -- colour helpers --------------------------------------------------------------------------------
_ONES = np.ones((1, 3))


def _l1(img: Image, colour: FloatArray) -> Image:
    """Per-pixel L1 RGB distance to one colour, saturated at 255."""
    b, g, r = (float(c) for c in np.clip(np.rint(colour), 0, 255))
    diff = cv2.absdiff(img, cast(Any, (b, g, r, 0.0)))  # a scalar: OpenCV's stubs know arrays only
    return np.asarray(cv2.transform(diff, _ONES), dtype=np.uint8)


def _l1_rows(img: Image, colours: FloatArray) -> Image:
    """Per-pixel L1 RGB distance to a colour per row ([H, 3]), saturated at 255."""
    ref = np.clip(np.rint(colours), 0, 255).astype(np.uint8)[:, None, :]
    diff = cv2.absdiff(img, np.repeat(ref, img.shape[1], axis=1))
    return np.asarray(cv2.transform(diff, _ONES), dtype=np.uint8)


def _row_median(img: Image, where: NDArray[np.bool_], window: int, min_count: int = 6) -> FloatArray:
    """Per-row median colour of the pixels where `where` is true, smoothed by a running median
    over `window` rows; rows with fewer than `min_count` such pixels take the nearest row's value.
    Vectorised: the wanted pixels sort first (others are +inf), the median is at count // 2."""
    h = img.shape[0]
    if h == 0:
        return np.zeros((0, 3))
    vals = np.where(where[..., None], img.astype(np.float32), np.inf)
    vals.sort(axis=1)
    counts = where.sum(axis=1)
    rows = np.arange(h)
    med = vals[rows, np.maximum(counts // 2, 0)].astype(float)  # [h, 3]
    valid = np.nonzero(counts >= min_count)[0]
    if valid.size == 0:
        return np.full((h, 3), -1e3)  # nothing to learn from: no pixel is background-like
    for c in range(3):
        med[:, c] = np.interp(rows, valid, med[valid, c])
    if window > 1 and h > window:
        pad = window // 2
        padded = np.pad(med, ((pad, pad), (0, 0)), mode="edge")
        med = np.asarray(np.median(np.lib.stride_tricks.sliding_window_view(padded, window, axis=0), axis=2))
    out: FloatArray = med
    return out


def _grass_model(
    img: Image,
    left: NDArray[np.bool_],
    right: NDArray[np.bool_],
    tolerance: float,
    window: int,
    previous: FloatArray | None,
) -> tuple[FloatArray, bool]:
    """Per-row grass colour from the pixels left and right of the road, and whether both sides
    agreed on enough rows (a quarter) for it to serve as `previous` of a later frame.

    A big obstacle beside the road takes up one side of its rows; a plain median would learn its
    colour as the grass's. So the sides are estimated apart: rows where both agree (within
    `tolerance`) make a first model (interpolated over rows; with no such row, the previous
    frame's model); a side is then used where it agrees with that model, else the model stands."""
    h = img.shape[0]
    med_l, n_l = _row_median_raw(img, left)
    med_r, n_r = _row_median_raw(img, right)
    both = (n_l >= 6) & (n_r >= 6)
    agree = both & (np.abs(med_l - med_r).sum(axis=1) <= tolerance)
    rows = np.arange(h)
    if np.any(agree):
        idx = np.nonzero(agree)[0]
        mid = 0.5 * (med_l + med_r)
        first = np.stack([np.interp(rows, idx, mid[idx, c]) for c in range(3)], axis=1)
    elif previous is not None and previous.shape == (h, 3):
        first = previous
    else:
        return _row_median(img, left | right, window), False
    ok_l = (n_l >= 6) & (np.abs(med_l - first).sum(axis=1) <= 1.5 * tolerance)
    ok_r = (n_r >= 6) & (np.abs(med_r - first).sum(axis=1) <= 1.5 * tolerance)
    total = ok_l[:, None] * med_l + ok_r[:, None] * med_r
    count = (ok_l.astype(float) + ok_r)[:, None]
    model = np.where(count > 0, total / np.maximum(count, 1.0), first)
    if window > 1 and h > window:
        pad = window // 2
        padded = np.pad(model, ((pad, pad), (0, 0)), mode="edge")
        model = np.median(np.lib.stride_tricks.sliding_window_view(padded, window, axis=0), axis=2)
    out: FloatArray = model
    return out, bool(agree.sum() >= 0.25 * h)


def _row_median_raw(img: Image, where: NDArray[np.bool_]) -> tuple[FloatArray, NDArray[np.intp]]:
    """Per-row median colour of the pixels where `where` is true (garbage where none) and counts."""
    vals = np.where(where[..., None], img.astype(np.float32), np.inf)
    vals.sort(axis=1)
    counts = where.sum(axis=1)
    med = vals[np.arange(img.shape[0]), counts // 2].astype(float)
    med[counts == 0] = 0.0
    return med, counts


def _edge_colour(
    img: Image, left: NDArray[np.intp], right: NDArray[np.intp], rows: NDArray[np.bool_]
) -> FloatArray | None:
    """Median colour of the pixels just outside the road's extent in the given rows."""
    w = img.shape[1]
    r = np.nonzero(rows)[0]
    lc, rc = left[r] - 1, right[r] + 1
    samples = np.concatenate((img[r[lc >= 0], lc[lc >= 0]], img[r[rc < w], rc[rc < w]]))
    if len(samples) < 4:
        return None
    out: FloatArray = np.median(samples, axis=0)
    return out
