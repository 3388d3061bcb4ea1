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
