"""`lvd train all` end to end on tiny data: every stage, one DAgger round, the fine-tuning with the
free-distance head, one DAgger round driven with that head (on the curves only), the fine-tuning
with the route's offset map, the route candidates' Q-learning, the report and the weights; run
again, every stage resumes from what it wrote instead of redoing it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from bridge.cli.main import main
from perception.weights import load_lvd
from replay.train_stages import CURVE_ROUTES

SMOKE = [
    "train", "all", "--seed", "0", "--episodes", "2", "--epochs", "1", "--pilot-epochs", "1",
    "--max-steps", "1", "--max-time", "6.0", "--dagger-rounds", "1", "--dagger-episodes", "1",
    "--dagger-epochs", "1", "--dagger-seed", "600000", "--sight", "20", "--sight-tune", "--free-tune-epochs", "1",
    "--free-dagger-rounds", "1", "--free-dagger-episodes", "1", "--free-dagger-seed", "510000",
    "--final-epochs", "2", "--curve-rounds", "1", "--route-q-episodes", "1", "--route-q-iterations", "1",
    "--route-q-steps", "5", "--route-map-epochs", "1",
]  # fmt: skip


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    root = tmp_path_factory.mktemp("train-all")
    out, work = root / "models", root / "work"
    argv = [*SMOKE, "-o", str(out), "--work", str(work), "--report", str(root / "report.md")]
    assert main(argv) == 0
    return out, work, (root / "report.md").read_text()


def test_every_stage_writes_its_part(trained: tuple[Path, Path, str]) -> None:
    out, work, report = trained
    assert json.loads((work / "dataset" / "meta.json").read_text())["episodes"] == 2
    round_meta = json.loads((work / "dagger-1" / "meta.json").read_text())
    assert round_meta["episodes"] == 1 and round_meta["beta"] == 0.5 and round_meta["samples"] > 0
    assert (work / "dagger-1" / "learner.pt").exists()  # the network that drove the round
    # the round's fine-tuning continued the imitation's epochs: 1 + 1, the sight's: + 1
    assert torch.load(work / "dagger-1.ckpt", weights_only=False)["epoch"] == 2
    assert torch.load(work / "sight-20.ckpt", weights_only=False)["epoch"] == 3
    for part in ("dataset", "dagger-1"):  # relabelled for the sight
        assert json.loads((work / "sight-20" / part / "meta.json").read_text())["candidates"]["sight"] == 20.0
    net, meta = load_lvd(out / "lvd.pt")
    assert meta["stage"] == "imitation+dagger+sight+free-tune+free-dagger+route-map+route-q"
    assert meta["route_q"]["episodes"] == 1 and len(list((work / "route-q" / "experience").glob("*.npz"))) == 1
    assert "## Q-learning of the route candidates" in report and "| route-q |" in report
    assert meta["route_candidates"]["sight"] == 20.0
    # the free-distance head learnt with the rest for one more epoch, its range the candidates' sight
    assert net.free_head is not None and net.config.free_range == 20.0
    tuned = torch.load(work / "free-tune.ckpt", weights_only=False)
    assert tuned["epoch"] == 4 and np.isfinite(tuned["history"][-1]["val_mae_free"])
    assert "## Fine-tuned with the free-distance head" in report and "| free-tune |" in report
    # the round after it drove with the head: its learner file has one, its shards the free labels
    free_round = json.loads((work / "free-dagger-1" / "meta.json").read_text())
    assert free_round["episodes"] == 1 and free_round["beta"] == 0.25 and free_round["samples"] > 0
    assert free_round["routes"] == list(CURVE_ROUTES)  # --curve-rounds 1: the last (here the only) round
    learner, learner_meta = load_lvd(work / "free-dagger-1" / "learner.pt")
    assert learner.free_head is not None and learner_meta["stage"] == "free-tune"
    with np.load(next((work / "free-dagger-1").glob("dagger-1-*-510000.npz"))) as z:
        assert z["free"].shape[1] == net.config.free_outputs
    again = torch.load(work / "free-dagger-1.ckpt", weights_only=False)
    # the last round (here the only one) fine-tuned --final-epochs 2, not --dagger-epochs 1: 4 + 2
    assert again["epoch"] == 6 and np.isfinite(again["history"][-1]["val_mae_free"])
    assert again["settings"]["free_weight"] == 4.0 and tuned["settings"]["free_weight"] == 1.0
    # its fine-tuning over-sampled the curves' episodes; the free-distance fine-tuning before did not
    assert list(again["settings"]["focus_routes"]) == list(CURVE_ROUTES) and again["settings"]["focus_repeat"] == 2
    assert list(tuned["settings"]["focus_routes"]) == [] and tuned["settings"]["focus_repeat"] == 1
    assert "## DAgger with the free-distance head" in report and "| free-dagger |" in report
    assert "## DAgger" in report and "Round 1: the teacher's share beta 0.50" in report
    assert "## Relabelled for a sight of 20 m" in report
    assert "| dagger |" in report and "| sight |" in report  # their wall times in the stage table
    mapped = torch.load(work / "route-map.ckpt", weights_only=False)
    assert mapped["epoch"] == 7 and mapped["config"]["route_map"] and not again["config"]["route_map"]
    assert mapped["model"]["encoder.layers.0.weight"].shape[1] == 4 and mapped["settings"]["free_weight"] == 4.0
    assert net.config.route_map and "## Fine-tuned with the route's offset map" in report and "| route-map |" in report


def test_shipped_weights_are_the_last_stages(trained: tuple[Path, Path, str]) -> None:
    out, work, _ = trained
    net, _ = load_lvd(out / "lvd.pt")
    tuned = torch.load(work / "route-map.ckpt", weights_only=False)["model"]
    imitation = torch.load(work / "imitation.ckpt", weights_only=False)["model"]
    name = "reduce.weight"  # trained in imitation and in the fine-tuning; the Q-learning leaves it
    assert not torch.equal(tuned[name], imitation[name])  # the fine-tuning moved the network
    shipped = net.state_dict()[name].float()
    assert torch.allclose(shipped, tuned[name].float(), atol=0.05 * float(tuned[name].abs().max()) + 1e-6)
    driver, _ = load_lvd(work / "route-q" / "driver.pt")  # the network before the Q-learning, as it drove
    q = "q_out.3.weight"
    assert not torch.equal(net.state_dict()[q], driver.state_dict()[q])  # the Q-learning moved its layers


def test_a_second_run_resumes_every_stage(trained: tuple[Path, Path, str], capfd: pytest.CaptureFixture[str]) -> None:
    out, work, _ = trained
    shard = next((work / "dagger-1").glob("dagger-1-*.npz"))
    stamp = shard.stat().st_mtime_ns
    assert main([*SMOKE, "-o", str(out), "--work", str(work), "--report", str(out / "again.md")]) == 0
    err = capfd.readouterr().err
    assert "[dagger round 1" not in err and "[route-q 1/1]" not in err  # the shards were kept, nothing driven again
    assert "resumed" in err and shard.stat().st_mtime_ns == stamp
    assert "resumed free-tune.ckpt" in err.replace(str(work) + "/", "")
    assert "resumed free-dagger-1.ckpt" in err.replace(str(work) + "/", "")
    assert "resumed route-map.ckpt" in err.replace(str(work) + "/", "")


@pytest.mark.parametrize("bad", [["--curve-rounds", "-1"], ["--curve-repeat", "0"], ["--route-map-epochs", "-1"]])
def test_bad_round_options_are_refused_before_any_stage(tmp_path: Path, bad: list[str]) -> None:
    work = tmp_path / "work"
    assert main(["train", "all", *bad, "-o", str(tmp_path / "models"), "--work", str(work)]) == 2
    assert not work.exists()  # nothing was started
