"""Weight files: one torch.save file per model plus a `<file>.sha256` sidecar (sha256sum format).

A file holds {"format", "kind" ("lvd" | "pilotnet"), "config" (plain dict), "metadata" (JSON
types), "state_dict"}; floating-point tensors are stored as float16 by default (half the size;
the networks run in float32 after loading). Loading uses torch.load(weights_only=True) and
checks the file's sha256 against the sidecar and, when given, against an expected digest, so a
truncated, corrupted or swapped file raises WeightsError instead of loading.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from perception.lvd_net import LvdNet, LvdNetConfig
from perception.pilotnet import PilotNet, PilotNetConfig

FORMAT = 1
StrPath = str | os.PathLike[str]


class WeightsError(Exception):
    """A weight file is missing, fails its checksum or does not hold the expected model."""


def sidecar(path: StrPath) -> Path:
    """The checksum file of a weight file: `<path>.sha256`."""
    p = Path(path)
    return p.with_name(p.name + ".sha256")


def file_sha256(path: StrPath) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _kind(model: nn.Module) -> str:
    if isinstance(model, LvdNet):
        return "lvd"
    if isinstance(model, PilotNet):
        return "pilotnet"
    raise TypeError(f"save_model saves an LvdNet or a PilotNet, got {type(model).__name__}")


def save_model(
    model: nn.Module,
    path: StrPath,
    *,
    config: LvdNetConfig | PilotNetConfig,
    metadata: dict[str, Any] | None = None,
    half: bool = True,
) -> str:
    """Write `model` to `path` (atomically) and its sidecar; returns the file's sha256 hex digest.
    `metadata` must be JSON-serialisable (training command, seed, data, metrics...)."""
    kind = _kind(model)
    wanted = LvdNetConfig if kind == "lvd" else PilotNetConfig
    if not isinstance(config, wanted):
        raise TypeError(f"a {kind} model needs its own config type, got {type(config).__name__}")
    meta = dict(metadata or {})
    try:
        meta = json.loads(json.dumps(meta))  # plain types only, as weights_only loading needs
    except (TypeError, ValueError) as exc:
        raise ValueError(f"metadata must be JSON-serialisable: {exc}") from exc
    state = {
        k: (v.detach().to(torch.float16) if half and v.is_floating_point() else v.detach()).cpu().clone()
        for k, v in model.state_dict().items()
    }
    payload = {"format": FORMAT, "kind": kind, "config": config.to_dict(), "metadata": meta, "state_dict": state}
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, target)
    digest = file_sha256(target)
    side_tmp = tmp.with_name(sidecar(target).name + ".tmp")
    side_tmp.write_text(f"{digest}  {target.name}\n")
    os.replace(side_tmp, sidecar(target))
    return digest


def verify(path: StrPath, expected_sha256: str | None = None) -> str:
    """The file's sha256 after checking it against its sidecar and `expected_sha256`; WeightsError otherwise.
    Without a sidecar, `expected_sha256` is required."""
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"weight file {p} does not exist (produce it with `lvd train all --seed 0 --out models`)")
    actual = file_sha256(p)
    side = sidecar(p)
    if side.is_file():
        words = side.read_text().split()
        recorded = words[0].lower() if words else ""
        if recorded != actual:
            raise WeightsError(
                f"weight file {p} fails its checksum: sidecar {side} expects {recorded!r}, actual {actual}"
            )
    elif expected_sha256 is None:
        raise WeightsError(f"weight file {p} has no checksum sidecar {side} and no expected sha256 was given")
    if expected_sha256 is not None and expected_sha256.lower() != actual:
        raise WeightsError(
            f"weight file {p} is not the expected one: expected sha256 {expected_sha256}, actual {actual}"
        )
    return actual


def _read(path: StrPath, expected_sha256: str | None, kind: str) -> tuple[dict[str, Any], dict[str, Any]]:
    verify(path, expected_sha256)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling / zip error of a damaged file
        raise WeightsError(f"weight file {path} cannot be read: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise WeightsError(f"weight file {path} is not a format-{FORMAT} lvd-nmpc weight file")
    if payload.get("kind") != kind:
        raise WeightsError(f"weight file {path} holds a {payload.get('kind')!r} model, expected {kind!r}")
    return payload, dict(payload.get("metadata") or {})


def _load_state(model: nn.Module, state: dict[str, torch.Tensor], path: StrPath) -> None:
    ref = model.state_dict()
    cast = {k: v.to(ref[k].dtype) if k in ref else v for k, v in state.items()}
    try:
        model.load_state_dict(cast)
    except RuntimeError as exc:
        raise WeightsError(f"weight file {path} does not match the model: {exc}") from exc
    model.eval()


def load_lvd(path: StrPath, expected_sha256: str | None = None) -> tuple[LvdNet, dict[str, Any]]:
    """(LvdNet in eval mode, metadata) from a checked weight file; WeightsError on any problem."""
    payload, meta = _read(path, expected_sha256, "lvd")
    try:
        config = LvdNetConfig.from_dict(payload["config"])
    except (TypeError, ValueError, KeyError) as exc:
        raise WeightsError(f"weight file {path} has an invalid LvdNetConfig: {exc}") from exc
    net = LvdNet(config)
    _load_state(net, payload["state_dict"], path)
    return net, meta


def load_pilotnet(path: StrPath, expected_sha256: str | None = None) -> tuple[PilotNet, dict[str, Any]]:
    """(PilotNet in eval mode, metadata) from a checked weight file; WeightsError on any problem."""
    payload, meta = _read(path, expected_sha256, "pilotnet")
    try:
        config = PilotNetConfig.from_dict(payload["config"])
    except (TypeError, ValueError, KeyError) as exc:
        raise WeightsError(f"weight file {path} has an invalid PilotNetConfig: {exc}") from exc
    net = PilotNet(config)
    _load_state(net, payload["state_dict"], path)
    return net, meta
