"""Frame decoding and preprocessing."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from perception.frames import CROP_TOP, INPUT_HEIGHT, INPUT_WIDTH, dct_scale, decode_jpeg, preprocess, preprocess_batch


def _image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (360, 640, 3), dtype=np.uint8)


def test_preprocess_shape_range_and_dtype() -> None:
    out = preprocess(_image())
    assert out.shape == (3, INPUT_HEIGHT, INPUT_WIDTH) and out.dtype == np.float32
    assert out.min() >= -1.0 and out.max() <= 1.0


def test_preprocess_is_a_crop_then_an_area_resize_of_rgb() -> None:
    img = np.zeros((360, 640, 3), dtype=np.uint8)
    img[..., 0] = 255  # red: the first channel stays first
    top = round(CROP_TOP * 360)
    img[:top] = (0, 0, 255)  # sky cut away entirely
    out = preprocess(img)
    assert np.allclose(out[0], 1.0) and np.allclose(out[1:], -1.0)


def test_preprocess_matches_a_hand_computation() -> None:
    img = _image(1)
    top = round(CROP_TOP * 360)
    ref = cv2.resize(img[top:], (INPUT_WIDTH, INPUT_HEIGHT), interpolation=cv2.INTER_AREA).astype(np.float32)
    assert np.allclose(preprocess(img), ref.transpose(2, 0, 1) / 127.5 - 1.0, atol=1e-6)


def test_preprocess_batch_equals_single() -> None:
    imgs = [_image(2), _image(3)]
    batch = preprocess_batch(imgs)
    assert batch.shape == (2, 3, INPUT_HEIGHT, INPUT_WIDTH)
    assert np.array_equal(batch[1], preprocess(imgs[1]))
    assert np.array_equal(preprocess_batch(np.stack(imgs)), batch)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((360, 640), np.uint8), np.zeros((360, 640, 4), np.uint8), np.zeros((360, 640, 3), np.float32), [1, 2]],
)
def test_preprocess_rejects_bad_images(bad: object) -> None:
    with pytest.raises(ValueError):
        preprocess(bad)  # type: ignore[arg-type]


def test_decode_jpeg_round_trip_and_colour_order() -> None:
    img = np.zeros((90, 160, 3), dtype=np.uint8)
    img[..., 0] = 200  # red in RGB
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    out = decode_jpeg(buf.tobytes())
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img.astype(int)).max() <= 4


def test_decode_jpeg_reduced_size() -> None:
    img = np.full((360, 640, 3), 128, dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    half = decode_jpeg(buf.tobytes(), reduce=2)
    assert half.shape == (180, 320, 3)
    assert preprocess(half).shape == (3, INPUT_HEIGHT, INPUT_WIDTH)
    with pytest.raises(ValueError):
        decode_jpeg(buf.tobytes(), reduce=3)


@pytest.mark.parametrize("garbage", [b"", b"not a jpeg at all", b"\xff\xd8\xff" + b"\x00" * 20])
def test_decode_jpeg_garbage_raises_value_error(garbage: bytes) -> None:
    with pytest.raises(ValueError):
        decode_jpeg(garbage)


def test_dct_scale_leaves_the_network_input_after_the_sky_crop() -> None:
    assert dct_scale(640, 360) == 4  # 160 x 90, 26 rows of sky cut: 160 x 64
    assert dct_scale(1280, 720) == 8
    assert dct_scale(320, 180) == 2
    assert dct_scale(160, 90) == 1 and dct_scale(641, 360) == 1  # no smaller one fits / not divisible
    assert dct_scale(640, 360, input_width=200, input_height=66) == 2


def test_a_dct_scaled_decode_feeds_the_network_the_same_image_closely() -> None:
    """A rendered road frame: the DCT-domain 1/4 decode then the sky crop gives the network's input
    size directly, within a few grey levels of the full decode + area resize."""
    from perception.frames import encode_jpeg
    from vehicle.params import PASSENGER_CAR
    from vehicle.sim.render import Camera
    from vehicle.sim.routes import road
    from vehicle.sim.world import World

    rd = road("s-bend")
    camera = Camera.for_vehicle(PASSENGER_CAR)
    x, y, h = (float(v) for v in rd.pose_at(20.0)[:3])
    frame = encode_jpeg(camera.render_world(World(rd, PASSENGER_CAR, 0), (x, y, h), 0.0, 0))
    full = preprocess(decode_jpeg(frame))
    scale = dct_scale(camera.intrinsics.width, camera.intrinsics.height)
    assert scale == 4
    scaled = preprocess(decode_jpeg(frame, reduce=scale))
    assert scaled.shape == full.shape == (3, INPUT_HEIGHT, INPUT_WIDTH)
    diff = np.abs(scaled - full) * 127.5  # grey levels
    assert diff.mean() < 1.5 and np.percentile(diff, 99) < 12


def test_the_fovea_is_three_area_averaged_bands() -> None:
    from perception.frames import Fovea, network_frame

    fovea = Fovea(157 / 360)
    img = _image(4)
    out = network_frame(img, fovea=fovea)
    assert out.shape == (INPUT_HEIGHT, INPUT_WIDTH, 3) and out.dtype == np.uint8
    (sky_r, _sky_c), (far_r, far_c), (near_r, near_c) = fovea.bands(360, 640)
    assert (sky_r.start, sky_r.stop, far_r.start, far_r.stop, near_r.stop) == (104, 151, 151, 191, 360)
    assert (far_c.start, far_c.stop) == (160, 480) and (near_c.start, near_c.stop) == (0, 640)
    far = cv2.resize(img[151:191, 160:480], (INPUT_WIDTH, 32), interpolation=cv2.INTER_AREA)
    near = cv2.resize(img[191:], (INPUT_WIDTH, INPUT_HEIGHT - 40), interpolation=cv2.INTER_AREA)
    assert np.array_equal(out[8:40], far) and np.array_equal(out[40:], near)
    pre = preprocess(img, fovea=fovea)
    assert np.allclose(pre, out.transpose(2, 0, 1) / 127.5 - 1.0, atol=1e-6)


def test_the_fovea_gives_a_far_obstacle_more_pixels() -> None:
    """A 1 m box 40 m ahead of the passenger car's camera (10 x 10 px round the horizon) covers
    about 2.5x the input pixels of the uniform layout, which leaves it at most 3 x 3."""
    from perception.frames import Fovea, network_frame

    img = np.zeros((360, 640, 3), np.uint8)
    img[160:170, 315:325] = 255
    uniform = network_frame(img)
    foveated = network_frame(img, fovea=Fovea(157 / 360))
    lit_uniform = int((uniform.max(axis=2) > 64).sum())
    lit_fovea = int((foveated.max(axis=2) > 64).sum())
    assert lit_uniform <= 9 and lit_fovea >= 2 * lit_uniform


@pytest.mark.parametrize("horizon", [0.2, 0.99])
def test_a_fovea_that_does_not_fit_the_frame_is_refused(horizon: float) -> None:
    from perception.frames import Fovea

    with pytest.raises(ValueError, match="does not fit"):
        Fovea(horizon)
    with pytest.raises(ValueError, match="half_width"):
        Fovea(0.45, half_width=0.0)


def _with_declared_size(jpeg: bytes, width: int, height: int) -> bytes:
    """The JPEG with its SOF0 frame header rewritten to declare width x height (the pixels unchanged)."""
    at = jpeg.index(b"\xff\xc0")
    out = bytearray(jpeg)
    out[at + 5 : at + 7] = height.to_bytes(2, "big")
    out[at + 7 : at + 9] = width.to_bytes(2, "big")
    return bytes(out)


def test_a_jpeg_that_lies_about_its_size_is_refused_before_decoding() -> None:
    from perception.frames import MAX_FRAME_SIDE, check_frame_size, encode_jpeg, jpeg_size

    frame = encode_jpeg(np.full((360, 640, 3), 90, dtype=np.uint8))
    assert jpeg_size(frame) == (640, 360)
    check_frame_size(frame, 640, 360)
    huge = _with_declared_size(frame, 32767, 32767)  # gigabytes if decoded
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="declares more than"):
        check_frame_size(huge, 640, 360)
    with pytest.raises(ValueError, match="declares 1280 x 720 px, its message 640 x 360"):
        check_frame_size(_with_declared_size(frame, 1280, 720), 640, 360)
    assert time.perf_counter() - t0 < 1.0  # refused from the header: nothing decoded
    with pytest.raises(ValueError, match="outside"):
        check_frame_size(frame, MAX_FRAME_SIDE + 1, 360)
    with pytest.raises(ValueError, match="not an image header"):
        check_frame_size(b"\xff\xd8garbage", 640, 360)
