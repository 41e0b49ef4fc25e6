"""Process replay (openpilot's idea): the golden demo log re-run through today's pipeline must give
the same controller output. A change that alters it fails here with a readable diff; regenerate the
reference deliberately with `pytest tests/replay/play/test_golden.py --update-refs` (it drives the demo
again and replaces tests/data/golden-demo/)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from bridge.sim.demo import run_demo
from replay.log.diff import Tolerances, diff_logs
from replay.play.rerun import PLAN_TOPIC, rerun_log

pytestmark = pytest.mark.timeout(300)

GOLDEN = Path(__file__).resolve().parents[2] / "data" / "golden-demo"
GOLDEN_ROUTE = "straight"
GOLDEN_SEED = 1_000_001
GOLDEN_SECONDS = 3.0  # s of simulated driving after the daemon started: ~3 MB in the repository
# The re-run is deterministic on one machine (1e-9 passes), not across CPUs: torch's float32 kernels
# are chosen per instruction set (ATen's SIMD level, oneDNN's ISA) and sum in other orders. Forcing
# other levels here (ATEN_CPU_CAPABILITY=default, ONEDNN_MAX_CPU_ISA=SSE41) moved the plans by up to
# 1e-5 (curvature by 3e-9 1/m, the solver's cost by 1e-5 relative), so 1e-4 holds across x86 CPUs
# with margin; a change to the controller or the network moves them by far more.
TOLERANCES = Tolerances(atol=1e-4, rtol=1e-4)


async def _regenerate(tmp_path: Path) -> None:
    result = await run_demo(
        route=GOLDEN_ROUTE,
        policy="lvd-nmpc",
        seed=GOLDEN_SEED,
        duration=GOLDEN_SECONDS,
        out=tmp_path / "demo",
        # a deadline fallback is a timing decision that an offline re-run cannot reproduce
        overrides=("mpc.deadline_s=null", "log.raw_can=false"),
    )
    assert result.log_dir is not None
    if GOLDEN.exists():
        shutil.rmtree(GOLDEN)
    shutil.copytree(result.log_dir, GOLDEN)


async def test_rerun_of_the_golden_log_reproduces_its_plans(tmp_path: Path, request: pytest.FixtureRequest) -> None:
    if request.config.getoption("--update-refs"):
        await _regenerate(tmp_path)
    assert GOLDEN.exists(), "no golden log: run `pytest tests/replay/play/test_golden.py --update-refs`"
    report = rerun_log(GOLDEN, tmp_path / "rerun")
    assert report.output is not None
    assert report.steps > 100 and report.frames > 50
    assert report.missing_frames == 0
    diff = diff_logs(GOLDEN, report.output, TOLERANCES, topics=[PLAN_TOPIC])
    assert diff.same, "the controller's output changed against the golden log:\n" + diff.format()


@pytest.mark.parametrize("mode", ["thread", "inline"])
def test_every_perception_mode_gives_the_same_plans(mode: str) -> None:
    # the default runs perception in a child process that reads ahead; the others must agree with it
    child = rerun_log(GOLDEN, None, mode="process")
    other = rerun_log(GOLDEN, None, mode=mode)  # type: ignore[arg-type]
    assert (other.steps, other.frames, other.missing_frames) == (child.steps, child.frames, child.missing_frames)
    timing = {"solver": {"solve_time_ms"}}  # the one field that is not a result
    assert [p.model_dump(exclude=timing) for p in other.plans] == [p.model_dump(exclude=timing) for p in child.plans]


def test_a_perception_child_that_cannot_start_is_a_clear_error() -> None:
    from bridge.daemon.perception_process import PerceptionSpec
    from control.policies.factory import DEFAULT_LVD_WEIGHTS, DEFAULT_PILOTNET_WEIGHTS
    from replay.play.rerun import RerunError, _Child
    from vehicle.params import PASSENGER_CAR

    spec = PerceptionSpec("no-such-policy", PASSENGER_CAR, DEFAULT_LVD_WEIGHTS, DEFAULT_PILOTNET_WEIGHTS)
    with pytest.raises(RerunError, match="perception process failed to start: PolicyError: unknown policy"):
        _Child(GOLDEN, spec, records=False)


def test_rerun_with_a_bad_weight_file_says_so(tmp_path: Path) -> None:
    import subprocess
    import sys

    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a weight file")
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.cli.main", "replay", "rerun", str(GOLDEN), "--weights", str(broken)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "lvd replay rerun: error:" in proc.stderr and "checksum" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_log_from_before_int8_inference_reruns_in_float32() -> None:
    """Logs written before `models.int8_inference` existed ran the network in float32: their
    re-run must too, or it would not reproduce them. A log that names the setting keeps it."""
    from bridge.daemon.config import DaemonSettings, settings_json
    from replay.play.rerun import logged_settings

    config = settings_json(DaemonSettings())
    assert config["models"]["int8_inference"] is True
    assert logged_settings(config).models.int8_inference is True
    del config["models"]["int8_inference"]
    assert logged_settings(config).models.int8_inference is False


def test_a_log_from_before_dct_decoding_reruns_on_full_size_frames() -> None:
    """Likewise `models.jpeg_dct_decode`: older logs' frames were decoded at full size."""
    from bridge.daemon.config import DaemonSettings, settings_json
    from replay.play.rerun import logged_settings

    config = settings_json(DaemonSettings())
    assert logged_settings(config).models.jpeg_dct_decode is True
    del config["models"]["jpeg_dct_decode"]
    settings = logged_settings(config)
    assert settings.models.jpeg_dct_decode is False and settings.models.int8_inference is True


def test_a_topic_filtered_read_gives_the_same_messages_as_a_full_one() -> None:
    """The filtered chunk walk (the wanted channels' records parsed, the camera frames stepped
    over) yields exactly the full read's messages of those topics, in the same order."""
    from replay.log.reader import read_log

    topics = ["/lvd/plan", "/lvd/route", "/perception"]
    full = [(r.topic, r.log_time_ns, r.sequence, r.value) for r in read_log(GOLDEN) if r.topic in topics]
    filtered = [(r.topic, r.log_time_ns, r.sequence, r.value) for r in read_log(GOLDEN, topics=topics)]
    assert len(filtered) > 100 and filtered == full  # a drive of a few seconds: plans at 10-50 Hz
