"""The committed example log (examples/demo-lvd-nmpc/, `make example-log`): small, readable by the
mcap library, with CAN frames the project's DBC decodes, the scene (candidates included) and the
camera; `lvd log info` and the CAN conversions (python-can's `can.logconvert`, `lvd log export`)
work on its file and on its run directory; the README's preview is drawn from it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from PIL import Image

from replay.log.preview import render_preview
from vehicle.can_db import database

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE = ROOT / "examples" / "demo-lvd-nmpc"
PART = EXAMPLE / "part-0000.mcap"
EXPECTED_TOPICS = ["/can/tx", "/can/rx", "/camera/front", "/camera/front/calibration", "/tf", "/tf_static",
                   "/scene/map", "/scene/plan", "/scene/candidates", "/scene/obstacles/true", "/lvd/plan"]  # fmt: skip


def _lvd(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli.main", *args], capture_output=True, text=True, timeout=60, cwd=cwd
    )


def _frames(part: Path) -> list[tuple[int, bytes, bool]]:
    """(id, data, is_rx) of every /can/tx and /can/rx message, read with the mcap library alone."""
    out = []
    with part.open("rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/can/tx", "/can/rx"], log_time_order=True):
            fields = json.loads(message.data)
            out.append((fields["arbitration_id"], bytes.fromhex(fields["data"]), fields["is_rx"]))
    return out


def test_the_example_is_small_and_holds_can_the_scene_and_the_camera() -> None:
    assert sorted(p.name for p in EXAMPLE.iterdir() if p.suffix == ".mcap") == ["part-0000.mcap"]
    assert PART.stat().st_size < 3 << 20
    with PART.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {summary.channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()}
        for topic in EXPECTED_TOPICS:
            assert counts.get(topic, 0) > 0, topic
        _, _, image = next(reader.iter_messages(topics=["/camera/front"]))
        frame = CompressedImage.FromString(image.data)
        assert frame.format == "jpeg"
        _, _, scene = next(reader.iter_messages(topics=["/scene/candidates"]))
        ids = [e.id for e in SceneUpdate.FromString(scene.data).entities]
        assert ids == ["plan/candidates", "plan/candidates/chosen"]


def test_its_can_frames_decode_with_the_dbc() -> None:
    db = database()
    frames = _frames(PART)
    assert len(frames) > 200
    names = set()
    for arbitration_id, data, _ in frames:
        message = db.get_message_by_frame_id(arbitration_id)
        message.decode(data)  # raises on a frame the DBC does not describe
        names.add(message.name)
    assert {"SteeringCommand", "LongitudinalCommand", "SteeringStatus"} <= names
    assert {rx for _, _, rx in frames} == {True, False}  # commands sent and the ECUs' status received


@pytest.mark.parametrize("target", [PART, EXAMPLE], ids=["file", "run directory"])
def test_lvd_log_info_reads_the_file_and_its_directory(target: Path) -> None:
    done = _lvd("log", "info", str(target), "--json")
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    channels = {c["topic"]: c["messages"] for c in info["channels"]}
    assert channels["/can/tx"] > 0 and channels["/scene/candidates"] > 0
    assert info["parts"] == [str(PART)] and not info["truncated"]


def test_a_directory_without_logs_is_a_one_line_error(tmp_path: Path) -> None:
    for args in (["log", "info", str(tmp_path)], ["log", "export", str(tmp_path), "--format", "asc"]):
        done = _lvd(*args)
        assert done.returncode == 2, done
        assert "Traceback" not in done.stderr
        assert done.stderr.strip().splitlines() == [
            f"lvd log {args[1]}: error: {tmp_path}: a directory without part-*.mcap files"
        ]


def _asc_frames(path: Path) -> list[tuple[int, bytes, bool]]:
    with can.ASCReader(str(path)) as reader:
        return [(m.arbitration_id, bytes(m.data), m.is_rx) for m in reader]


def test_can_logconvert_writes_the_frames_to_asc(tmp_path: Path) -> None:
    out = tmp_path / "drive.asc"
    done = subprocess.run(
        [sys.executable, "-m", "can.logconvert", str(PART), str(out)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    got = _asc_frames(out)
    assert got and got == _frames(PART)


@pytest.mark.parametrize("fmt", ["asc", "blf"])
def test_lvd_log_export_converts_the_run_directory(tmp_path: Path, fmt: str) -> None:
    out = tmp_path / f"drive.{fmt}"
    done = _lvd("log", "export", str(EXAMPLE), "--format", fmt, "-o", str(out))
    assert done.returncode == 0, done.stderr
    expected = _frames(PART)
    assert done.stdout.strip() == f"{out}  {len(expected)} CAN frames"
    reader = can.ASCReader(str(out)) if fmt == "asc" else can.BLFReader(str(out))
    with reader:
        got = [(m.arbitration_id, bytes(m.data), m.is_rx) for m in reader]
    assert got == expected


def test_the_preview_is_drawn_from_the_example(tmp_path: Path) -> None:
    out = tmp_path / "preview.png"
    report = render_preview(EXAMPLE, out)
    assert report.candidates == 36 and report.image_size == (640, 360)
    with Image.open(out) as image:
        assert image.format == "PNG" and image.size == (1280, 720)
    assert out.stat().st_size < 400_000
    committed = ROOT / "docs" / "foxglove" / "preview.png"
    assert committed.exists() and committed.stat().st_size < 400_000
