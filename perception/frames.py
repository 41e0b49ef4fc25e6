"""Camera frames into network inputs: JPEG decoding, sky crop, resize and normalisation.

Resolution choice: the LVD network sees INPUT_WIDTH x INPUT_HEIGHT = 160 x 64. The top
CROP_TOP = 104/360 of the frame is cut (sky only: the horizon of both vehicles' cameras lies at
rows 134-157 of 360), and the remaining 640 x 256 band is area-averaged by exactly 4 in both
directions (0.4 ms). The live path (`control.policies.interface.decode_camera_frame`) decodes a JPEG frame at 1/4
scale in the DCT domain instead (`dct_scale`), which leaves the 160 x 64 input directly. With
the CNN's strides 4, 2, 2, 1 one encode costs about 0.8 ms on one core; 160 x 90 of the whole
frame would spend a third of its pixels on sky, 320 x 180 costs about 4x more. The whole
per-frame path is measured by bench/inference.py against the 5 ms p99 budget (see
models/README.md for the figures and the shared-machine caveat).
Pixels are scaled to [-1, 1] (x / 127.5 - 1), RGB, channels first.

The foveated layout (`Fovea`, weights whose config gives `fovea_horizon`): at 4x a 1 m box is
6 px wide only 15 m ahead, too late for a sidestep at 10 m/s. The same 160 x 64 input is made of
three bands of the full-size frame, each area-averaged to its share: the sky above the horizon
(8 rows), the far road round the horizon at 1.25 rows and 2 columns a pixel (32 rows of the
middle half of the frame: a 1 m box at 40 m is 5 x 8 px), and the near road at full width (24
rows, about 7 x 4). The full-size decode costs about 0.5 ms more than the DCT-scaled one.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image as PilImage
from PIL import UnidentifiedImageError

INPUT_WIDTH = 160  # px
INPUT_HEIGHT = 64  # px
CROP_TOP = 104 / 360  # fraction of the frame height cut from the top (sky)

Image = NDArray[np.uint8]
Tensor3 = NDArray[np.float32]


def check_image(image: NDArray[np.generic]) -> Image:
    """The image as an H x W x 3 uint8 array, or a ValueError saying what is wrong with it."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"expected an H x W x 3 uint8 numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"expected an H x W x 3 image (H, W >= 8), got shape {image.shape}")
    return cast(Image, image)


def crop_sky(image: Image, fraction: float = CROP_TOP) -> Image:
    """The image without its top `fraction` of rows (a view, no copy)."""
    top = round(fraction * image.shape[0])
    return image[top:]


@dataclass(frozen=True)
class Fovea:
    """The foveated layout of the network's input (the module docstring). Rows and widths are
    fractions of the frame's, so any resolution of the same camera gives the same input."""

    horizon: float  # fraction of the frame height at the horizon row (vehicle.camera.horizon_row)
    above: float = 6 / 360  # the far band starts this far above the horizon (tall obstacles' tops)
    below: float = 34 / 360  # and ends this far below it: the ground 14.6 m ahead of a 1.3 m camera
    half_width: float = 0.25  # fraction of the frame width each side of the centre in the far band
    sky_rows: int = 8  # input rows of the sky band (from the crop to the far band)
    far_rows: int = 32  # input rows of the far band; the near band has the rest

    def __post_init__(self) -> None:
        if not CROP_TOP + 0.01 < self.horizon - self.above < self.horizon + self.below < 0.99:
            raise ValueError(f"a fovea round the horizon at {self.horizon:.3f} of the frame does not fit in it")
        if not 0.0 < self.half_width <= 0.5:
            raise ValueError(f"fovea half_width must be in (0, 0.5], got {self.half_width}")

    def bands(self, height: int, width: int) -> list[tuple[slice, slice]]:
        """The (rows, columns) of the frame's sky, far and near bands."""
        top, far0 = round(CROP_TOP * height), round((self.horizon - self.above) * height)
        far1 = round((self.horizon + self.below) * height)
        c0, c1 = round((0.5 - self.half_width) * width), round((0.5 + self.half_width) * width)
        every = slice(0, width)
        return [(slice(top, far0), every), (slice(far0, far1), slice(c0, c1)), (slice(far1, height), every)]


def network_frame(
    image: NDArray[np.generic], width: int = INPUT_WIDTH, height: int = INPUT_HEIGHT, fovea: Fovea | None = None
) -> Image:
    """RGB uint8 H x W x 3 -> uint8 height x width x 3: the sky crop area-averaged to the input size,
    or `fovea`'s three bands each area-averaged to its rows."""
    return network_layout(check_image(image), width, height, fovea)


def network_layout(
    img: Image, width: int = INPUT_WIDTH, height: int = INPUT_HEIGHT, fovea: Fovea | None = None
) -> Image:
    """`network_frame`'s layout of a uint8 H x W x 3 or H x W image (a channel drawn like the
    camera's frame: `perception.route_map`)."""
    if fovea is None:
        return cast(Image, cv2.resize(crop_sky(img), (width, height), interpolation=cv2.INTER_AREA))
    rows = (fovea.sky_rows, fovea.far_rows, height - fovea.sky_rows - fovea.far_rows)
    if min(rows) < 1:
        raise ValueError(f"a {height}-row input cannot hold the fovea's {fovea.sky_rows} + {fovea.far_rows} rows")
    out = np.empty((height, width, *img.shape[2:]), np.uint8)
    r = 0
    for (ys, xs), n in zip(fovea.bands(img.shape[0], img.shape[1]), rows, strict=True):
        out[r : r + n] = cv2.resize(img[ys, xs], (width, n), interpolation=cv2.INTER_AREA)
        r += n
    return out


