"""A non-editable install (``pip install .``) finds the shipped model; without one, a line naming ``--model``.

The package is built from a copy of the source tree (so the build's ``build/`` and
``*.egg-info`` stay out of the checkout) and installed into a temporary venv that
sees this interpreter's site-packages (numpy, onnxruntime, setuptools, ... are not
installed again; no index is asked).  The checks then run from a folder outside the checkout,
so only the installed copy can answer.  The rule under test is ``default_model_dir``
in svbrdf_tool/reconstruct.py (docs/conventions.md, "Default model").
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "default"

PROBE = """
import json, svbrdf_tool
from svbrdf_tool.reconstruct import default_model_dir
from svbrdf_tool.inference import load_model
d = default_model_dir()
net = load_model(d, threads=1)  # checks card.json and the sha256 of model.onnx and patterns.npy
print(json.dumps({"package": svbrdf_tool.__file__, "model": str(d), "experts": net.n_experts}))
"""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run(args, cwd, env, **kw):
    return subprocess.run([os.fspath(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory):
    """``(venv python, its svbrdf-tool script, site-packages' svbrdf_tool folder, a work folder, env)``."""
    if not (SHIPPED / "card.json").is_file():
        pytest.skip("models/default is not in this checkout")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    shutil.copytree(ROOT / "svbrdf_tool", src / "svbrdf_tool", ignore=ignore)
    for sub in ("export", "default"):
        shutil.copytree(ROOT / "models" / sub, src / "models" / sub, ignore=ignore)
    venv = tmp / "venv"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "SVBRDF_TOOL_MODEL", "PIP_REQUIRE_VIRTUALENV")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    # no pip of its own: a venv's bundled setuptools would shadow this interpreter's (this pip installs into it)
    out = _run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", venv], tmp, env)
    assert out.returncode == 0, out.stderr
    py = venv / "bin" / "python"
    out = _run([sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", "--no-build-isolation",
                "--no-index", src], tmp, env)
    assert out.returncode == 0, out.stdout + out.stderr
    work = tmp / "work"  # outside the checkout and outside the source copy
    work.mkdir()
    out = _run([py, "-c", "import svbrdf_tool, pathlib; print(pathlib.Path(svbrdf_tool.__file__).parent)"], work, env)
    assert out.returncode == 0, out.stderr
    pkg = Path(out.stdout.strip())
    assert pkg.is_relative_to(venv), f"svbrdf_tool imported from {pkg}, not from the venv"
    return py, venv / "bin" / "svbrdf-tool", pkg, work, env


@pytest.mark.slow
def test_the_wheel_finds_its_model_and_names_model_without_one(wheel_venv):
    py, script, pkg, work, env = wheel_venv
    # the wheel carries the exporter but not the benchmarks' comparison variants
    assert (pkg / "export" / "graph.py").is_file() and not (pkg / "export" / "hostside.py").exists()

    # 1. the package-data copy is the default, byte for byte the shipped model
    out = _run([py, "-c", PROBE], work, env)
    assert out.returncode == 0, out.stderr
    found = json.loads(out.stdout.strip().splitlines()[-1])
    installed = pkg / "models" / "default"
    assert Path(found["model"]) == installed
    assert found["experts"] == json.loads((SHIPPED / "card.json").read_text())["n_experts"]
    for f in ("card.json", "model.onnx", "patterns.npy"):
        assert _sha256(installed / f) == _sha256(SHIPPED / f), f

    # 2. $SVBRDF_TOOL_MODEL comes first
    out = _run([py, "-c", "from svbrdf_tool.reconstruct import default_model_dir; print(default_model_dir())"],
               work, {**env, "SVBRDF_TOOL_MODEL": str(work / "elsewhere")})
    assert out.returncode == 0 and out.stdout.strip() == str(work / "elsewhere"), out.stderr

    # 3. no model anywhere: the command stops before reading anything, one line naming --model, exit 2
    shutil.rmtree(installed)
    dest = work / "recon"
    out = _run([script, "reconstruct", ROOT / "examples" / "brushed" / "scan", "-o", dest, "--resolution", "8", "-q"],
               work, env, timeout=300)
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: no default model") and "--model" in lines[0], out.stderr
    assert not dest.exists()
