"""Helpers of the output-writer tests: the glTF-Validator runner, PNG code reading, the viewer."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np


def run_validator(viewer: Path, *files) -> list[dict]:
    """Khronos glTF-Validator reports (tools/viewer/validate.mjs) of ``files``."""
    p = subprocess.run(["node", str(viewer / "validate.mjs"), *map(str, files)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode in (0, 1), f"validator crashed (status {p.returncode}): {p.stderr or p.stdout}"
    return json.loads(p.stdout)


def read_codes(path) -> np.ndarray:
    """The integer codes stored in a PNG (uint8 or uint16 as written), (H, W, C)."""
    from svbrdf_tool.io.images import image_spec, read_image

    _, _, _, fmt = image_spec(path)
    if fmt == "uint16":
        return read_image(path, dtype="uint16").astype(np.int64)
    assert fmt == "uint8", f"{path}: unexpected pixel format {fmt}"
    return np.rint(read_image(path) * 255).astype(np.int64)


def usd_validation_errors(path) -> tuple[list[str], list[str]]:
    """Findings of every registered ``pxr.UsdValidation`` validator on the stage at ``path``.

    Returns ``(errors, excluded)``: ``errors`` as "Name: message" strings; ``excluded`` the shader
    ids of the ``MissingShaderIdInRegistry`` findings for MaterialX ``ND_*`` shaders, which the
    usd-core wheel (no MaterialX plugin) cannot resolve although the ids are valid (FIELD-NOTES).
    """
    from pxr import Usd, UsdShade, UsdValidation

    reg = UsdValidation.ValidationRegistry()
    ctx = UsdValidation.ValidationContext(reg.GetOrLoadAllValidators())
    stage = Usd.Stage.Open(str(path))
    errors, excluded = [], []
    for e in ctx.Validate(stage):
        if e.GetName() == "MissingShaderIdInRegistry":
            prims = [s.GetPrim() if s.GetPrim() else s.GetProperty().GetPrim() for s in e.GetSites()]
            prims = [p for p in prims if p]
            ids = [UsdShade.Shader(p).GetIdAttr().Get() for p in prims]
            if ids and all(str(i).startswith("ND_") for i in ids):
                excluded += [str(i) for i in ids]
                continue
        errors.append(f"{e.GetName()}: {e.GetMessage()}")
    return errors, excluded
