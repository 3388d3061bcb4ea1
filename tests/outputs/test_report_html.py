"""report.html of a reconstruction folder, batch-summary.html, and the OpenPBR MaterialX document
of a reconstruction (svbrdf_tool/outputs/report_html.py, docs/report.md, docs/materials.md).

One tiny reconstruction (the shared brushed-metal scan on lightstage-mini, whose gt/ holds the
simulator's maps; 16 x 16 texels) serves every check; a page must open from the file system:
well-formed HTML, every relative src/href an existing file inside the folder, no URL at all.
"""

from __future__ import annotations

import json
import shutil
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import pytest

from production._util import FAULT_RES, run_cli
from svbrdf_tool.outputs.report_html import ASSET_DIR, BATCH_SUMMARY_FILE, REPORT_FILE, write_report_html

pytestmark = pytest.mark.slow  # every test here shares a fixture of several seconds (README.md, 'Tests and benchmarks')

VOID = {"img", "meta", "br", "link", "hr", "input"}


class _Page(HTMLParser):
    """Collects every src/href and checks that elements nest (html.parser itself accepts anything);
    a <script> must name its file (src) and hold no code."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.links: list[str] = []
        self.stack: list[str] = []
        self.tags: set[str] = set()
        self.text: list[str] = []
        self.inline_script = ""

    def handle_starttag(self, tag, attrs):
        self.tags.add(tag)
        if tag == "script":
            assert dict(attrs).get("src"), "a script with no src"
        self.links += [v for k, v in attrs if k in ("src", "href") and v is not None]
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, f"</{tag}> closes <{self.stack[-1] if self.stack else None}>"
        self.stack.pop()

    def handle_data(self, data):
        if self.stack and self.stack[-1] == "script":
            self.inline_script += data.strip()
        else:
            self.text.append(data)


def parse_page(path: Path) -> _Page:
    """Parse ``path`` and check it opens offline: relative links to files inside its folder, no URL."""
    text = path.read_text(encoding="utf-8")
    assert "http://" not in text and "https://" not in text
    page = _Page()
    page.feed(text)
    page.close()
    assert page.stack == [], page.stack
    assert not page.tags & {"link", "iframe", "object", "embed"}, page.tags  # nothing fetched but pictures and scripts
    assert page.inline_script == "", page.inline_script  # every script is a file of the folder (its src below)
    root = path.parent.resolve()
    for link in page.links:
        assert ":" not in link.split("/")[0] and not link.startswith(("/", "#")), link
        target = (root / unquote(link)).resolve()
        assert target.is_relative_to(root) and target.is_file(), link
    return page


@pytest.fixture(scope="module")
def recon(tmp_path_factory, tiny_model_dir, mini_scan_dir) -> Path:
    from svbrdf_tool.reconstruct import reconstruct_to_folder

    out = tmp_path_factory.mktemp("report") / "brushed"
    return reconstruct_to_folder(mini_scan_dir, out, model=tiny_model_dir, resolution=FAULT_RES, workers=1,
                                 progress=False)


def test_report_html_opens_offline_and_shows_the_run(recon, mini_scan_dir):
    assert (mini_scan_dir / "gt" / "maps").is_dir()  # the case with ground truth
    page = parse_page(recon / REPORT_FILE)
    text = " ".join(page.text)
    report = json.loads((recon / "report.json").read_text())
    for heading in ("Inputs", "Timings per stage", "Fit status", "Warnings", "Maps", "Ground truth", "Gating", "Files"):
        assert heading in text, heading
    assert "Measurement residual" in text and "viz/residual.png" in page.links  # the fit's residual map
    assert report["inputs"]["patterns_sha256"] in text and report["inputs"]["device"] in text
    assert all(stage in text for stage in ("ingest", "inference", "fitting", "write_maps"))
    links = set(page.links)
    assert {f"previews/{k}.png" for k in ("diffuse_albedo", "specular_albedo", "normal", "tangent", "roughness")} <= links
    assert {f"viz/{f}" for f in ("experts.png", "expert_lumitexels.png", "gate_histogram.png")} <= links
    errors = {f"{ASSET_DIR}/error_{k}.png" for k in ("normal", "tangent", "roughness", "diffuse_albedo", "specular_albedo")}
    assert errors <= links and {f"{ASSET_DIR}/gt/normal.png", "material_openpbr.mtlx", "report.json"} <= links
    # compare's figures, as `svbrdf-tool compare` computes them
    from svbrdf_tool.compare import compare
    from svbrdf_tool.svbrdf import SVBRDF

    stats = compare(SVBRDF.load(recon), SVBRDF.load(mini_scan_dir / "gt"))
    assert f"{stats['normal_deg']['median']:.4g}" in text
    # written in the same atomic folder and listed with the other outputs
    for rel in [REPORT_FILE, *sorted(errors)]:
        assert rel in report["outputs"], rel
    assert report["timings_s"]["write_report_html"] > 0


def test_every_value_is_escaped(recon, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(recon, out)
    report = json.loads((out / "report.json").read_text())
    report["warnings"] = ['<script>alert("x")</script> & <b>']
    report["inputs"]["device"] = "<i>dev</i>"
    write_report_html(out, report, scan_dir=tmp_path / "no-scan")
    text = (out / REPORT_FILE).read_text()
    assert "<script>" not in text and "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt; &amp; &lt;b&gt;" in text
    assert "<i>dev</i>" not in text and "&lt;i&gt;dev&lt;/i&gt;" in text
    page = parse_page(out / REPORT_FILE)
    assert "Ground truth" not in " ".join(page.text)  # that scan has no gt/


def test_residual_section_drawn_from_the_maps_without_viz(recon, tmp_path):
    from svbrdf_tool.io.images import write_exr

    out = tmp_path / "o"
    shutil.copytree(recon, out)
    (out / "viz" / "residual.png").unlink()  # maps/residual.exr only: the page draws it
    write_exr(out / "maps" / "residual.exr", np.random.default_rng(0).uniform(0, 0.1, (FAULT_RES, FAULT_RES, 3)))
    write_report_html(out)  # report.json and the maps read from the folder
    page = parse_page(out / REPORT_FILE)
    assert "Measurement residual" in " ".join(page.text) and f"{ASSET_DIR}/residual.png" in page.links


def test_library_save_writes_the_page(tiny_model_dir, mini_scan_dir, tmp_path):
    from svbrdf_tool.reconstruct import reconstruct

    svbrdf = reconstruct(mini_scan_dir, model=tiny_model_dir, resolution=FAULT_RES, workers=1, progress=False)
    svbrdf.save(tmp_path / "lib")
    page = parse_page(tmp_path / "lib" / REPORT_FILE)
    text = " ".join(page.text)
    assert "Ground truth" in text and "Gating" not in text  # no viz/ from save
    assert f"{ASSET_DIR}/error_normal.png" in page.links


def test_reconstruct_command_prints_the_page(capfd, tiny_model_dir, mini_scan_dir, tmp_path):
    out = tmp_path / "cli"
    code, stdout, err = run_cli(capfd, "reconstruct", mini_scan_dir, "-o", out, "--model", tiny_model_dir,
                                "--resolution", 8, "--workers", 1, "--no-materials", "-q")
    assert code == 0, err
    assert stdout.strip().splitlines()[-1] == f"report page (open in a browser): {out / REPORT_FILE}"
    parse_page(out / REPORT_FILE)


def test_batch_summary_html_links_resolve(recon, tmp_path, tiny_model_dir, mini_scan_dir):
    from svbrdf_tool.batch import batch

    root = tmp_path / "out"
    shutil.copytree(recon, root / mini_scan_dir.name)  # a complete earlier output of that scan: skipped
    empty = tmp_path / "scans" / "empty"  # not a scan: fails
    empty.mkdir(parents=True)
    items = batch([mini_scan_dir, empty], root, model=tiny_model_dir, resolution=FAULT_RES, workers=1,
                  progress=False, log=lambda m: None)
    assert [it.status for it in items] == ["skipped", "failed"], items
    page = parse_page(root / BATCH_SUMMARY_FILE)
    name = mini_scan_dir.name
    assert {f"{name}/report.html", f"{name}/previews/diffuse_albedo.png", "batch-summary.json"} <= set(page.links)
    text = " ".join(page.text)
    assert "1 skipped" in text and "1 failed" in text and str(empty) in text and items[1].error in text


def test_openpbr_document_of_the_reconstruction_validates_and_generates_glsl(recon):
    import MaterialX as mx

    from svbrdf_tool.outputs.materialx import load_standard_libraries, validate_mtlx

    path = recon / "material_openpbr.mtlx"
    ok, msg = validate_mtlx(path)
    assert ok, msg
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(path))
    surface = doc.getNode("open_pbr_surface")
    assert surface.getNodeDefString() == "ND_open_pbr_surface_surfaceshader"
    for node in doc.getNodes():  # every texture it reads lies beside it
        file = node.getInput("file")
        if file is not None:
            assert (recon / file.getValueString()).is_file(), file.getValueString()
    try:
        from MaterialX import PyMaterialXGenGlsl as mx_glsl
        from MaterialX import PyMaterialXGenShader as mx_gen
    except ImportError:
        pytest.skip("this MaterialX package has no GLSL generator")
    doc.importLibrary(load_standard_libraries())
    gen = mx_glsl.GlslShaderGenerator.create()
    ctx = mx_gen.GenContext(gen)
    ctx.registerSourceCodeSearchPath(mx.getDefaultDataSearchPath())
    name = next(m.getName() for m in doc.getMaterialNodes())
    pixel = gen.generate(name, doc.getNode(name), ctx).getSourceCode(mx_gen.PIXEL_STAGE)
    assert "open_pbr_surface" in pixel
