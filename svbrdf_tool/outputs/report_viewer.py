"""The 3D view of ``report.html``: the folder's ``material.gltf`` in three.js (docs/report.md, "The 3D view").

Browsers refuse ES-module imports and ``fetch`` of ``file://`` URLs, and a WebGL texture
from a ``file://`` image (another origin to the page).  So the view is made of classic
scripts that ``<script src>`` loads from ``report/`` in either case, file:// or http:

- ``three.bundle.js``: three.js (the pinned npm package, vendored in
  ``svbrdf_tool/outputs/viewer/`` with its licence ``three.LICENSE``; rebuilt by
  ``tools/viewer/build_three_bundle.mjs``), defines the global ``SVBRDF_THREE``;
- ``material.js``, written here: the glTF document of ``material.gltf`` with its buffer and
  textures inlined as ``data:`` URIs (the same bytes as the files beside it), as the
  global ``SVBRDF_MATERIAL``;
- ``report_viewer.js``: the scene, the draggable point light and the controls.
"""

from __future__ import annotations

import base64
import functools
import html
import json
import shutil
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote

from ..errors import SvbrdfError

VIEWER_DIR = Path(__file__).with_name("viewer")
"""Package data: the vendored three.js bundle, its licence, and the page's viewer script."""
VIEWER_FILES = ("three.bundle.js", "three.LICENSE", "report_viewer.js")
MATERIAL_FILE = "material.gltf"
MATERIAL_DATA = "material.js"
MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp",
        ".bin": "application/octet-stream"}


def three_version() -> str:
    """The three.js version of the vendored bundle (from its first line)."""
    head = (VIEWER_DIR / "three.bundle.js").read_text(encoding="utf-8")[:200]
    return head.split()[2] if head.startswith("/* three.js ") else "?"


def inlined_gltf(path) -> dict:
    """The glTF document at ``path`` with every external buffer and image inlined as a ``data:`` URI.

    Each URI must name a file inside the glTF's folder.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise SvbrdfError(f"{path}: not a readable glTF document ({e})") from e
    base = path.parent.resolve()
    for kind in ("buffers", "images"):
        for entry in doc.get(kind, []):
            uri = entry.get("uri")
            if not uri or uri.startswith("data:"):
                continue
            file = (base / unquote(uri)).resolve()
            if not file.is_relative_to(base) or not file.is_file():
                raise SvbrdfError(f"{path}: {kind[:-1]} {uri!r} is no file beside it")
            mime = entry.get("mimeType") or MIME.get(file.suffix.lower(), "application/octet-stream")
            entry["uri"] = f"data:{mime};base64," + base64.b64encode(file.read_bytes()).decode("ascii")
    return doc


def viewer_section(folder, assets_dir: str, href) -> str:
    """Write the viewer's files into ``folder/assets_dir`` and return the page's "3D view" section.

    Copies the scripts of :data:`VIEWER_FILES` and writes ``material.js``; a folder with no
    ``material.gltf`` gets a one-line note and no files.  ``href`` turns a relative path
    into an escaped URL (the page's helper).
    """
    folder = Path(folder)
    gltf = folder / MATERIAL_FILE
    dest = folder / assets_dir
    if not gltf.is_file():
        for name in (*VIEWER_FILES, MATERIAL_DATA):  # an earlier page's view of a glTF no longer there
            (dest / name).unlink(missing_ok=True)
        return (f"<h2>3D view</h2>\n<p class=\"note\">no {MATERIAL_FILE} in this folder (written without materials): "
                "no 3D view.</p>")
    dest.mkdir(parents=True, exist_ok=True)
    for name in VIEWER_FILES:
        shutil.copyfile(VIEWER_DIR / name, dest / name)
    payload = json.dumps({"file": MATERIAL_FILE, "gltf": inlined_gltf(gltf)}, separators=(",", ":"))
    (dest / MATERIAL_DATA).write_text(
        f"// {MATERIAL_FILE} of this folder for report.html's 3D view (svbrdf_tool/outputs/report_viewer.py)\n"
        f"window.SVBRDF_MATERIAL = {payload};\n", encoding="utf-8")
    scripts = "\n".join(f'<script src="{href(f"{assets_dir}/{name}")}"></script>'
                        for name in ("three.bundle.js", MATERIAL_DATA, "report_viewer.js"))
    return f"""<h2>3D view</h2>
<div id="viewer">
<canvas class="viewer"></canvas>
<div class="controls">
<label><input type="checkbox" id="viewer-environment"> room environment</label>
<label><input type="checkbox" id="viewer-marker" checked> show the light</label>
<label>light height <input type="range" id="viewer-height" min="0.1" max="2" step="0.05" value="0.4"></label>
<label>exposure <input type="range" id="viewer-exposure" min="-4" max="4" step="0.25" value="0"></label>
<button type="button" id="viewer-reset">reset view</button>
</div>
<p class="viewer-status note">the 3D view needs JavaScript and WebGL</p>
<p class="note">Left-drag: move the point light over the sample; right-drag: turn; wheel: zoom.
<a href="{href(MATERIAL_FILE)}">{MATERIAL_FILE}</a> as three.js {html.escape(three_version())} renders it
(<a href="{href(f"{assets_dir}/three.LICENSE")}">three.js licence</a>); light height in sample sizes,
exposure in stops.</p>
</div>
{scripts}"""


# ---------------------------------------------------------------- svbrdf-tool view
def make_server(folder, port: int = 0):
    """An HTTP server of ``folder``'s files on 127.0.0.1 (``port`` 0: a free one), not yet serving.

    Call ``serve_forever()`` on it and ``server_close()`` after; requests are not logged.
    """
    class Handler(SimpleHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (the base class's name)
            if self.path == "/favicon.ico" and not Path(self.directory, "favicon.ico").is_file():
                self.send_response(204)  # browsers ask for one; there is none, and that is no error
                self.end_headers()
                return
            super().do_GET()

        def log_message(self, format, *args):  # noqa: A002 (the base class's name)
            pass

    handler = functools.partial(Handler, directory=str(Path(folder).resolve()))
    try:
        server = ThreadingHTTPServer(("127.0.0.1", port), handler)
    except OSError as e:
        raise SvbrdfError(f"cannot serve on 127.0.0.1:{port}: {e.strerror or e}") from e
    server.daemon_threads = True
    return server
