"""report.html and batch-summary.html in a real browser, and `svbrdf-tool view` (docs/report.md).

Headless Chromium (Debian's package, SwiftShader WebGL; tools/viewer/page_check.mjs) opens each
page as a person would: from the file system (file://), and over `svbrdf-tool view`'s server.
Checked: no console error or uncaught exception, no request for anything outside the folder,
the 3D view's canvas shows the sample, a left-drag moves the light and with it the highlight,
the environment toggle changes the picture, and every picture on the page is a file of the
folder (its natural size that file's; over http, its bytes).  One tiny reconstruction
(the shared brushed-metal scan on lightstage-mini, 16 x 16 texels, with materials) serves all.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest
from outputs_util import check_page

from production._util import FAULT_RES, assert_one_line, run_cli
from svbrdf_tool.outputs.report_html import BATCH_SUMMARY_FILE, REPORT_FILE
from svbrdf_tool.outputs.report_viewer import MATERIAL_DATA, VIEWER_DIR, VIEWER_FILES, inlined_gltf

pytestmark = pytest.mark.slow  # every test here shares a fixture of several seconds (README.md, 'Tests and benchmarks')

CANVAS = "canvas.viewer"
READY = "window.svbrdfViewer && (svbrdfViewer.ready || svbrdfViewer.error) && svbrdfViewer"
STATE = ("({error: svbrdfViewer.error, material: svbrdfViewer.material, renders: svbrdfViewer.renders, "
         "light: svbrdfViewer.lightPosition(), status: document.querySelector('.viewer-status').textContent})")
# Chromium's software GL (SwiftShader, no GPU) reports its own read-backs of the WebGL canvas
# for compositing as a performance warning; it names no fault of the page.
SOFTWARE_GL_NOTE = re.compile(r"^warn(ing)?: \[\.WebGL-0x[0-9a-f]+\]GL Driver Message \(OpenGL, Performance, "
                              r"[^)]*\): GPU stall due to ReadPixels")


def page_problems(run: dict) -> list[str]:
    """What a person would see go wrong: console warnings and errors (less SwiftShader's note),
    uncaught exceptions, failed requests."""
    return [m for m in run["console"] if not SOFTWARE_GL_NOTE.match(m)] + run["failed"]


def local_file(url: str, root: Path) -> Path:
    """The file a file:// URL names, asserted to lie inside ``root``."""
    u = urlparse(url)
    assert u.scheme == "file", url
    path = Path(unquote(u.path)).resolve()
    assert path.is_relative_to(root.resolve()) and path.is_file(), url
    return path


def requests_outside(run: dict, allowed_prefix: str) -> list[str]:
    """Requests neither for ``allowed_prefix...`` nor for data: URIs (the inlined material)."""
    return [u for u in run["requests"] if not u.startswith((allowed_prefix, "data:"))]


def luminance(path) -> np.ndarray:
    from svbrdf_tool.io.images import read_image

    return read_image(path, channels=3).mean(-1)


def bright_centroid(lum: np.ndarray) -> np.ndarray:
    """(col, row) centroid of the brightest part of a picture: weights lum - (max + median) / 2, >= 0."""
    w = np.maximum(lum - 0.5 * (lum.max() + np.median(lum)), 0.0)
    rows, cols = np.mgrid[: lum.shape[0], : lum.shape[1]]
    return np.array([(w * cols).sum(), (w * rows).sum()]) / w.sum()


def check_images(images: list[dict], root: Path, page_links: set[str]) -> None:
    """Every <img> loaded, is a file of ``root`` of the size the browser decoded, and the page shows them all."""
    from svbrdf_tool.io.images import image_spec

    assert images
    for img in images:
        assert img["complete"] and img["width"] > 0, img
        w, h, _, _ = image_spec(local_file(img["url"], root))
        assert (img["width"], img["height"]) == (w, h), img
    assert {img["src"] for img in images} == {link for link in page_links if link.endswith(".png")}


def page_links(path: Path) -> set[str]:
    from test_report_html import parse_page

    return set(parse_page(path).links)


@pytest.fixture(scope="module")
def recon(tmp_path_factory, tiny_model_dir, mini_scan_dir) -> Path:
    from svbrdf_tool.reconstruct import reconstruct_to_folder

    out = tmp_path_factory.mktemp("browser") / "brushed"
    return reconstruct_to_folder(mini_scan_dir, out, model=tiny_model_dir, resolution=FAULT_RES, workers=1,
                                 progress=False)


@pytest.fixture(scope="module")
def report_run(node_tools, chromium, recon, tmp_path_factory):
    """report.html from file://: the view's state, canvas pictures before and after a drag of the
    light from the left to the right of the canvas, with the environment on, and the images."""
    out = tmp_path_factory.mktemp("report-run")
    named = [  # (name of the result, step)
        ("ready", {"do": "wait", "js": READY}),
        ("state", {"do": "eval", "js": STATE}),
        (None, {"do": "click", "selector": "#viewer-marker"}),  # hide the light's marker: the sample's response only
        (None, {"do": "drag", "selector": CANVAS, "from": [0.5, 0.5], "to": [0.2, 0.5]}),
        ("left", {"do": "screenshot", "selector": CANVAS, "out": str(out / "left.png")}),
        ("light_left", {"do": "eval", "js": "svbrdfViewer.lightPosition()"}),
        (None, {"do": "drag", "selector": CANVAS, "from": [0.2, 0.5], "to": [0.8, 0.5]}),
        ("right", {"do": "screenshot", "selector": CANVAS, "out": str(out / "right.png")}),
        ("light_right", {"do": "eval", "js": "svbrdfViewer.lightPosition()"}),
        (None, {"do": "click", "selector": "#viewer-environment"}),
        ("environment", {"do": "screenshot", "selector": CANVAS, "out": str(out / "environment.png")}),
        ("state_after", {"do": "eval", "js": STATE}),
        ("images", {"do": "images"}),
    ]
    run = check_page(node_tools, (recon / REPORT_FILE).as_uri(), [s for _, s in named], out, chromium=chromium)
    return {**{n: r for (n, _), r in zip(named, run["steps"]) if n}, "run": run}


def test_report_page_loads_with_no_error_and_nothing_from_outside(report_run, recon):
    run = report_run["run"]
    assert page_problems(run) == []
    assert requests_outside(run, recon.resolve().as_uri() + "/") == []
    state = report_run["state"]
    assert state["error"] is None, state
    m = state["material"]  # what three.js built from material.gltf: the extensions are in use
    assert m["type"] == "MeshPhysicalMaterial" and m["map"] and m["normalMap"] and m["specularColorMap"], m
    assert m["texels"] == [FAULT_RES, FAULT_RES]
    assert f"three.js r{m['three']}" in state["status"] and "KHR_materials_anisotropy" in state["status"]


def test_the_canvas_shows_the_sample(report_run):
    shot = report_run["left"]
    lum = luminance(shot["out"])
    h, w = lum.shape
    assert (w, h) == (shot["width"], shot["height"]) and w > 300
    background = np.median(np.concatenate([lum[:3].ravel(), lum[-3:].ravel()]))  # rows above and below the quad
    centre = lum[h // 3: 2 * h // 3, w // 3: 2 * w // 3]
    assert np.abs(centre - background).mean() > 0.02, "the sample is not drawn"
    assert centre.std() > 0.005, "a flat picture, not a lit texture"


def test_dragging_the_light_moves_the_highlight(report_run):
    left, right = report_run["light_left"], report_run["light_right"]
    assert left[0] < 0 < right[0], (left, right)  # the drag moved the light from left to right
    assert left[1] == pytest.approx(right[1])  # at the same height
    a, b = luminance(report_run["left"]["out"]), luminance(report_run["right"]["out"])
    assert np.abs(a - b).mean() > 0.005
    ca, cb = bright_centroid(a), bright_centroid(b)
    assert cb[0] - ca[0] > 0.1 * a.shape[1], (ca, cb)  # the bright part follows the light to the right


def test_the_environment_toggle_lights_the_sample(report_run):
    right, env = luminance(report_run["right"]["out"]), luminance(report_run["environment"]["out"])
    assert env.mean() > right.mean() + 0.01
    assert report_run["state_after"]["renders"] > report_run["state"]["renders"]


def test_the_pictures_are_the_files_of_the_folder(report_run, recon):
    check_images(report_run["images"], recon, page_links(recon / REPORT_FILE))


def test_material_js_holds_the_written_gltf(recon):
    text = (recon / "report" / MATERIAL_DATA).read_text()
    payload = json.loads(text[text.index("=") + 1:].strip().rstrip(";"))
    doc = json.loads((recon / "material.gltf").read_text())
    assert payload["file"] == "material.gltf"
    inlined = payload["gltf"]
    for kind in ("buffers", "images"):
        assert len(inlined[kind]) == len(doc[kind])
        for mine, orig in zip(inlined[kind], doc[kind]):
            head, data = mine["uri"].split(",", 1)
            assert head.startswith("data:") and head.endswith(";base64")
            assert base64.b64decode(data) == (recon / orig["uri"]).read_bytes(), orig["uri"]
    strip = lambda d: {k: v for k, v in d.items() if k not in ("buffers", "images")}  # noqa: E731
    assert strip(inlined) == strip(doc)
    for name in VIEWER_FILES:  # the vendored scripts, as shipped
        assert (recon / "report" / name).read_bytes() == (VIEWER_DIR / name).read_bytes()


def test_inlined_gltf_refuses_a_file_outside_its_folder(tmp_path):
    from svbrdf_tool.errors import SvbrdfError

    (tmp_path / "secret.bin").write_bytes(b"x")
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "a.gltf").write_text(json.dumps({"asset": {"version": "2.0"}, "buffers": [{"uri": "../secret.bin"}]}))
    with pytest.raises(SvbrdfError, match="no file beside it"):
        inlined_gltf(tmp_path / "m" / "a.gltf")


def test_a_folder_without_material_has_no_view(recon, tmp_path):
    from svbrdf_tool.outputs.report_html import write_report_html

    out = tmp_path / "o"
    shutil.copytree(recon, out)
    (out / "material.gltf").unlink()
    write_report_html(out)
    text = (out / REPORT_FILE).read_text()
    assert "no material.gltf in this folder" in text and "<script" not in text
    assert not any((out / "report" / n).exists() for n in (*VIEWER_FILES, MATERIAL_DATA))


def test_batch_summary_page_in_the_browser(node_tools, chromium, recon, tiny_model_dir, mini_scan_dir, tmp_path):
    from svbrdf_tool.batch import batch

    root = tmp_path / "out"
    shutil.copytree(recon, root / mini_scan_dir.name)  # a complete earlier output: skipped, with its report
    empty = tmp_path / "scans" / "empty"  # not a scan: a failed row
    empty.mkdir(parents=True)
    batch([mini_scan_dir, empty], root, model=tiny_model_dir, resolution=FAULT_RES, workers=1, progress=False,
          log=lambda m: None)
    links = "[...document.links].map(a => a.href)"
    run = check_page(node_tools, (root / BATCH_SUMMARY_FILE).as_uri(), [{"do": "images"}, {"do": "eval", "js": links}],
                     tmp_path, chromium=chromium)
    assert page_problems(run) == []
    assert requests_outside(run, root.resolve().as_uri() + "/") == []
    images, hrefs = run["steps"]
    check_images(images, root, page_links(root / BATCH_SUMMARY_FILE))
    assert [Path(i["url"]).name for i in images] == ["diffuse_albedo.png"]  # the one scan's thumbnail
    targets = {local_file(h, root).relative_to(root.resolve()).as_posix() for h in hrefs}
    assert targets == {f"{mini_scan_dir.name}/{REPORT_FILE}", "batch-summary.json"}


# ---------------------------------------------------------------- svbrdf-tool view
def _start_view(folder: Path, *args: str, env: dict | None = None) -> tuple[subprocess.Popen, str]:
    """``svbrdf-tool view FOLDER ARGS`` in a process (``--no-browser`` unless ARGS say otherwise); its URL."""
    p = subprocess.Popen([sys.executable, "-m", "svbrdf_tool.cli", "view", str(folder), *(args or ["--no-browser"])],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    line = _read_line(p)
    m = re.fullmatch(rf"serving {re.escape(str(folder))} at (http://127\.0\.0\.1:(\d+)/\S+) \(Ctrl-C stops\)\n", line)
    assert m, line
    return p, m.group(1)


def _read_line(p: subprocess.Popen, timeout_s: float = 60) -> str:
    """The next line ``p`` prints, within ``timeout_s`` (else ``p`` is killed and the test fails)."""
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(p.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if not line or not line[0]:
        p.kill()
        pytest.fail(f"svbrdf-tool view printed no line: {p.stderr.read() if p.poll() is not None else '(still running)'}")
    return line[0]


def test_view_serves_the_folder_on_localhost_and_stops_on_ctrl_c(node_tools, chromium, recon, tmp_path):
    p, url = _start_view(recon)
    try:
        assert url.endswith("/" + REPORT_FILE)
        run = check_page(node_tools, url, [{"do": "wait", "js": READY}, {"do": "images"}], tmp_path, chromium=chromium)
    finally:
        out, err = _stop(p)
    assert p.returncode == 0 and out.strip() == "stopped" and err == "", (p.returncode, out, err)
    origin = url.rsplit("/", 1)[0] + "/"
    assert page_problems(run) == [] and requests_outside(run, origin) == []
    ready, images = run["steps"]
    assert ready["ready"] and ready["error"] is None
    assert images
    for img in images:  # the bytes the browser got are the file's
        assert img["url"].startswith(origin), img
        rel = unquote(img["url"][len(origin):])
        assert img["sha256"] == hashlib.sha256((recon / rel).read_bytes()).hexdigest(), rel
    port = int(urlparse(url).port)
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=2):
        pass  # the server is gone


def _stop(p: subprocess.Popen) -> tuple[str, str]:
    p.send_signal(signal.SIGINT)
    return p.communicate(timeout=30)


def _page_folder(tmp_path) -> Path:
    folder = tmp_path / "recon"
    folder.mkdir()
    (folder / REPORT_FILE).write_text("<!DOCTYPE html>")
    return folder


def test_view_opens_the_browser_where_there_is_one(tmp_path):
    opened = tmp_path / "opened"
    browser = f"{sys.executable} -c \"import sys; open({str(opened)!r}, 'w').write(sys.argv[1])\" %s"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p, url = _start_view(_page_folder(tmp_path), "--port", "0", env={**env, "BROWSER": browser})
    try:
        for _ in range(300):  # the browser runs in a thread of its own
            if opened.is_file() and opened.read_text():
                break
            time.sleep(0.1)
    finally:
        out, _ = _stop(p)
    assert opened.read_text() == url and out.strip() == "stopped"


def test_view_says_when_there_is_no_browser(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "BROWSER")}
    p, _ = _start_view(_page_folder(tmp_path), "--port", "0", env={**env, "PATH": str(tmp_path)})  # none on PATH
    try:
        line = _read_line(p)
    finally:
        out, err = _stop(p)
    assert line == "no browser found here: open the URL in one\n" and out == "stopped\n" and err == "", (line, out, err)


def test_view_of_a_batch_root_opens_its_summary(tmp_path):
    from svbrdf_tool.outputs.report_html import page_of

    (tmp_path / BATCH_SUMMARY_FILE).write_text("<!DOCTYPE html>")
    assert page_of(tmp_path) == BATCH_SUMMARY_FILE and page_of(_page_folder(tmp_path)) == REPORT_FILE


@pytest.mark.parametrize("case", ["missing", "file", "empty", "old"])
def test_view_refuses_what_is_no_reconstruction_in_one_line(capfd, tmp_path, case):
    target = tmp_path / "x"
    if case == "file":
        target.write_text("not a folder")
    elif case in ("empty", "old"):
        target.mkdir()
        if case == "old":
            (target / "report.json").write_text("{}")
    code, out, err = run_cli(capfd, "view", target, "--no-browser")
    expected = {"missing": "no such folder", "file": "not a folder", "empty": "not a reconstruction folder",
                "old": "a reconstruction without report.html"}[case]
    assert code == 2 and out == ""
    assert_one_line(code, err, f"{target}: {expected}")


def test_view_says_so_when_the_port_is_taken(capfd, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        code, out, err = run_cli(capfd, "view", _page_folder(tmp_path), "--no-browser", "--port", port)
    assert code == 2
    assert_one_line(code, err, f"cannot serve on 127.0.0.1:{port}: ")


def test_the_vendored_three_js_is_the_pinned_package(node_tools):
    """svbrdf_tool/outputs/viewer/three.bundle.js and three.LICENSE are what
    tools/viewer/build_three_bundle.mjs builds from package-lock.json's three and esbuild."""
    from svbrdf_tool.outputs.report_viewer import three_version

    p = subprocess.run(["node", str(node_tools / "build_three_bundle.mjs"), "--check"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    lock = json.loads((node_tools / "package-lock.json").read_text())
    pinned = lock["packages"]["node_modules/three"]["version"]
    assert three_version() == pinned and f"three {pinned}," in p.stdout
    licence = (VIEWER_DIR / "three.LICENSE").read_text()
    assert licence.startswith("The MIT License") and "three.js authors" in licence
