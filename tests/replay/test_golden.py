"""Process replay (openpilot's idea): the golden demo log re-run through today's pipeline must give
the same controller output. A change that alters it fails here with a readable diff; regenerate the
reference deliberately with `pytest tests/replay/test_golden.py --update-refs` (it drives the demo
again and replaces tests/data/golden-demo/)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from bridge.demo import run_demo
from replay.log_diff import Tolerances, diff_logs
from replay.rerun import PLAN_TOPIC, rerun_log

pytestmark = pytest.mark.timeout(300)

GOLDEN = Path(__file__).resolve().parent.parent / "data" / "golden-demo"
GOLDEN_ROUTE = "straight"
GOLDEN_SEED = 1_000_001
GOLDEN_SECONDS = 3.0  # s of simulated driving after the daemon started: ~3 MB in the repository
# the re-run is deterministic; the float tolerance only absorbs JSON's shortest round-trip repr
TOLERANCES = Tolerances(atol=1e-9, rtol=1e-9)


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
    assert GOLDEN.exists(), "no golden log: run `pytest tests/replay/test_golden.py --update-refs`"
    report = rerun_log(GOLDEN, tmp_path / "rerun")
    assert report.output is not None
    assert report.steps > 100 and report.frames > 50
    assert report.missing_frames == 0
    diff = diff_logs(GOLDEN, report.output, TOLERANCES, topics=[PLAN_TOPIC])
    assert diff.same, "the controller's output changed against the golden log:\n" + diff.format()
