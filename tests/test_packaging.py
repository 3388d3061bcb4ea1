"""Packaging: every subpackage is listed in pyproject.toml (a wheel would miss it otherwise)."""

import pytest
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "svbrdf_tool").rglob("__init__.py")}
    found |= {"svbrdf_tool.export"}
    assert found <= listed, f"not listed in pyproject.toml: {sorted(found - listed)}"
    assert cfg["package-dir"]["svbrdf_tool.export"] == "models/export"
    assert (ROOT / "models" / "export" / "__init__.py").is_file()


@pytest.mark.slow
def test_runtime_import_needs_no_torch():
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['onnx'] = None\n"
        "import svbrdf_tool, svbrdf_tool.cli, svbrdf_tool.reconstruct, svbrdf_tool.capture, svbrdf_tool.fitting, "
        "svbrdf_tool.inference, svbrdf_tool.simulate, svbrdf_tool.outputs.gltf, svbrdf_tool.outputs.usd, svbrdf_tool.relight\n"
        "print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_the_report_viewer_files_are_package_data():
    from svbrdf_tool.outputs.report_viewer import VIEWER_DIR, VIEWER_FILES

    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert sorted(data["svbrdf_tool.outputs"]) == sorted(f"viewer/{f}" for f in VIEWER_FILES)
    assert all((VIEWER_DIR / f).is_file() for f in VIEWER_FILES)
