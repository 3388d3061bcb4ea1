"""Render docs/viewer/<material>.png: each procedural material's glTF export in three.js.

    python tools/viewer/docs_screenshots.py [--resolution 512] [--out docs/viewer]
    python tools/viewer/docs_screenshots.py --recon runs/quality [--out docs/viewer]

For each material of ``svbrdf_tool.simulate.materials`` (seed 0): write the SVBRDF with
``write_gltf`` (.glb) into a temporary folder and render it with tools/viewer/render.mjs
(three.js r187 in headless Chromium, SwiftShader WebGL): camera 45 degrees above the sample
on the device's -y side (texture row 0 at the far edge, i.e. the image's top), a directional
light from the mirror direction so the specular highlight lies near the sample's centre, a
weak ambient light for the diffuse colour, no tone mapping (linear radiance to sRGB, clipped).
Needs Node, npm packages in tools/viewer (``npm ci --prefix tools/viewer``) and Chromium.

With ``--recon ROOT`` (a ``benchmarks/bench_quality.py --out`` folder: ``ROOT/<material>-scan/gt``
and ``ROOT/<material>-recon``), each picture is renders side by side under the same camera and
light: the scan's ground truth on the left, then the reconstruction, then the refined
reconstruction (``ROOT/<material>-recon-refined``) where the folder has one; all at the scan's
resolution.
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
    ap.add_argument("--recon", type=Path, default=None,
                    help="a bench_quality.py --out folder: ground truth beside reconstruction")
    args = ap.parse_args(argv)

    import numpy as np

    from svbrdf_tool.outputs import write_gltf
    from svbrdf_tool.simulate.materials import material_names, procedural_material
    from svbrdf_tool.svbrdf import SVBRDF

    e = np.deg2rad(ELEVATION_DEG)
    camera = {**VIEW, "position": [0.0, DISTANCE_M * np.sin(e), DISTANCE_M * np.cos(e)]}  # glTF +Z = device -y
    light = {"direction": [0.0, -np.sin(e), np.cos(e)], "intensity": LIGHT_INTENSITY}  # mirror of the view
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        jobs, pairs = [], []
        for name in material_names():
            if args.recon is None:
                glb = write_gltf(procedural_material(name, resolution=args.resolution, seed=0), tmp / f"{name}.glb")
                jobs.append(_job(glb, args.out / f"{name}.png", camera, light))
                continue
            folders = [args.recon / f"{name}-scan" / "gt"] + [
                f for f in (args.recon / f"{name}-recon", args.recon / f"{name}-recon-refined")
                if (f / "svbrdf.json").is_file()]
            if len(folders) == 1:
                print(f"skipped {name}: no {name}-recon in {args.recon}", file=sys.stderr)
                continue
            halves = []
            for i, folder in enumerate(folders):
                glb = write_gltf(SVBRDF.load(folder), tmp / f"{name}-{i}.glb")
                halves.append(tmp / f"{name}-{i}.png")
                jobs.append(_job(glb, halves[-1], camera, light))
            pairs.append((halves, args.out / f"{name}.png"))
        spec = tmp / "jobs.json"
        spec.write_text(json.dumps({"width": args.size[0], "height": args.size[1], "jobs": jobs}))
        p = subprocess.run(["node", str(HERE / "render.mjs"), str(spec)], capture_output=True, text=True)
        if p.returncode != 0:
            print(p.stderr, file=sys.stderr)
            return p.returncode
        for r in json.loads(p.stdout)["results"]:
            if Path(r["out"]).parent != tmp:
                print(f"wrote {_shown(Path(r['out']))} ({r['ms']:.0f} ms, {r['webgl']})")
        for halves, out in pairs:
            _side_by_side(halves, out)
            print(f"wrote {_shown(out)} (ground truth | reconstruction{' | refined' if len(halves) > 2 else ''})")
    return 0


def _job(glb: Path, out: Path, camera: dict, light: dict) -> dict:
    return {"gltf": str(glb), "out": str(out), "camera": camera, "light": light, "ambient": AMBIENT}


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)


def _side_by_side(halves: list[Path], out: Path, gap: int = 8) -> None:
    """The renders in ``halves`` left to right, ``gap`` white pixels between them, as one 8-bit PNG."""
    import numpy as np

    from svbrdf_tool.io.images import read_image, write_png8

    images = [read_image(h) for h in halves]
    height = max(im.shape[0] for im in images)
    channels = images[0].shape[2]
    strip = [np.pad(im, ((0, height - im.shape[0]), (0, 0), (0, 0)), constant_values=1.0) for im in images]
    white = np.ones((height, gap, channels), np.float32)
    row = strip[0]
    for im in strip[1:]:
        row = np.concatenate([row, white, im], axis=1)
    write_png8(out, row, srgb=False)  # the renders are sRGB-encoded already


if __name__ == "__main__":
    sys.exit(main())
