"""Take docs/report/*.png: report.html of a reconstruction in headless Chromium.

    python tools/viewer/report_screenshots.py RECON [--out docs/report]

RECON is a reconstruction folder (the README's first command writes out/brushed).  It is
copied into a temporary folder whose report.html is written anew (so the page and its 3D view
are this checkout's), opened from the file system by tools/viewer/page_check.mjs (Debian's
Chromium, SwiftShader WebGL, 1200 x 800 viewport) and photographed:

- ``maps.png``: the map previews, side by side;
- ``view.png``: the 3D view as it opens (point light where its mirror highlight falls on the
  sample's centre, no environment), with its controls;
- ``view_light.png``: the canvas after a left-drag of the light towards the sample's left edge;
- ``view_environment.png``: the canvas with the room environment on.

Each PNG is scaled to 0.6 and reduced to a 64-colour adaptive palette (Pillow), to stay a few
tens of KB.  Needs Node,
tools/viewer's npm packages (``npm ci --prefix tools/viewer``) and Chromium.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
COLOURS = 64
SCALE = 0.6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recon", type=Path, help="a reconstruction folder")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "report")
    args = ap.parse_args(argv)

    from PIL import Image

    from svbrdf_tool.outputs.report_html import REPORT_FILE, write_report_html

    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / args.recon.resolve().name
        shutil.copytree(args.recon, folder)
        write_report_html(folder)
        shots = {name: Path(tmp) / f"{name}.png" for name in ("maps", "view", "view_light", "view_environment")}
        steps = [
            {"do": "wait", "js": "window.svbrdfViewer && (svbrdfViewer.ready || svbrdfViewer.error) && svbrdfViewer"},
            {"do": "screenshot", "selector": ".row", "out": str(shots["maps"])},
            {"do": "screenshot", "selector": "#viewer", "out": str(shots["view"])},
            {"do": "drag", "selector": "canvas.viewer", "from": [0.5, 0.45], "to": [0.3, 0.55]},
            {"do": "screenshot", "selector": "canvas.viewer", "out": str(shots["view_light"])},
            {"do": "click", "selector": "#viewer-reset"},
            {"do": "click", "selector": "#viewer-environment"},
            {"do": "screenshot", "selector": "canvas.viewer", "out": str(shots["view_environment"])},
        ]
        spec = Path(tmp) / "page.json"
        spec.write_text(json.dumps({"url": (folder / REPORT_FILE).as_uri(), "width": 1200, "height": 800,
                                    "steps": steps}))
        p = subprocess.run(["node", str(HERE / "page_check.mjs"), str(spec)], capture_output=True, text=True)
        if p.returncode != 0:
            print(p.stderr, file=sys.stderr)
            return 1
        run = json.loads(p.stdout)
        if run["steps"][0].get("error"):
            print(f"the 3D view failed: {run['steps'][0]['error']}", file=sys.stderr)
            return 1
        for name, src in shots.items():
            dest = args.out / f"{name}.png"
            img = Image.open(src).convert("RGB")
            img = img.resize((round(img.width * SCALE), round(img.height * SCALE)), Image.Resampling.LANCZOS)
            img.quantize(COLOURS, method=Image.Quantize.MEDIANCUT).save(dest, optimize=True)
            print(f"{dest}: {dest.stat().st_size // 1024} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
