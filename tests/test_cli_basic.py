"""The ``svbrdf-tool`` command line: version, help and ``device-info`` (good and bad input).

Errors a user can cause exit with status 2 and print one line on stderr, no traceback.
A few cases run the real console script in a subprocess; the rest call
``svbrdf_tool.cli.main(argv)`` in-process (the same code path, faster).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

import svbrdf_tool
from svbrdf_tool.cli import main
from svbrdf_tool.device import load_device


def _subprocess(*args):
    exe = shutil.which("svbrdf-tool")
    entry = "import sys; from svbrdf_tool.cli import main; main(sys.argv[1:])"
    cmd = [exe, *args] if exe else [sys.executable, "-c", entry, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def _run(capsys, *args):
    with pytest.raises(SystemExit) as e:
        main(list(args))
    out, err = capsys.readouterr()
    return e.value.code, out, err


def _assert_one_line_error(code, out, err):
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ")
    assert "Traceback" not in err
    return lines[0]


# ---------------------------------------------------------------- subprocess
def test_console_script_version():
    r = _subprocess("--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"svbrdf-tool, version {svbrdf_tool.__version__}"


@pytest.mark.slow
def test_console_script_bad_device_exits_2_with_one_line():
    r = _subprocess("device-info", "builtin:no-such-rig")
    line = _assert_one_line_error(r.returncode, r.stdout, r.stderr)
    assert "no-such-rig" in line and "lightstage-12288" in line and "lightstage-mini" in line


@pytest.mark.slow
def test_console_script_device_info():
    r = _subprocess("device-info", "lightstage-mini")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["n_leds"] == 768


# ---------------------------------------------------------------- in-process
def test_help_lists_device_info(capsys):
    code, out, _ = _run(capsys, "--help")
    assert code == 0
    assert "Usage: svbrdf-tool" in out and "device-info" in out and "--version" in out
    code, out, _ = _run(capsys, "device-info", "--help")
    assert code == 0 and "DEVICE" in out and "--save" in out


def test_device_info_prints_the_device(capsys):
    code, out, _ = _run(capsys, "device-info", "builtin:lightstage-12288")
    assert code == 0
    info = json.loads(out)
    d = load_device("lightstage-12288")
    assert info["name"] == "lightstage-12288" and info["fingerprint"] == d.fingerprint
    assert info["n_leds"] == 12288 and info["n_groups"] == 192
    assert info["camera"]["width"] == 1024 and info["camera"]["centre_mm"] == [0.0, -450.0, 450.0]
    assert info["sample_size_mm"] == [200.0, 200.0]
    code, out_default, _ = _run(capsys, "device-info")  # the default device is the paper's
    assert code == 0 and json.loads(out_default)["fingerprint"] == d.fingerprint


def test_device_info_save_and_reload(tmp_path, capsys):
    target = tmp_path / "rig" / "device.json"
    code, out, err = _run(capsys, "device-info", "lightstage-mini", "--save", str(target))
    assert code == 0 and "wrote" in err
    assert target.exists() and target.with_suffix(".npz").exists()
    code, out2, _ = _run(capsys, "device-info", str(target))
    assert code == 0 and json.loads(out2)["fingerprint"] == json.loads(out)["fingerprint"]


def test_missing_device_file(tmp_path, capsys):
    line = _assert_one_line_error(*_run(capsys, "device-info", str(tmp_path / "absent.json")))
    assert "absent.json" in line


def test_malformed_device_json(tmp_path, capsys):
    bad = tmp_path / "device.json"
    bad.write_text('{"format": "svbrdf-tool/device",\n "version": 1,,\n}')
    line = _assert_one_line_error(*_run(capsys, "device-info", str(bad)))
    assert "device.json" in line and "line 2 column" in line


def test_schema_violation_names_the_field(tmp_path, capsys):
    doc = load_device("lightstage-mini").to_json()
    doc["camera"]["K"] = [[1.0, 0.0, 0.0]]
    bad = tmp_path / "device.json"
    bad.write_text(json.dumps(doc))
    line = _assert_one_line_error(*_run(capsys, "device-info", str(bad)))
    assert "camera.K" in line


def test_usage_errors_exit_2_without_traceback(capsys):
    for args in (["device-info", "--bogus"], ["no-such-command"]):
        code, out, err = _run(capsys, *args)
        assert code == 2 and "Traceback" not in err and "Error" in err
