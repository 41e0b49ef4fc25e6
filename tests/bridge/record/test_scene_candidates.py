"""`/scene/candidates` in a real log file: from an `/mpc/solver` record's `candidate` and the frame's
scores the writer draws every LVD-NMPC candidate (faint, coloured by score) and the driven one
(highlighted), as `perception.candidates` builds them; nothing for a policy without candidates."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from bridge.record import log_format as fmt
from bridge.record.json_records import MpcStats
from bridge.record.log_writer import LogWriter
from bridge.record.scene_candidates import CANDIDATES_PERIOD_S, CHOSEN_COLOUR
from bridge.sim.vehicle import route_message
from perception.candidates import CandidateSettings, build_candidates
from tests import samples
from vehicle.params import PASSENGER_CAR
from vehicle.sim.routes import params_for, road

pytestmark = pytest.mark.timeout(60)

NS = 1_000_000_000
SETTINGS = CandidateSettings()


def _solver(stamp: float, drive: dict[str, float | int] | None) -> dict[str, object]:
    return {"stamp": stamp, "solve_time_ms": 1.0, "qp_iterations": 10, "sqp_iterations": 1, "status": "solved",
            "cost": 1.0, "max_violation": 0.0, "max_slack": 0.0, "fallback": False, "fallback_reason": None,
            "consecutive_failures": 0, "stop_requested": False, "candidate": drive}  # fmt: skip


def _perception(scores: list[float]) -> dict[str, object]:
    state = {"stamp": samples.T0, "x": 0.0, "y": 0.0, "heading": 0.0, "speed": 5.0, "yaw_rate": 0.0, "steer": 0.0}
    return {"frame_stamp": samples.T0, "frame_seq": 0, "state": state, "c": 0.0, "w": 0.8, "steer": None,
            "obstacles": [], "scores": scores, "compute_ms": 3.0, "fresh": True, "latency_ms": 20.0}  # fmt: skip


def _write(tmp_path: Path, candidates: CandidateSettings | None) -> tuple[Path, dict[str, float | int], list[float]]:
    t0 = int(samples.T0 * NS)
    route = route_message(road("s-bend"), params_for("s-bend"), samples.T0, 0)
    start = route.waypoints[5]
    drive: dict[str, float | int] = {"index": 14, "x": start.x, "y": start.y + 0.3, "heading": 0.0,
                                     "speed": 6.0, "allowed": 10.0}  # fmt: skip
    scores = [float(q) for q in np.linspace(-1.0, 0.5, SETTINGS.count)]
    with LogWriter(tmp_path, "candidates", vehicle=PASSENGER_CAR, candidates=candidates) as writer:
        writer.write(route, t0)
        writer.write_json(fmt.PERCEPTION_TOPIC, "lvd.Perception", _perception(scores), log_time_ns=t0)
        for i in range(50):  # control steps at 50 Hz for 1 s
            record = _solver(samples.T0 + i / 50, drive)
            writer.write_json(fmt.SOLVER_TOPIC, "lvd.MpcStats", record, log_time_ns=t0 + i * NS // 50)
    (part,) = sorted(writer.run_dir.glob("part-*.mcap"))
    return part, drive, scores


def _candidate_scenes(part: Path) -> list[SceneUpdate]:
    with part.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        (channel,) = [c for c in summary.channels.values() if c.topic == fmt.SCENE_CANDIDATES_TOPIC]
        assert summary.schemas[channel.schema_id].name == "foxglove.SceneUpdate"
        return [SceneUpdate.FromString(m.data) for _, _, m in reader.iter_messages(topics=[fmt.SCENE_CANDIDATES_TOPIC])]


def test_every_candidate_is_drawn_and_the_driven_one_highlighted(tmp_path: Path) -> None:
    part, drive, scores = _write(tmp_path, SETTINGS)
    scenes = _candidate_scenes(part)
    assert len(scenes) == pytest.approx(1.0 / CANDIDATES_PERIOD_S, abs=1)  # throttled, not one per step
    every, chosen = scenes[0].entities
    assert (every.id, chosen.id) == ("plan/candidates", "plan/candidates/chosen")
    assert len(every.lines) == SETTINGS.count and len(chosen.lines) == 1
    # the candidates the policy would build from the same inputs
    route = route_message(road("s-bend"), params_for("s-bend"), samples.T0, 0)
    xy = np.array([(w.x, w.y) for w in route.waypoints])
    pose = (drive["x"], drive["y"], drive["heading"])
    expected = build_candidates(xy, pose, float(drive["speed"]), float(drive["allowed"]), PASSENGER_CAR, SETTINGS)
    line = chosen.lines[0]
    got = np.array([(p.x, p.y) for p in line.points])
    np.testing.assert_allclose(got, expected.path[int(drive["index"]), :, :2], atol=1e-9)
    assert (line.color.r, line.color.g, line.color.b, line.color.a) == pytest.approx(CHOSEN_COLOUR)
    meta = {m.key: m.value for m in chosen.metadata}
    assert meta["index"] == "14" and json.loads(meta["scores"]) == pytest.approx(scores, abs=1e-4)
    # faint and thinner; the lowest score red, the highest green
    assert all(x.color.a < 0.5 and x.thickness < line.thickness for x in every.lines)
    lowest, highest = every.lines[0].color, every.lines[-1].color
    assert lowest.r > 0.9 and lowest.g < 0.1 and highest.g > 0.9 and highest.r < 0.1
    assert np.array([(p.x, p.y) for p in every.lines[-1].points])[-1] == pytest.approx(expected.path[-1, -1, :2])


def test_no_candidates_without_the_policy_s_settings(tmp_path: Path) -> None:
    part, _, _ = _write(tmp_path, None)
    assert _candidate_scenes(part) == []


def test_the_solver_record_with_a_candidate_fits_its_model() -> None:
    drive = {"index": 3, "x": 1.0, "y": 2.0, "heading": 0.1, "speed": 4.0, "allowed": 9.0}
    MpcStats.model_validate(_solver(1.0, drive))
    MpcStats.model_validate({k: v for k, v in _solver(1.0, None).items() if k != "candidate"})  # an older log
