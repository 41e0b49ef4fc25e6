"""Camera frames that lie about their size: refused from the JPEG's own header on every path that
decodes frames (the daemon, its perception process, the re-run and the evaluation share
`decode_camera_frame`), before anything is decoded."""

from __future__ import annotations

import numpy as np
import pytest

from control.policies.factory import build_policy
from control.policies.interface import decode_camera_frame
from perception.frames import encode_jpeg
from vehicle.params import PASSENGER_CAR


def _declaring(jpeg: bytes, width: int, height: int) -> bytes:
    at = jpeg.index(b"\xff\xc0")  # SOF0: length (2), precision (1), height (2), width (2)
    out = bytearray(jpeg)
    out[at + 5 : at + 7] = height.to_bytes(2, "big")
    out[at + 7 : at + 9] = width.to_bytes(2, "big")
    return bytes(out)


@pytest.mark.parametrize("policy_name", ["dwa-nmpc", "lvd-nmpc"])
def test_a_frame_whose_jpeg_declares_another_size_is_refused(policy_name: str) -> None:
    policy = build_policy(policy_name, PASSENGER_CAR).policy
    frame = encode_jpeg(np.full((360, 640, 3), 90, dtype=np.uint8))
    assert decode_camera_frame(policy, frame, "jpeg", 640, 360).ndim == 3
    for w, h, said in ((32767, 32767, "declares more than"), (641, 360, "declares 641 x 360 px")):
        with pytest.raises(ValueError, match=said):
            decode_camera_frame(policy, _declaring(frame, w, h), "jpeg", 640, 360)
