"""`lvd sim record`: expert episodes in simulated time, logged and read back."""

from __future__ import annotations

import contextlib
import io
import math
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

import can
import cv2
import numpy as np
import pytest

from bridge.cli.main import main
from bridge.record.log_format import CAN_TX_TOPIC
from bridge.sim.record import EPISODE_TOPIC, LABELS_TOPIC, held_out_seed_warning
from bridge.wire.messages import CameraFrame, Odometry, Route
from replay.log.reader import read_log
from vehicle.can_db import LONGITUDINAL_COMMAND, STEERING_COMMAND, FrameDecoder, database, frame_spec
from vehicle.params import preset
from vehicle.sim.routes import ROUTES, road
from vehicle.sim.world import EVAL_SEED_START, VALIDATION_SEED_START

ROUTES_RECORDED = ("model-s-bend", "arc-left-r30")  # short; seed 2 reaches the goal on both
SEED = 2


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, str]:
    out = tmp_path_factory.mktemp("sim-record")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(["sim", "record", "--routes", ",".join(ROUTES_RECORDED), "--episodes", "1", "--seed", str(SEED),
                   "-o", str(out), "--jobs", "2"])  # fmt: skip
    return out, rc, err.getvalue()


def _records(run_dir: Path) -> dict[str, list[Any]]:
    by_topic: dict[str, list[Any]] = defaultdict(list)
    for rec in read_log(run_dir):
        by_topic[rec.topic].append(rec)
    return by_topic


def _run_dir(out: Path, route: str) -> Path:
    dirs = sorted(out.glob(f"*-{route}-{SEED}"))
    assert len(dirs) == 1, sorted(out.iterdir())
    return dirs[0]


def test_cli_records_one_run_directory_per_episode(recorded: tuple[Path, int, str]) -> None:
    out, rc, err = recorded
    assert rc == 0
    assert len(list(out.iterdir())) == len(ROUTES_RECORDED)
    lines = err.splitlines()
    for route in ROUTES_RECORDED:  # completion order (two worker processes)
        progress = re.compile(rf"\[[12]/2\] {route} seed {SEED}: GOAL in [0-9.]+ s sim, [0-9.]+ s wall")
        assert any(progress.fullmatch(line) for line in lines), err
    assert any(line.startswith("recorded 2 episodes (2 GOAL)") for line in lines), err
    assert "WARNING" not in err


@pytest.mark.parametrize("route", ROUTES_RECORDED)
def test_recorded_episode_reads_back(recorded: tuple[Path, int, str], route: str) -> None:
    out, _, _ = recorded
    params = preset(ROUTES[route].preset)
    topics = _records(_run_dir(out, route))

    episode = [r.value for r in topics[EPISODE_TOPIC]]
    assert len(episode) == 1
    assert episode[0]["route"] == route and episode[0]["seed"] == SEED
    assert episode[0]["outcome"] == "GOAL"
    duration = float(episode[0]["duration"])
    assert duration > 1.0

    routes = [r.value for r in topics["/lvd/route"]]
    assert len(routes) == 1 and isinstance(routes[0], Route)
    assert routes[0].route_id == route
    assert routes[0].waypoints[-1].s == pytest.approx(road(route).length)

    frames = [r.value for r in topics["/lvd/camera/front"]]
    assert all(isinstance(f, CameraFrame) for f in frames)
    assert len(frames) == pytest.approx(30.0 * duration, abs=2)
    for f in frames[:: max(1, len(frames) // 8)]:
        image = cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape == (360, 640, 3)
        assert f.intrinsics is not None and f.width == 640 and f.height == 360
    assert [f.seq for f in frames] == list(range(len(frames)))

    odometry = [r.value for r in topics["/lvd/odometry"]]
    assert all(isinstance(o, Odometry) for o in odometry)
    stamps = np.array([o.stamp for o in odometry])
    assert len(odometry) / (stamps[-1] - stamps[0]) == pytest.approx(100.0, rel=0.02)
    assert np.median(np.diff(stamps)) == pytest.approx(0.01, abs=1e-6)
    assert max(o.speed for o in odometry) > 0.3 * params.max_speed

    can_tx = [r.value for r in topics[CAN_TX_TOPIC]]
    assert all(isinstance(m, can.Message) and not m.is_rx for m in can_tx)
    by_name: dict[str, list[dict[str, Any]]] = defaultdict(list)
    decoders = {name: FrameDecoder(frame_spec(name)) for name in (STEERING_COMMAND, LONGITUDINAL_COMMAND)}
    for m in can_tx:
        name = str(database().get_message_by_frame_id(m.arbitration_id).name)
        decoded = database().decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
        assert decoders[name].decode(bytes(m.data)).status.accepted  # E2E: CRC and counter
        assert isinstance(decoded, dict)
        by_name[name].append(decoded)
    assert set(by_name) == {STEERING_COMMAND, LONGITUDINAL_COMMAND}
    for name, signals in by_name.items():
        assert len(signals) == pytest.approx(100.0 * duration, abs=2), name
        assert signals[0]["Enable"] == 0  # the enable edge
        assert all(s["Enable"] == 1 for s in signals[1:]), name
    assert all(abs(s["SteeringAngleCmd"]) <= params.max_steer + 1e-4 for s in by_name[STEERING_COMMAND])
    assert max(abs(s["SteeringAngleCmd"]) for s in by_name[STEERING_COMMAND]) > 0.01
    assert all(0.0 <= s["TargetSpeed"] <= params.max_speed + 1e-2 for s in by_name[LONGITUDINAL_COMMAND])

    labels = [r.value for r in topics[LABELS_TOPIC]]
    assert len(labels) == len(frames)
    assert [lab["stamp"] for lab in labels] == pytest.approx([f.stamp for f in frames])
    assert all(0.0 <= lab["w"] <= 1.0 and math.isfinite(lab["c"]) for lab in labels)
    assert max(lab["w"] for lab in labels) > 0.3
    # the curves show in c: model-s-bend R 2.5 m, arc-left-r30 R 30 m (left: c > 0)
    radius = 2.5 if route == "model-s-bend" else 30.0
    assert max(abs(lab["c"]) for lab in labels) == pytest.approx(1 / radius, rel=0.5)


def test_held_out_seeds_warn() -> None:
    assert held_out_seed_warning(range(10)) is None
    assert held_out_seed_warning(range(VALIDATION_SEED_START - 3, VALIDATION_SEED_START)) is None
    warning = held_out_seed_warning(range(VALIDATION_SEED_START - 1, VALIDATION_SEED_START + 2))
    assert warning is not None and "2 of the seeds" in warning and "validation" in warning
    warning = held_out_seed_warning(range(EVAL_SEED_START - 1, EVAL_SEED_START + 2))
    assert warning is not None and "3 of the seeds" in warning and "evaluation" in warning
