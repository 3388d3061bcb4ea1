"""``svbrdf-tool simulate`` on the command line: a smoke test and the errors a user can cause."""

from __future__ import annotations

import json

import pytest

from svbrdf_tool.cli import main


def _run(capsys, *args):
    with pytest.raises(SystemExit) as e:
        main(list(args))
    out, err = capsys.readouterr()
    return e.value.code, out, err


def test_simulate_smoke(tmp_path, capsys):
    out = tmp_path / "scan"
    code, stdout, err = _run(capsys, "simulate", "--material", "fabric", "--device", "builtin:lightstage-mini",
                             "--resolution", "24", "--camera-scale", "0.125", "--n-patterns", "2", "--holdout", "1",
                             "--workers", "1", "--seed", "3", "-o", str(out), "-q")
    assert code == 0, err
    assert "wrote" in stdout and "2 captures + 1 held-out" in stdout
    assert "no patterns file given" in err and "random 8-bit patterns" in err  # says so
    doc = json.loads((out / "scan.json").read_text())
    assert doc["meta"]["simulator"]["material"] == "fabric" and doc["meta"]["simulator"]["seed"] == 3
    assert (out / "gt" / "maps" / "roughness.exr").exists()
    import svbrdf_tool

    m = svbrdf_tool.ingest(out, resolution=24, progress=False)  # what the CLI wrote ingests
    assert m.rgb.shape == (24 * 24, 2, 3) and m.mask.any()


@pytest.mark.parametrize("args, needle", [
    (["--material", "brushd"], "did you mean 'brushed'"),
    (["--material", "velvet"], "valid materials: brushed, fabric, leather, paper, wood"),
    (["--material", "wood", "--exposures", "soon"], "exposures"),
    (["--material", "wood", "--device", "builtin:lightstage-9"], "unknown device preset"),
    (["--material", "wood", "--patterns", "missing.npy"], "patterns file not found"),
    ([], "exactly one"),
])
def test_simulate_errors_are_one_line(tmp_path, capsys, args, needle):
    code, out, err = _run(capsys, "simulate", *args, "--device" if "--device" not in args else "--seed",
                          "builtin:lightstage-mini" if "--device" not in args else "0", "-o", str(tmp_path / "s"), "-q")
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err
    assert not (tmp_path / "s").exists()


def test_package_is_callable_as_simulate(tmp_path):
    import importlib

    import svbrdf_tool

    importlib.import_module("svbrdf_tool.simulate")  # the package attribute is now the module ...
    assert callable(svbrdf_tool.simulate)  # ... which forwards to simulate()
    res = svbrdf_tool.simulate(tmp_path / "s", material="paper", device="builtin:lightstage-mini", n_patterns=1,
                               resolution=8, camera_scale=0.0625, noise=False, workers=1, progress=False)
    assert res.n_captures == 1 and (tmp_path / "s" / "scan.json").exists()


@pytest.mark.slow
def test_runtime_modules_import_without_torch():
    import subprocess
    import sys

    code = ("import sys; import svbrdf_tool.simulate, svbrdf_tool.relight, svbrdf_tool.cli.simulate, "
            "svbrdf_tool.cli.relight, svbrdf_tool.cli.validate; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr
