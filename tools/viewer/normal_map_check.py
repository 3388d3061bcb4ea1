"""Measure how far a normal-map tilt moves the highlight in three.js, with and without
KHR_materials_anisotropy (the figures quoted in docs/materials.md).

    python tools/viewer/normal_map_check.py

A uniform isotropic-looking sample (alpha 0.03, ax = 1.05 ay) whose normal map tilts the
normal by 3 degrees towards +x, seen from straight above (camera 0.5 m, fov 26 degrees,
256 px) under a directional light travelling straight down.  Physics puts the highlight at
x = -H tan(6 deg), 58 px left of the centre.  Prints the measured shift of the highlight's
centroid for the glTF written with anisotropy="auto" (extension present) and "never".
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SIZE, H, FOV, TILT = 256, 0.5, 26.0, 3.0


def main() -> int:
    from svbrdf_tool.io.images import read_image
    from svbrdf_tool.outputs import write_gltf
    from svbrdf_tool.outputs.textures import srgb_decode
    from svbrdf_tool.svbrdf import SVBRDF

    r = 32
    tau = np.deg2rad(TILT)
    n = np.broadcast_to([np.sin(tau), 0, np.cos(tau)], (r, r, 3)).astype(np.float32)
    t = np.broadcast_to([np.cos(tau), 0, -np.sin(tau)], (r, r, 3)).astype(np.float32)
    rough = np.broadcast_to([0.03 * 1.05, 0.03], (r, r, 2)).astype(np.float32)
    sv = SVBRDF(diffuse_albedo=np.full((r, r, 3), 0.1, np.float32), specular_albedo=np.ones((r, r, 3), np.float32),
                normal=n, tangent=t, roughness=rough, mask=np.ones((r, r), bool))
    cam = {"position": [0, H, 0], "target": [0, 0, 0], "up": [0, 0, -1], "fov_deg": FOV}
    light = {"direction": [0, -1, 0], "intensity": 0.25}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        jobs = []
        for mode in ("auto", "never"):
            glb = write_gltf(sv, tmp / f"{mode}.glb", anisotropy=mode)
            for spec in (True, False):
                jobs.append({"gltf": str(glb), "out": str(tmp / f"{mode}_{spec}.png"), "camera": cam,
                             "light": light, "specular": spec})
        (tmp / "jobs.json").write_text(json.dumps({"width": SIZE, "height": SIZE, "jobs": jobs}))
        p = subprocess.run(["node", str(HERE / "render.mjs"), str(tmp / "jobs.json")], capture_output=True, text=True)
        if p.returncode:
            print(p.stderr, file=sys.stderr)
            return p.returncode
        f_px = SIZE / 2 / np.tan(np.deg2rad(FOV / 2))
        print(f"expected shift (physics): {-f_px * np.tan(2 * tau):+.1f} px")
        for mode in ("auto", "never"):
            full, diff = (srgb_decode(read_image(tmp / f"{mode}_{s}.png", channels=3)) for s in (True, False))
            s = np.maximum((full - diff).mean(-1), 0)
            w = np.maximum(s - 0.1 * s.max(), 0)
            col = (w * np.arange(SIZE)[None, :]).sum() / w.sum()
            ext = "with" if mode == "auto" else "without"
            print(f"anisotropy={mode!r:8} ({ext} KHR_materials_anisotropy): highlight shift {col - SIZE / 2:+.1f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
