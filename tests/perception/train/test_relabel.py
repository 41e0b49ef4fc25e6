"""Relabelling a dataset under other candidate settings: the same settings give the same labels
bit for bit (the shard's states rebuild the drive exactly enough), a shorter sight changes what the
teacher scores and how fast level 1 drives, and everything not truth-based is kept."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from perception.candidates import CandidateSettings
from perception.train.relabel import relabel_dataset
from tests.perception.train.tiny import make_tiny_dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2)


def _shards(root: Path) -> list[dict[str, np.ndarray]]:
    meta = json.loads((root / "meta.json").read_text())
    out = []
    for name in meta["shards"]:
        with np.load(root / name) as z:
            out.append({k: z[k] for k in z.files})
    return out


def test_the_same_settings_give_the_same_labels(tiny: Path, tmp_path: Path) -> None:
    meta = relabel_dataset(tiny, tmp_path / "same", CandidateSettings(), report=lambda _: None)
    assert (
        meta["relabelled_from"] == str(tiny)
        and meta["shards"] == json.loads((tiny / "meta.json").read_text())["shards"]
    )
    for old, new in zip(_shards(tiny), _shards(tmp_path / "same"), strict=True):
        assert set(old) == set(new)
        for key in ("scores", "allowed", "w"):
            np.testing.assert_allclose(new[key], old[key], atol=1e-4, err_msg=key)
        np.testing.assert_array_equal(new["frames"], old["frames"])


def test_a_shorter_sight_changes_the_truth_labels_only(tiny: Path, tmp_path: Path) -> None:
    short = CandidateSettings(sight=8.0)
    meta = relabel_dataset(tiny, tmp_path / "short", short, report=lambda _: None)
    assert meta["candidates"] == asdict(short)
    assert json.loads((tmp_path / "short" / "meta.json").read_text())["candidates"]["sight"] == 8.0
    olds, news = _shards(tiny), _shards(tmp_path / "short")
    assert any(not np.allclose(o["allowed"], n["allowed"]) for o, n in zip(olds, news, strict=True))
    for old, new in zip(olds, news, strict=True):
        assert np.all(new["allowed"] <= old["allowed"] + 1e-4)  # less road seen: never faster
        for key in ("frames", "pilot", "states", "reference", "c", "steer", "t"):
            np.testing.assert_array_equal(new[key], old[key], err_msg=key)


def test_relabel_names_bad_input(tmp_path: Path, tiny: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not a dataset directory"):
        relabel_dataset(tmp_path, tmp_path / "out", CandidateSettings())
    with pytest.raises(ValueError, match="another directory"):
        relabel_dataset(tiny, tiny, CandidateSettings())
