"""What an output path may be (svbrdf_tool/safety.py; docs/production.md, "What an output path may be").

Every command that writes is pointed at one of its own inputs, spelled six ways
(the same path, ``path/.``, ``a/../a``, a symlink to it, a folder that contains
it, a path inside it), always with ``--overwrite`` where the command has one.
Each must end with exit status 2 and one ``error:`` line that names the output
and the input, with no traceback, and nothing under the test's folder may change:
every file keeps its sha256, no file, folder or temp folder appears.  Then what
``--overwrite`` may replace: an earlier output and another folder, never a folder
holding scan.json, card.json or device.json, and an earlier output survives a
failed run.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import pytest

from svbrdf_tool.errors import OutputError

from ._util import assert_one_line, frame_path, leftovers, run_cli, tree_digest

RES = 8  # the smallest resolution the CLI takes: used only where a run really goes on

SPELLINGS = ("same", "dot", "dotdot", "symlink", "parent", "inside")


def snapshot(root: Path) -> dict:
    """{relative path: sha256 | 'dir' | 'link:target'} of everything under ``root`` (symlinks not followed)."""
    out = {}
    for here, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(here) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "link:" + os.readlink(p)
            elif p.is_dir():
                out[rel] = "dir"
            else:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def spell(inp: Path, how: str, tmp_path: Path, inside: str) -> str:
    """``inp`` spelled ``how``; ``inside`` is the path below ``inp`` used by the ``inside`` spelling."""
    if how == "same":
        return str(inp)
    if how == "dot":
        return f"{inp}/."
    if how == "dotdot":
        return f"{inp.parent}/../{inp.parent.name}/{inp.name}"
    if how == "symlink":
        link = tmp_path / "link"
        link.symlink_to(inp)
        return str(link)
    if how == "parent":
        return str(inp.parent)
    return str(inp / inside)


GUARD = re.compile(r": the output( \(resolved: [^)]*\))? (is|lies inside|contains) the ")
"""What :func:`svbrdf_tool.safety.check_output` says (another refusal, such as "holds card.json", is not the guard)."""


def refused(capfd, tmp_path, out: str, inp, *args) -> str:
    """Run ``svbrdf-tool ARGS``; assert exit 2, the guard's one error line naming ``out`` and ``inp``, nothing changed."""
    before = snapshot(tmp_path)
    code, _, err = run_cli(capfd, *args)
    line = assert_one_line(code, err, out, str(inp))
    assert code == 2, (code, err)
    assert GUARD.search(line), line
    assert snapshot(tmp_path) == before, "files under the test folder changed"
    return line


def refused_call(tmp_path, out: str, inp, call) -> str:
    """The library's form of :func:`refused`: ``call()`` raises the guard's one-line OutputError, nothing changed."""
    before = snapshot(tmp_path)
    with pytest.raises(OutputError) as e:
        call()
    line = str(e.value)
    assert "\n" not in line and out in line and str(inp) in line and GUARD.search(line), line
    assert snapshot(tmp_path) == before, "files under the test folder changed"
    return line


# ----------------------------------------------------------------------------- inputs
@pytest.fixture
def inputs(tmp_path) -> Path:
    d = tmp_path / "in"
    d.mkdir()
    return d


@pytest.fixture
def scan(inputs, scan_copy) -> Path:
    return Path(shutil.move(scan_copy, inputs / "scan"))


@pytest.fixture
def maps(inputs) -> Path:
    """A tiny maps folder (procedural brushed metal, 8 x 8 texels)."""
    from svbrdf_tool.simulate.materials import procedural_material

    d = inputs / "maps"
    procedural_material("brushed", resolution=RES).save(d)
    return d


@pytest.fixture
def run_dir(inputs, prod_model) -> Path:
    """A copy of the finished training run the tiny model was exported from."""
    d = inputs / "run"
    shutil.copytree(Path(prod_model).parent / "run", d)
    return d


@pytest.fixture
def device_file(inputs) -> Path:
    from svbrdf_tool.device import load_device

    return load_device("builtin:lightstage-mini").save(inputs / "rig" / "device.json")