def preprocess(
    image: NDArray[np.generic],
    width: int = INPUT_WIDTH,
    height: int = INPUT_HEIGHT,
    crop_top: float = CROP_TOP,
    fovea: Fovea | None = None,
) -> Tensor3:
    """RGB uint8 H x W x 3 -> float32 3 x height x width in [-1, 1]: sky crop and cv2.INTER_AREA
    resize (or `fovea`'s bands, `network_frame`)."""
    if fovea is None:
        small = cv2.resize(crop_sky(check_image(image), crop_top), (width, height), interpolation=cv2.INTER_AREA)
    else:
        small = network_frame(image, width, height, fovea)
    out: Tensor3 = np.ascontiguousarray(small.transpose(2, 0, 1), dtype=np.float32)
    out *= 1.0 / 127.5
    out -= 1.0
    return out


def preprocess_batch(
    images: Sequence[NDArray[np.generic]] | NDArray[np.generic],
    width: int = INPUT_WIDTH,
    height: int = INPUT_HEIGHT,
    crop_top: float = CROP_TOP,
    fovea: Fovea | None = None,
) -> NDArray[np.float32]:
    """N RGB images (a sequence or an N x H x W x 3 array) -> float32 N x 3 x height x width."""
    n = len(images)
    out = np.empty((n, 3, height, width), dtype=np.float32)
    for i in range(n):
        out[i] = preprocess(images[i], width, height, crop_top, fovea)
    return out


_REDUCED = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}


def dct_scale(
    width: int,
    height: int,
    input_width: int = INPUT_WIDTH,
    input_height: int = INPUT_HEIGHT,
    crop_top: float = CROP_TOP,
) -> int:
    """The largest JPEG DCT-domain reduction (8, 4, 2 or 1) of a width x height frame that still
    leaves the network's input size after the sky crop: decoding at it replaces most of
    `preprocess`'s area averaging (libjpeg's scaled IDCT averages each 8 x 8 block's pixels in
    the frequency domain). A 640 x 360 frame for the 160 x 64 input: 4 (0.8 instead of 1.4 ms for
    decode and preprocess; the LVD network's c and w within 1e-5 1/m and 1e-4 of a full decode)."""
    for r in (8, 4, 2):
        w, h = width // r, height // r
        if width % r or height % r or w < input_width:
            continue
        if h - round(crop_top * h) >= input_height:
            return r
    return 1


JPEG_QUALITY = 85  # the simulated camera's JPEG quality (bridge.sim.vehicle's frames)


def encode_jpeg(rgb: NDArray[np.uint8], quality: int = JPEG_QUALITY) -> bytes:
    """JPEG bytes of an RGB image (the simulated camera's encoding)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buf.tobytes())


MAX_FRAME_SIDE = 4096  # px: the largest camera frame side accepted (4K); a frame claiming more is refused undecoded


def jpeg_size(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(width, height) an image's own header declares (Pillow reads the header only: nothing is
    decoded), or ValueError for bytes that are not an image Pillow knows."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", PilImage.DecompressionBombWarning)
            with PilImage.open(io.BytesIO(data)) as im:  # bytes: shared, not copied
                width, height = im.size
    except (PilImage.DecompressionBombError, PilImage.DecompressionBombWarning) as exc:
        raise ValueError(f"the image declares more than {PilImage.MAX_IMAGE_PIXELS} px: {exc}") from exc
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"not an image header ({len(data)} bytes): {exc}") from exc
    return int(width), int(height)


def check_frame_size(data: bytes | bytearray | memoryview, width: int, height: int) -> None:
    """ValueError unless the encoded image's own header declares `width` x `height` (what its
    message says) within MAX_FRAME_SIDE: a frame that lies about its size would otherwise be
    decoded at whatever its header claims (32767 x 32767: gigabytes and seconds)."""
    if not (0 < width <= MAX_FRAME_SIDE and 0 < height <= MAX_FRAME_SIDE):
        raise ValueError(f"frame size {width} x {height} outside 1..{MAX_FRAME_SIDE} px")
    declared = jpeg_size(data)
    if declared != (width, height):
        raise ValueError(f"the image declares {declared[0]} x {declared[1]} px, its message {width} x {height}")


def decode_jpeg(data: bytes | bytearray | memoryview, reduce: int = 1) -> Image:
    """JPEG (or any OpenCV-readable image) bytes -> RGB uint8 H x W x 3; ValueError on garbage.

    `reduce` = 2, 4 or 8 decodes at 1/reduce size in the JPEG's DCT domain (cheaper: about 0.9
    instead of 1.3 ms for a 640 x 360 frame at 2x). preprocess gives the same input size from
    any resolution; 2x still leaves 2x of area averaging down to 160 x 64."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ValueError(f"expected JPEG bytes, got {type(data).__name__}")
    if reduce not in _REDUCED:
        raise ValueError(f"reduce must be one of {sorted(_REDUCED)}, got {reduce}")
    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.size == 0:
        raise ValueError("cannot decode an empty image buffer")
    bgr = cv2.imdecode(buf, _REDUCED[reduce])
    if bgr is None:
        raise ValueError(f"not a decodable image ({buf.size} bytes, starting {bytes(buf[:4]).hex()})")
    return cast(Image, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
