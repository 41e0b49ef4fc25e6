"""`lvd log export --format csv`: one CSV per numeric channel, flattened columns, exact values."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from bridge.record.log_writer import LogWriter
from replay.log.cli import main as log_cli
from replay.log.csv_export import csv_name, export_csv, flatten
from tests import samples

pytestmark = pytest.mark.timeout(60)

LT0 = 1_760_000_000_000_000_000


def make_log(directory: Path) -> Path:
    with LogWriter(directory, "csv", chunk_size=8 * 1024) as writer:
        for i in range(30):
            t = LT0 + i * 10_000_000
            writer.write(samples.odometry(i), t)
            writer.write_can(samples.can_frame(i, is_rx=True), t + 1)
            if i % 10 == 0:
                writer.write(samples.plan(i), t + 2)
                writer.write(samples.status(i), t + 3)
                writer.write(samples.camera(i, 200), t + 4)
                writer.write_json(
                    "/mpc/solver", "lvd.SolverStats", {"iterations": i, "cost": 0.5 * i}, log_time_ns=t + 5
                )
    return writer.parts[0]


def read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_numeric_channels_become_csv_files(tmp_path: Path) -> None:
    log_path = make_log(tmp_path / "logs")
    seen: list[int] = []
    report = export_csv(log_path, tmp_path / "out", progress=lambda n, _t: seen.append(n))
    assert set(report.files) == {
        "/lvd/odometry",
        "/lvd/plan",
        "/lvd/status",
        "/mpc/solver",
        "/can/decoded/SteeringStatus",
    }  # not the camera, raw CAN, Foxglove protobuf channels or events
    assert report.rows["/lvd/odometry"] == 30 and report.rows["/lvd/plan"] == 3
    assert seen and seen[-1] > 0 and not report.damage

    odometry = read(tmp_path / "out" / "lvd.odometry.csv")
    assert list(odometry[0])[:4] == ["log_time_s", "stamp", "seq", "x"]
    assert "sigma.heading" in odometry[0]
    row = odometry[7]
    expected = samples.odometry(7)
    assert float(row["log_time_s"]) == pytest.approx((LT0 + 7 * 10_000_000) / 1e9, abs=1e-6)
    assert float(row["x"]) == expected.x and float(row["sigma.x"]) == expected.sigma.x
    assert int(row["seq"]) == 7

    plan = read(tmp_path / "out" / "lvd.plan.csv")[1]
    expected_plan = samples.plan(10)
    assert float(plan["curvature"]) == expected_plan.curvature and float(plan["width"]) == expected_plan.width
    assert float(plan["desired_path.3.x"]) == expected_plan.desired_path[3].x
    assert float(plan["solver.cost"]) == expected_plan.solver.cost and plan["solver.status"] == "solved"
    assert float(plan["q_diag.2"]) == 0.5

    status = read(tmp_path / "out" / "lvd.status.csv")[0]
    assert status["inputs.camera.alive"] == "True" and status["inputs.odometry.age_s"] == ""
    signals = read(tmp_path / "out" / "can.decoded.SteeringStatus.csv")
    assert float(signals[5]["MeasuredAngle"]) == pytest.approx(0.005, abs=1e-3)
    assert read(tmp_path / "out" / "mpc.solver.csv")[2]["iterations"] == "20"


def test_topics_and_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log_path = make_log(tmp_path / "logs")
    out = tmp_path / "sel"
    assert log_cli(["log", "export", str(log_path), "--format", "csv", "--out", str(out), "--topics", "/can/rx"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["can.rx.csv"]
    rows = read(out / "can.rx.csv")
    assert len(rows) == 30 and rows[0]["is_rx"] == "True" and rows[0]["data"] == samples.can_frame(0).data.hex()
    captured = capsys.readouterr()
    assert "can.rx.csv  30 rows" in captured.out and "message(s) read" in captured.err


def test_a_truncated_log_exports_what_is_readable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log_path = make_log(tmp_path / "logs")
    cut = tmp_path / "cut.mcap"
    data = log_path.read_bytes()
    cut.write_bytes(data[: len(data) // 4])  # inside the data section (the summary is half the file)
    report = export_csv(cut, tmp_path / "cut-csv")
    assert 0 < report.rows["/lvd/odometry"] < 30
    assert any("truncated" in line for line in report.damage)
    assert log_cli(["log", "export", str(cut), "--quiet"]) == 0
    assert (tmp_path / "cut-csv" / "lvd.odometry.csv").exists()
    assert "truncated" in capsys.readouterr().err


def test_flatten_and_names() -> None:
    assert flatten({"a": {"b": 1, "c": [2, {"d": None}]}}) == {"a.b": 1, "a.c.0": 2, "a.c.1.d": None}
    assert csv_name("/can/decoded/SteeringStatus") == "can.decoded.SteeringStatus.csv"


def test_an_unknown_topic_is_an_error_that_lists_the_logs_channels(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log_path = make_log(tmp_path / "logs")
    assert log_cli(["log", "export", str(log_path), "--topics", "/nope", "/lvd/odometry", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no channel /nope" in err and "/lvd/odometry" in err.split("its channels:")[1]
    assert not (tmp_path / "logs" / (log_path.stem + "-csv")).exists()  # nothing half-written