# ----------------------------------------------------------------------------- every command, six spellings
@pytest.mark.parametrize("how", SPELLINGS)
def test_reconstruct(capfd, tmp_path, scan, prod_model, how):
    out = spell(scan, how, tmp_path, "frames")
    refused(capfd, tmp_path, out, scan, "reconstruct", scan, "-o", out, "--model", prod_model, "--resolution", RES,
            "--workers", 1, "--no-materials", "-q", "--overwrite")


@pytest.mark.parametrize("how", SPELLINGS)
def test_batch(capfd, tmp_path, scan, prod_model, how):
    root = spell(scan, how, tmp_path, "frames")
    out = str(Path(root) / scan.name)  # batch writes ROOT/<scan name>
    refused(capfd, tmp_path, out, scan, "batch", scan, "-o", root, "--model", prod_model, "--resolution", RES,
            "--workers", 1, "--no-materials", "-q")


@pytest.mark.parametrize("how", SPELLINGS)
def test_simulate(capfd, tmp_path, maps, how):
    out = spell(maps, how, tmp_path, "maps")
    refused(capfd, tmp_path, out, maps, "simulate", "--maps", maps, "--device", "builtin:lightstage-mini",
            "--n-patterns", 2, "--camera-scale", 0.125, "--workers", 1, "-q", "--overwrite", "-o", out)


@pytest.mark.parametrize("cmd, name", [("export-gltf", "m.gltf"), ("export-usd", "m.usda")])
@pytest.mark.parametrize("how", SPELLINGS)
def test_export_materials(capfd, tmp_path, maps, how, cmd, name):
    out = spell(maps, how, tmp_path, f"maps/{name}")
    refused(capfd, tmp_path, out, maps, cmd, maps, "-o", out)


@pytest.mark.parametrize("how", SPELLINGS)
def test_relight(capfd, tmp_path, maps, how):
    out = spell(maps, how, tmp_path, "maps/relit.exr")
    refused(capfd, tmp_path, out, maps, "relight", maps, "--led", 0, "--device", "builtin:lightstage-mini",
            "--camera-scale", 0.125, "--workers", 1, "-q", "-o", out)


@pytest.mark.parametrize("how", SPELLINGS)
def test_validate(capfd, tmp_path, maps, scan, how):
    recon = shutil.move(maps, tmp_path / "recon")  # the scan is the input under test
    out = spell(scan, how, tmp_path, "frames/fig.png")
    refused(capfd, tmp_path, out, scan, "validate", recon, scan, "--capture", 0, "--downsample", 8, "--workers", 1,
            "-q", "-o", out)


@pytest.mark.parametrize("how", SPELLINGS)
def test_train(capfd, tmp_path, run_dir, how):
    """--out against the AE run it reuses, resuming (so that the trainer's own empty-folder check is not what refuses)."""
    out = spell(run_dir, how, tmp_path, "next")
    refused(capfd, tmp_path, out, run_dir, "train", "--config", "tiny", "--ae-from", run_dir, "--out", out,
            "--resume", "--max-minutes", 0.01, "--quiet")


@pytest.mark.parametrize("how", SPELLINGS)
def test_export_onnx(capfd, tmp_path, run_dir, how):
    out = spell(run_dir, how, tmp_path, "checkpoints")
    refused(capfd, tmp_path, out, run_dir, "export-onnx", run_dir, "-o", out, "--overwrite")


@pytest.mark.parametrize("how", SPELLINGS)
def test_device_info_save(capfd, tmp_path, device_file, how):
    out = spell(device_file, how, tmp_path, "copy.json")
    refused(capfd, tmp_path, out, device_file, "device-info", device_file, "--save", out)


@pytest.mark.parametrize("how", SPELLINGS)
def test_svbrdf_save(tmp_path, maps, how):
    from svbrdf_tool.svbrdf import SVBRDF

    out = spell(maps, how, tmp_path, "maps")
    sv = SVBRDF.load(maps)
    refused_call(tmp_path, out, maps, lambda: sv.save(out))


