"""Smoke tests of `svbrdf-tool export-gltf` and `svbrdf-tool export-usd` on a maps folder."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from outputs_samples import brushed_metal

from svbrdf_tool.cli import main
from svbrdf_tool.io.images import write_exr


def run(capsys, *args):
    with pytest.raises(SystemExit) as e:
        main(list(args))
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


@pytest.fixture
def recon(tmp_path):
    d = tmp_path / "recon"
    sv = brushed_metal(16, mask_border=1, garbage=0.0)  # SVBRDF.save's previews want finite values
    sv.save(d)
    return d


@pytest.mark.parametrize("name", ["m.gltf", "m.glb", "m.usda", "m.usdz"])
def test_export_writes_the_file(capsys, recon, tmp_path, name):
    cmd = "export-gltf" if name.endswith(("gltf", "glb")) else "export-usd"
    code, out, err = run(capsys, cmd, str(recon), "-o", str(tmp_path / "out" / name), "--name", "brushed")
    assert code == 0, err
    assert out.strip() == f"wrote {tmp_path / 'out' / name}"
    assert (tmp_path / "out" / name).is_file()
    if name == "m.gltf":
        doc = json.loads((tmp_path / "out" / name).read_text())
        assert doc["materials"][0]["name"] == "brushed"
        assert doc["materials"][0]["extras"]["svbrdf_tool"]["sample_size_mm"] == [200.0, 200.0]


def test_export_help_lists_both_commands(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "export-gltf" in out and "export-usd" in out


@pytest.mark.parametrize("cmd, out_name", [("export-gltf", "m.glb"), ("export-usd", "m.usda")])
def test_export_errors_are_one_line(capsys, recon, tmp_path, cmd, out_name):
    # not a maps folder
    code, _, err = run(capsys, cmd, str(tmp_path / "nowhere"), "-o", str(tmp_path / out_name))
    assert code == 2 and err.count("\n") == 1 and "not an SVBRDF folder" in err
    # wrong output extension
    code, _, err = run(capsys, cmd, str(recon), "-o", str(tmp_path / "m.fbx"))
    assert code == 2 and "output must end in" in err
    # a corrupt map: roughness of zero
    write_exr(recon / "maps" / "roughness.exr", np.zeros((16, 16, 3), np.float32))
    code, _, err = run(capsys, cmd, str(recon), "-o", str(tmp_path / out_name))
    assert code == 2 and err.count("\n") == 1
    assert "roughness (ax, ay) outside (0, 1]" in err and str(recon) in err
    assert not os.path.exists(tmp_path / out_name)
