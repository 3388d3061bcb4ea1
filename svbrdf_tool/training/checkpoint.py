"""Safe checkpoints and the run directory (layout in docs/training.md).

A checkpoint is ``NAME.pt`` -- ``torch.save`` of plain containers (dicts, lists, ints,
floats, strings) and tensors only: state dicts, optimiser state, RNG states as uint8
tensors -- plus a JSON sidecar ``NAME.json`` with the human-readable metadata.  Both
are written to a temporary file and renamed, so a crash never leaves a torn
checkpoint.  :func:`load_checkpoint` uses ``torch.load(weights_only=True)``: no
arbitrary pickle is ever executed.

A finished run holds ``model.pt`` + ``model.json`` (the eval-mode main network and its
architecture); :func:`load_trained_model` rebuilds it (the ONNX exporter's entry point,
with :func:`svbrdf_tool.training.models.export_weights`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from ..errors import InputError
from ..schema import read_json
from .models import Arch, CaptureNet

MODEL_FORMAT = "svbrdf-tool/trained-model"
MODEL_VERSION = 1


def write_json_atomic(path: Path, doc: dict) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=False) + "\n")
    os.replace(tmp, path)


def save_checkpoint(path: Path, payload: dict, meta: dict) -> None:
    """Write ``path`` (.pt, tensors and plain containers) and its ``.json`` sidecar atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    write_json_atomic(path.with_suffix(".json"), meta)


def load_checkpoint(path: Path, map_location="cpu") -> tuple[dict, dict]:
    """``(payload, meta)`` of a checkpoint; ``torch.load(weights_only=True)`` (no arbitrary pickle)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # a torn, foreign or unsafe file
        raise InputError(f"cannot load checkpoint safely ({type(e).__name__}: {e})", path) from None
    side = path.with_suffix(".json")
    meta = read_json(side) if side.is_file() else {}
    if not isinstance(meta, dict):
        raise InputError("checkpoint metadata is not a JSON object", side)
    return payload, meta


def save_trained_model(run_dir: Path, model: CaptureNet, meta: dict) -> None:
    """``model.pt`` (eval-mode state dict) + ``model.json`` (format, arch, and ``meta``)."""
    doc = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "arch": model.arch.to_json(), **meta}
    save_checkpoint(Path(run_dir) / "model.pt", {"model": model.state_dict()}, doc)


def load_trained_model(run_dir, map_location="cpu") -> tuple[CaptureNet, dict]:
    """Rebuild the trained main network of a run directory, in eval mode; ``(model, model.json)``."""
    run_dir = Path(run_dir)
    path = run_dir / "model.pt"
    if not path.is_file():
        raise InputError("no trained model here (model.pt missing: has the run finished?)", run_dir)
    payload, meta = load_checkpoint(path, map_location)
    if meta.get("format") != MODEL_FORMAT:
        raise InputError(f"model.json is not a {MODEL_FORMAT} file", run_dir / "model.json")
    if int(meta.get("version", 0)) > MODEL_VERSION:
        raise InputError(f"model.json version {meta.get('version')} is newer than this tool ({MODEL_VERSION})",
                         run_dir / "model.json")
    try:
        arch = Arch.from_json(meta["arch"])
        model = CaptureNet(arch)
        model.load_state_dict(payload["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise InputError(f"model.pt does not match model.json ({e})", path) from None
    model.freeze_latent_transform()
    model.eval()
    return model, meta