@pytest.mark.parametrize("how", SPELLINGS)
def test_export_run(tmp_path, run_dir, how):
    """The library's export_run checks its run itself (``inside``: with overwrite it replaced run/checkpoints)."""
    from svbrdf_tool.export.package import export_run

    out = spell(run_dir, how, tmp_path, "checkpoints")
    refused_call(tmp_path, out, run_dir, lambda: export_run(run_dir, out, overwrite=True))


@pytest.mark.parametrize("how", SPELLINGS)
def test_device_save(tmp_path, device_file, how):
    """Device.save never writes over the files the device was read from (``inside``: a path below the file)."""
    from svbrdf_tool.device import load_device

    out = spell(device_file, how, tmp_path, "copy.json")
    dev = load_device(device_file)
    refused_call(tmp_path, out, device_file, lambda: dev.save(out))


# ----------------------------------------------------------------------------- other inputs of a call
def test_reconstruct_onto_the_model(capfd, tmp_path, scan, prod_model):
    model = tmp_path / "in" / "model"
    shutil.copytree(prod_model, model)
    refused(capfd, tmp_path, str(model), model, "reconstruct", scan, "-o", model, "--model", model,
            "--resolution", RES, "--workers", 1, "-q", "--overwrite")


def test_reconstruct_onto_a_hard_link_of_the_patterns_file(capfd, tmp_path, scan, prod_model):
    """Another name for the same file (as on a case-insensitive file system) is the same path."""
    link = tmp_path / "in" / "P2.npy"
    os.link(scan / "patterns.npy", link)
    line = refused(capfd, tmp_path, str(link), scan / "patterns.npy", "reconstruct", scan, "-o", link, "--model",
                   prod_model, "--patterns", scan / "patterns.npy", "--resolution", RES, "--workers", 1, "-q",
                   "--overwrite")
    assert "is the patterns file" in line


def test_simulate_onto_the_device_folder(capfd, tmp_path, device_file):
    out = str(device_file.parent)
    refused(capfd, tmp_path, out, device_file, "simulate", "--material", "paper", "--device", device_file,
            "--n-patterns", 2, "--camera-scale", 0.125, "--resolution", RES, "--workers", 1, "-q", "--overwrite",
            "-o", out)


def test_device_info_save_onto_its_arrays(capfd, tmp_path, device_file):
    npz = device_file.with_suffix(".npz")
    refused(capfd, tmp_path, str(npz), npz, "device-info", device_file, "--save", npz)


def test_reconstruction_saved_into_its_scan(tmp_path, scan, prod_model):
    from svbrdf_tool.reconstruct import reconstruct

    sv = reconstruct(scan, model=prod_model, resolution=RES, workers=1, progress=False)
    before = snapshot(tmp_path)
    with pytest.raises(OutputError, match="scan folder"):
        sv.save(scan / "gt")
    assert snapshot(tmp_path) == before


# ----------------------------------------------------------------------------- what --overwrite may replace
def _reconstruct(capfd, scan, model, out, *extra):
    return run_cli(capfd, "reconstruct", scan, "-o", out, "--model", model, "--resolution", RES, "--workers", 1,
                   "--no-materials", "-q", *extra)


@pytest.mark.parametrize("earlier", ["ours", "other"])
def test_overwrite_replaces_an_earlier_output_or_another_folder(capfd, tmp_path, scan, prod_model, earlier_out,
                                                                earlier):
    if earlier == "other":
        shutil.rmtree(earlier_out)
        earlier_out.mkdir()
    (earlier_out / "stale.txt").write_text("from before")
    code, _, err = _reconstruct(capfd, scan, prod_model, earlier_out, "--overwrite")
    assert code == 0, err
    assert not (earlier_out / "stale.txt").exists()
    assert json.loads((earlier_out / "report.json").read_text())["config"]["resolution"] == RES
    assert leftovers(earlier_out.parent) == []


@pytest.mark.parametrize("marker", ["scan.json", "card.json", "device.json", "deep/scan.json"])
def test_overwrite_never_replaces_a_scan_model_or_device_folder(capfd, tmp_path, scan, prod_model, marker):
    target = tmp_path / "precious"
    (target / marker).parent.mkdir(parents=True)
    (target / marker).write_text("{}")
    before = snapshot(tmp_path)
    code, _, err = _reconstruct(capfd, scan, prod_model, target, "--overwrite")
    assert_one_line(code, err, str(target), f"holds {marker}", "not even with --overwrite")
    assert code == 2 and snapshot(tmp_path) == before


