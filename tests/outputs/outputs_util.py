"""Helpers of the output-writer tests: the glTF-Validator runner, PNG code reading, the viewer."""

from __future__ import annotations

import json
import os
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
    usd-core wheel (no MaterialX plugin) cannot resolve although the ids are valid (docs/materials.md, Validation).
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


def run_node_tool(script: Path, spec_path: Path, spec: dict, timeout_s: float, chromium: str | None) -> dict:
    """Write ``spec`` to ``spec_path``, run ``node script spec_path`` (the browser: ``chromium``) and
    return the JSON it prints."""
    spec_path.write_text(json.dumps(spec))
    env = {**os.environ, **({"CHROMIUM": chromium} if chromium else {})}
    p = subprocess.run(["node", str(script), str(spec_path)], capture_output=True, text=True, timeout=timeout_s, env=env)
    assert p.returncode == 0, f"{script.name} failed ({p.returncode}): {p.stderr[-3000:]}"
    return json.loads(p.stdout)


def check_page(viewer: Path, url: str, steps: list[dict], out_dir: Path, chromium: str | None = None,
               width: int = 1100, height: int = 900, timeout_s: float = 400) -> dict:
    """Open ``url`` in headless Chromium and run ``steps`` on it (tools/viewer/page_check.mjs, which
    says what a step is); returns its report: ``steps`` (each step's result), ``console``, ``requests``, ``failed``."""
    spec = {"url": url, "width": width, "height": height, "steps": steps}
    return run_node_tool(viewer / "page_check.mjs", out_dir / "page.json", spec, timeout_s, chromium)


def render_gltf(viewer: Path, jobs: list[dict], out_dir: Path, width: int = 256, height: int = 256,
                timeout_s: float = 300, chromium: str | None = None) -> tuple[list[dict], list[np.ndarray]]:
    """Render glTF files with three.js in headless Chromium (tools/viewer/render.mjs).

    ``jobs``: dicts with ``gltf``, ``camera``, ``light`` ... (see render.mjs); ``out`` defaults to
    ``out_dir/job<k>.png``; ``chromium`` is the browser binary (default: render.mjs's).  Returns ``(results, images)``: render.mjs's per-job report and each
    screenshot as (H, W, 3) float64 *linear* RGB (sRGB-decoded from the 8-bit PNG).
    """
    from svbrdf_tool.io.images import read_image
    from svbrdf_tool.outputs.textures import srgb_decode

    jobs = [{**j, "gltf": str(j["gltf"]), "out": str(j.get("out", out_dir / f"job{k}.png"))} for k, j in enumerate(jobs)]
    report = run_node_tool(viewer / "render.mjs", out_dir / "jobs.json", {"width": width, "height": height, "jobs": jobs},
                           timeout_s, chromium)
    images = [srgb_decode(read_image(j["out"], channels=3)) for j in jobs]
    return report["results"], images


def highlight_moments(specular: np.ndarray, floor: float = 0.1) -> dict:
    """Shape of a highlight from its image (H, W) of specular radiance (>= 0).

    Weights ``w = max(S - floor * max(S), 0)`` (the floor cuts the long GGX tails, whose
    second moment diverges logarithmically and would be truncated by the quad's edges), then
    the weighted centroid (col, row) and second central moments.  Returns ``centroid``,
    ``elongation`` = sqrt(lambda_max / lambda_min), ``axis_deg`` = angle of the major axis
    in image coordinates (atan2(row, col), mod 180), ``peak``.
    """
    s = np.asarray(specular, np.float64)
    w = np.maximum(s - floor * s.max(), 0.0)
    rows, cols = np.mgrid[: s.shape[0], : s.shape[1]]
    m = w.sum()
    c = np.array([(w * cols).sum() / m, (w * rows).sum() / m])
    dc, dr = cols - c[0], rows - c[1]
    cov = np.array([[(w * dc * dc).sum(), (w * dc * dr).sum()], [(w * dc * dr).sum(), (w * dr * dr).sum()]]) / m
    lam, vec = np.linalg.eigh(cov)
    major = vec[:, 1]
    return {
        "centroid": c,
        "elongation": float(np.sqrt(lam[1] / max(lam[0], 1e-12))),
        "axis_deg": float(np.degrees(np.arctan2(major[1], major[0])) % 180.0),
        "peak": float(s.max()),
    }


def axis_difference_deg(a: float, b: float) -> float:
    """Smallest difference between two axis angles (mod 180 degrees)."""
    d = abs(a - b) % 180.0
    return min(d, 180.0 - d)
