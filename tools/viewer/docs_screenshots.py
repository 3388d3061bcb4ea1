"""Render docs/viewer/<material>.png: each procedural material's glTF export in three.js.

    python tools/viewer/docs_screenshots.py [--resolution 512] [--out docs/viewer]

For each material of ``svbrdf_tool.simulate.materials`` (seed 0): write the SVBRDF with
``write_gltf`` (.glb) into a temporary folder and render it with tools/viewer/render.mjs
(three.js r187 in headless Chromium, SwiftShader WebGL): camera 45 degrees above the sample
on the device's -y side (texture row 0 at the far edge, i.e. the image's top), a directional
light from the mirror direction so the specular highlight lies near the sample's centre, a
weak ambient light for the diffuse colour, no tone mapping (linear radiance to sRGB, clipped).
Needs Node, npm packages in tools/viewer (``npm ci --prefix tools/viewer``) and Chromium.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

ELEVATION_DEG = 45.0
DISTANCE_M = 0.38
VIEW = {"fov_deg": 30.0, "target": [0, 0, 0], "up": [0, 1, 0]}
LIGHT_INTENSITY = 0.7
AMBIENT = 0.5


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=512, help="texture resolution of the exported SVBRDF")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "viewer")
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    args = ap.parse_args(argv)

    import numpy as np

    from svbrdf_tool.outputs import write_gltf
    from svbrdf_tool.simulate.materials import material_names, procedural_material

    e = np.deg2rad(ELEVATION_DEG)
    camera = {**VIEW, "position": [0.0, DISTANCE_M * np.sin(e), DISTANCE_M * np.cos(e)]}  # glTF +Z = device -y
    light = {"direction": [0.0, -np.sin(e), np.cos(e)], "intensity": LIGHT_INTENSITY}  # mirror of the view
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        jobs = []
        for name in material_names():
            sv = procedural_material(name, resolution=args.resolution, seed=0)
            glb = write_gltf(sv, tmp / f"{name}.glb")
            jobs.append({"gltf": str(glb), "out": str(args.out / f"{name}.png"), "camera": camera,
                         "light": light, "ambient": AMBIENT})
        spec = tmp / "jobs.json"
        spec.write_text(json.dumps({"width": args.size[0], "height": args.size[1], "jobs": jobs}))
        p = subprocess.run(["node", str(HERE / "render.mjs"), str(spec)], capture_output=True, text=True)
        if p.returncode != 0:
            print(p.stderr, file=sys.stderr)
            return p.returncode
        for r in json.loads(p.stdout)["results"]:
            print(f"wrote {Path(r['out']).relative_to(ROOT) if Path(r['out']).is_relative_to(ROOT) else r['out']}"
                  f" ({r['ms']:.0f} ms, {r['webgl']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