def test_simulate_replaces_a_simulated_scan_but_never_a_captured_one(capfd, tmp_path):
    args = ["simulate", "--material", "paper", "--device", "builtin:lightstage-mini", "--n-patterns", 2,
            "--camera-scale", 0.125, "--resolution", RES, "--workers", 1, "-q", "-o"]
    sim = tmp_path / "sim"
    assert run_cli(capfd, *args, sim)[0] == 0
    assert run_cli(capfd, *args, sim)[0] == 0  # an earlier simulated scan: replaced
    doc = json.loads((sim / "scan.json").read_text())
    del doc["meta"]["simulator"]  # now it looks like a captured scan
    (sim / "scan.json").write_text(json.dumps(doc))
    before = snapshot(tmp_path)
    code, _, err = run_cli(capfd, *args, sim, "--overwrite")
    assert_one_line(code, err, str(sim), "holds scan.json")
    assert code == 2 and snapshot(tmp_path) == before


def test_export_onnx_never_replaces_a_training_run(capfd, tmp_path, run_dir):
    other = tmp_path / "other-run"
    shutil.copytree(run_dir, other)
    before = snapshot(tmp_path)
    code, _, err = run_cli(capfd, "export-onnx", run_dir, "-o", other, "--overwrite")
    assert_one_line(code, err, str(other), "holds card.json")
    assert code == 2 and snapshot(tmp_path) == before


def test_a_failed_run_leaves_the_earlier_output_intact(capfd, tmp_path, scan, prod_model, earlier_out):
    before = tree_digest(earlier_out)
    bad = frame_path(scan, 3, 1)
    bad.write_bytes(bad.read_bytes()[:2000])
    code, _, err = _reconstruct(capfd, scan, prod_model, earlier_out, "--overwrite")
    assert_one_line(code, err, bad.name)
    assert code == 2
    assert tree_digest(earlier_out) == before
    assert leftovers(earlier_out.parent) == []


@pytest.mark.parametrize("there", ["device.json", "device.npz", "dangling link"])
def test_device_save_never_replaces_a_file(tmp_path, device_file, there):
    """A device file is a calibration: Device.save (a preset here, read from no file) replaces nothing, not even the
    .npz alone or a dangling symlink where device.json would go."""
    from svbrdf_tool.device import load_device

    target = device_file.parent / "device.json"
    if there == "device.npz":
        device_file.unlink()
    elif there == "dangling link":
        device_file.unlink()
        device_file.with_suffix(".npz").unlink()
        target.symlink_to(tmp_path / "elsewhere.json")
    before = snapshot(tmp_path)
    with pytest.raises(OutputError, match="never replaced") as e:
        load_device("builtin:lightstage-mini").save(target)
    assert str(target.with_suffix(".npz") if there == "device.npz" else target) in str(e.value)
    assert snapshot(tmp_path) == before


def test_device_save_that_fails_leaves_nothing(tmp_path, monkeypatch):
    """The disk fills while the flat field is written: no .npz, no device.json, no temporary file is left."""
    import dataclasses
    import errno

    import numpy as np

    import svbrdf_tool.device.model as device_model
    from svbrdf_tool.device import load_device

    mini = load_device("builtin:lightstage-mini")
    dev = dataclasses.replace(mini, flat_field=np.ones((mini.camera.height, mini.camera.width, 3), np.float32))

    def full(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(device_model, "write_exr", full)  # the name Device.save calls
    (tmp_path / "rig").mkdir()
    with pytest.raises(OutputError, match="No space left on device"):
        dev.save(tmp_path / "rig" / "device.json")
    assert os.listdir(tmp_path / "rig") == []


def test_help_states_the_rule(capfd):
    for cmd in ("reconstruct", "batch", "simulate", "export-gltf", "export-usd", "relight", "validate", "train",
                "export-onnx", "device-info"):
        code, out, _ = run_cli(capfd, cmd, "--help")
        assert code == 0 and "lie inside" in " ".join(out.split()), cmd
