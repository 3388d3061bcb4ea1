"""Bad scans (docs/scan-format.md section 6): each is refused with one line naming the file and the problem.

Every case starts from the valid tiny scan of ``_synth.write_scan`` (lightstage-mini,
256 x 256 camera, 16-bit TIFFs) and breaks one thing.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from svbrdf_tool.capture import ingest, load_scan
from svbrdf_tool.errors import InputError, MismatchError, SvbrdfError
from svbrdf_tool.io.images import write_exr, write_png16, write_png8, write_tiff16
from svbrdf_tool.patterns import save_patterns

from ._synth import CAMERA_PX, edit_manifest, mini_device, radiance_image, tiff_header, write_scan

RES = 32  # texture resolution for the ingest-time cases (small: speed)


def refused(cls, fn, *fragments):
    """Run ``fn``; it must raise ``cls`` with a one-line message holding every fragment."""
    with pytest.raises(cls) as info:
        fn()
    msg = str(info.value)
    print(msg)
    assert "\n" not in msg, msg
    for f in fragments:
        assert str(f) in msg, f"{f!r} not in {msg!r}"
    return msg


def load(d):
    return lambda: load_scan(d)


def run(d):
    return lambda: ingest(d, resolution=RES, progress=False)


# ------------------------------------------------------------------ frames
def test_missing_frame(scan_dir):
    os.remove(scan_dir / "frames/p01_e0.tif")
    refused(InputError, load(scan_dir), "p01_e0.tif", "not found", "captures[1].frames[0]")


def test_unreadable_frame_garbage(scan_dir):
    (scan_dir / "frames/p00_e1.tif").write_bytes(b"this is not a TIFF file" * 10)
    refused(InputError, load(scan_dir), "p00_e1.tif", "cannot open image")


def test_frame_is_a_directory(scan_dir):
    os.remove(scan_dir / "frames/p00_e1.tif")
    (scan_dir / "frames/p00_e1.tif").mkdir()
    refused(InputError, load(scan_dir), "p00_e1.tif", "not a regular file")


def test_empty_frame_file(scan_dir):
    (scan_dir / "frames/p00_e0.tif").write_bytes(b"")
    refused(InputError, load(scan_dir), "p00_e0.tif", "cannot open image")


def test_wrong_image_size(scan_dir):
    for i in range(2):
        write_tiff16(scan_dir / f"frames/p00_e{i}.tif", np.full((128, 128, 3), 0.2))
    refused(InputError, load(scan_dir), "p00_e0.tif", "128x128", "camera", "256x256")


def test_frames_of_different_sizes_in_one_bracket(scan_dir):
    write_tiff16(scan_dir / "frames/p01_e1.tif", np.full((CAMERA_PX, 200, 3), 0.2))
    refused(InputError, load(scan_dir), "p01_e1.tif", "200x256", "same bracket", "p01_e0.tif")


@pytest.mark.parametrize("channels", [1, 2, 5])
def test_wrong_channel_count(scan_dir, channels):
    a = np.full((CAMERA_PX, CAMERA_PX, channels), 0.2, np.float32)
    names = ["R", "G", "B", "A", "Z"][:channels] if channels > 1 else ["Y"]
    write_exr(scan_dir / "frames/p00_e0.exr", a, channel_names=names)
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][0].update(file="frames/p00_e0.exr"))
    refused(InputError, load(scan_dir), "p00_e0.exr", f"{channels} channel")


def test_eight_bit_frame_refused(scan_dir):
    write_png8(scan_dir / "frames/p00_e0.png", np.full((CAMERA_PX, CAMERA_PX, 3), 0.2), srgb=False)
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][0].update(file="frames/p00_e0.png"))
    refused(InputError, load(scan_dir), "p00_e0.png", "uint8", "16-bit")


def _huge_tiff(path: Path, width: int, height: int) -> None:
    """A header-only little-endian TIFF claiming width x height x 3 uint16 (no pixel data to speak of)."""
    path.write_bytes(tiff_header(width, height))


def test_huge_image_refused_before_reading(scan_dir):
    """A 10000 x 10000 x 3 header (300 M values) in a sparse file: refused from the header, nothing allocated."""
    path = scan_dir / "frames/p00_e0.tif"
    _huge_tiff(path, 10000, 10000)
    with open(path, "r+b") as f:
        f.truncate(600_000_100)  # sparse: no disk used, but plausible to OpenImageIO's own size check
    refused(InputError, load(scan_dir), "p00_e0.tif", "10000x10000x3", "refused before reading")


def test_huge_image_with_implausible_header(scan_dir):
    """OpenImageIO itself refuses a header claiming 20 GB from a 138-byte file; still one line naming the file."""
    _huge_tiff(scan_dir / "frames/p00_e0.tif", 60000, 60000)
    refused(InputError, load(scan_dir), "p00_e0.tif", "cannot open image", "captures[0].frames[0]")


@pytest.mark.parametrize("fmt,writer", [("exr", write_exr), ("png", write_png16), ("tif", write_tiff16)])
def test_truncated_frame(scan_dir, fmt, writer):
    rng = np.random.default_rng(1)  # noise: compressed data large enough that half of it cuts pixels
    path = scan_dir / f"frames/p01_e0.{fmt}"
    writer(path, rng.uniform(0.1, 0.3, (CAMERA_PX, CAMERA_PX, 3)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    edit_manifest(scan_dir, lambda d: d["captures"][1]["frames"][0].update(file=f"frames/p01_e0.{fmt}"))
    load_scan(scan_dir)  # the header is intact: the damage shows when the pixels are read
    refused(InputError, run(scan_dir), f"p01_e0.{fmt}", "cannot read pixels")


def test_corrupt_exr_header(scan_dir):
    write_exr(scan_dir / "frames/p00_e0.exr", np.full((CAMERA_PX, CAMERA_PX, 3), 0.2))
    data = bytearray((scan_dir / "frames/p00_e0.exr").read_bytes())
    data[0:4] = b"XXXX"  # break the magic number
    (scan_dir / "frames/p00_e0.exr").write_bytes(bytes(data))
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][0].update(file="frames/p00_e0.exr"))
    refused(InputError, load(scan_dir), "p00_e0.exr", "cannot open image")


def test_corrupt_png_data(scan_dir):
    rng = np.random.default_rng(2)
    path = scan_dir / "frames/p00_e1.png"
    write_png16(path, rng.uniform(0.1, 0.3, (CAMERA_PX, CAMERA_PX, 3)))
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)  # zero a run inside the IDAT stream: its CRC / zlib check fails
    path.write_bytes(bytes(data))
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][1].update(file="frames/p00_e1.png"))
    refused(InputError, run(scan_dir), "p00_e1.png", "cannot read pixels")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_inf_pixels(scan_dir, bad):
    img = radiance_image(0) * 0.004
    img[100:103, 50] = bad
    write_exr(scan_dir / "frames/p00_e0.exr", img)
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][0].update(file="frames/p00_e0.exr"))
    refused(InputError, run(scan_dir), "p00_e0.exr", "NaN or Inf", "3 pixel")


def test_every_frame_saturated(scan_dir):
    for i in range(2):
        write_tiff16(scan_dir / f"frames/p01_e{i}.tif", np.ones((CAMERA_PX, CAMERA_PX, 3)))
    refused(InputError, run(scan_dir), "scan.json", "captures[1] (pattern 1)", "every pixel of the sample is saturated",
            "p01_e0.tif")


@pytest.mark.parametrize("exposure", [0, -0.01])
def test_exposure_not_positive(scan_dir, exposure):
    edit_manifest(scan_dir, lambda d: d["captures"][1]["frames"][1].update(exposure_s=exposure))
    refused(InputError, load(scan_dir), "scan.json", "captures[1].frames[1].exposure_s", "must be > 0")


def test_exposure_nan(scan_dir):
    text = (scan_dir / "scan.json").read_text().replace('"exposure_s": 0.016', '"exposure_s": NaN', 1)
    (scan_dir / "scan.json").write_text(text)
    refused(InputError, load(scan_dir), "scan.json", "exposure_s", "finite")


def test_dark_frame_wrong_size(scan_dir):
    write_tiff16(scan_dir / "dark.tif", np.zeros((64, 64, 3)))
    edit_manifest(scan_dir, lambda d: d.update(dark={"file": "dark.tif", "exposure_s": 0.01}))
    refused(InputError, load(scan_dir), "dark.tif", "64x64")


# ------------------------------------------------------------------ paths
def test_path_with_dotdot(scan_dir):
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][0].update(file="../outside.tif"))
    refused(InputError, load(scan_dir), "scan.json", "captures[0].frames[0]", "leaves the scan folder")


def test_path_with_dotdot_inside_then_out(scan_dir):
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][0].update(file="frames/../../x.tif"))
    refused(InputError, load(scan_dir), "scan.json", "leaves the scan folder")


@pytest.mark.parametrize("path", ["/etc/passwd", "C:\\frames\\a.tif", "\\\\server\\share\\a.tif"])
def test_absolute_path(scan_dir, path):
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][0].update(file=path))
    refused(InputError, load(scan_dir), "scan.json", "absolute path")


def test_symlink_leaving_the_folder(scan_dir, tmp_path):
    outside = tmp_path / "elsewhere.tif"
    write_tiff16(outside, radiance_image(0) * 0.004)
    os.remove(scan_dir / "frames/p00_e0.tif")
    os.symlink(outside, scan_dir / "frames/p00_e0.tif")
    refused(InputError, load(scan_dir), "scan.json", "outside the scan folder", "p00_e0.tif")


def test_symlinked_folder_leaving_the_scan(scan_dir, tmp_path):
    (tmp_path / "ext").mkdir()
    os.rename(scan_dir / "frames", tmp_path / "ext" / "frames")
    os.symlink(tmp_path / "ext" / "frames", scan_dir / "frames")
    refused(InputError, load(scan_dir), "outside the scan folder")


def test_patterns_path_escape(scan_dir):
    edit_manifest(scan_dir, lambda d: d["patterns"].update(file="../patterns.npy"))
    refused(InputError, load(scan_dir), "scan.json", "patterns.file", "leaves the scan folder")


def test_device_path_escape(scan_dir):
    edit_manifest(scan_dir, lambda d: d.update(device="../device.json"))
    refused(InputError, load(scan_dir), "scan.json", "device", "leaves the scan folder")


def test_nul_in_path(scan_dir):
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][0].update(file="frames/a\u0000.tif"))
    refused(InputError, load(scan_dir), "scan.json", "NUL")


# ---------------------------------------------------------------- manifest
def test_no_manifest(tmp_path):
    (tmp_path / "empty").mkdir()
    refused(InputError, load(tmp_path / "empty"), "empty", "no scan.json")


def test_scan_folder_missing(tmp_path):
    refused(InputError, load(tmp_path / "nope"), "nope", "not found")


def test_malformed_json(scan_dir):
    (scan_dir / "scan.json").write_text('{"format": "svbrdf-tool/scan", "version": 1,,}')
    refused(InputError, load(scan_dir), "scan.json", "malformed JSON", "line 1")


def test_manifest_not_an_object(scan_dir):
    (scan_dir / "scan.json").write_text("[1, 2, 3]")
    refused(InputError, load(scan_dir), "scan.json", "JSON object")


def test_wrong_format_name(scan_dir):
    edit_manifest(scan_dir, lambda d: d.update(format="svbrdf-tool/device"))
    refused(InputError, load(scan_dir), "scan.json", "not a scan manifest")


@pytest.mark.parametrize("version", [2, 0, "1"])
def test_unknown_format_version(scan_dir, version):
    edit_manifest(scan_dir, lambda d: d.update(version=version))
    refused(InputError, load(scan_dir), "scan.json", "unsupported scan format version")


@pytest.mark.parametrize("field", ["device", "patterns", "captures"])
def test_missing_manifest_field(scan_dir, field):
    edit_manifest(scan_dir, lambda d: d.pop(field))
    refused(InputError, load(scan_dir), "scan.json", f"missing required field '{field}'")


def test_missing_frame_field(scan_dir):
    edit_manifest(scan_dir, lambda d: d["captures"][0]["frames"][0].pop("exposure_s"))
    refused(InputError, load(scan_dir), "scan.json", "captures[0].frames[0]", "exposure_s")


@pytest.mark.parametrize(
    "mutate,fragment",
    [
        (lambda d: d.update(captures={"pattern": 0}), "captures: expected array"),
        (lambda d: d.update(captures=[]), "at least 1"),
        (lambda d: d["captures"][0].update(pattern=-1), "captures[0].pattern"),
        (lambda d: d["captures"][0].update(pattern=1.5), "captures[0].pattern"),
        (lambda d: d["captures"][0].update(frames=[]), "captures[0].frames"),
        (lambda d: d.update(colour="red"), "colour: unknown field"),
        (lambda d: d["patterns"].update(sha256="abc"), "patterns.sha256"),
        (lambda d: d.update(device_fingerprint="XYZ"), "device_fingerprint"),
        (lambda d: d.update(sensor={"saturation": 1.5}), "sensor.saturation"),
    ],
)
def test_schema_violations(scan_dir, mutate, fragment):
    edit_manifest(scan_dir, mutate)
    refused(InputError, load(scan_dir), "scan.json", "invalid scan file", fragment)


# ---------------------------------------------------------------- device
def test_unknown_device_preset(scan_dir):
    edit_manifest(scan_dir, lambda d: d.update(device="builtin:lightstage-9000"))
    refused(InputError, load(scan_dir), "scan.json", "unknown device preset 'lightstage-9000'", "lightstage-mini")


def test_device_file_missing(scan_dir):
    edit_manifest(scan_dir, lambda d: d.update(device="calib/device.json"))
    refused(InputError, load(scan_dir), "device.json", "not found")


def test_device_file_malformed(scan_dir):
    (scan_dir / "device.json").write_text("{ not json")
    edit_manifest(scan_dir, lambda d: d.update(device="device.json"))
    refused(InputError, load(scan_dir), "device.json", "malformed JSON")


def test_wrong_device_fingerprint(scan_dir):
    edit_manifest(scan_dir, lambda d: d.update(device_fingerprint="0" * 64))
    refused(MismatchError, load(scan_dir), "scan.json", "fingerprint", "lightstage-mini")


# ---------------------------------------------------------------- patterns
def test_patterns_file_missing(scan_dir):
    os.remove(scan_dir / "patterns.npy")
    refused(InputError, load(scan_dir), "patterns.npy", "not found")


def test_wrong_patterns_hash(scan_dir):
    edit_manifest(scan_dir, lambda d: d["patterns"].update(sha256="f" * 64))
    refused(MismatchError, load(scan_dir), "patterns.npy", "scan.json", "does not match")


def test_external_patterns_with_another_hash(scan_dir, tmp_path):
    other = tmp_path / "model_patterns.npy"
    save_patterns(other, np.full((2, mini_device().n_leds), 1.0))
    msg = refused(MismatchError, lambda: load_scan(scan_dir, patterns=other), "model_patterns.npy", "scan.json",
                  "not captured with these patterns")
    assert str(scan_dir / "patterns.npy") in msg  # both files named


def test_patterns_wrong_led_count(scan_dir):
    sha = save_patterns(scan_dir / "patterns.npy", np.zeros((2, 100)))
    edit_manifest(scan_dir, lambda d: d["patterns"].update(sha256=sha))
    refused(InputError, load(scan_dir), "patterns.npy", "100 columns", "768 LEDs")


def test_pattern_count_more_rows_than_captures(scan_dir):
    sha = save_patterns(scan_dir / "patterns.npy", np.zeros((3, mini_device().n_leds)))
    edit_manifest(scan_dir, lambda d: d["patterns"].update(sha256=sha))
    refused(InputError, load(scan_dir), "scan.json", "pattern count mismatch", "3 rows", "2 captures", "rows without a capture: 2")


def test_pattern_index_beyond_patterns_file(scan_dir):
    edit_manifest(scan_dir, lambda d: d["captures"][1].update(pattern=5))
    refused(InputError, load(scan_dir), "scan.json", "captures[1].pattern is 5", "2 rows")


def test_pattern_captured_twice(scan_dir):
    edit_manifest(scan_dir, lambda d: d["captures"][1].update(pattern=0))
    refused(InputError, load(scan_dir), "scan.json", "pattern 0 is captured twice")


# ---------------------------------------------------------------- API
def test_bad_resolution(scan_dir):
    for r in (0, -3, 10**6, 2.5):
        refused(InputError, lambda: ingest(scan_dir, resolution=r, progress=False), "resolution")


def test_output_larger_than_memory_refused_before_allocating(scan_dir, monkeypatch):
    import importlib

    ingest_module = importlib.import_module("svbrdf_tool.capture.ingest")  # the module (the package's `ingest` is the function)
    monkeypatch.setattr(ingest_module, "physical_memory_bytes", lambda: 1 << 20)  # pretend 1 MiB of RAM
    refused(InputError, lambda: ingest(scan_dir, resolution=256, progress=False), "scan.json", "256x256 texels x 2 patterns",
            "use a lower resolution")


def test_every_error_is_an_svbrdf_error():
    """The classes the CLI turns into one line and exit status 2."""
    assert issubclass(InputError, SvbrdfError) and issubclass(MismatchError, SvbrdfError)


def test_valid_scan_still_loads(scan_dir):
    """Control: the unbroken fixture scan loads and ingests, so each case above fails for its one defect."""
    m = ingest(scan_dir, resolution=RES, progress=False)
    assert m.mask.all() and not m.warnings


# ---------------------------------------------------------------- CLI
def _cli(capsys, *args):
    from svbrdf_tool.cli import main

    with pytest.raises(SystemExit) as e:
        main(list(args))
    out, err = capsys.readouterr()
    return e.value.code, err


@pytest.fixture
def recon_dir(tmp_path):
    """A tiny SVBRDF maps folder, so ``svbrdf-tool validate RECON SCAN`` gets as far as reading the scan."""
    from svbrdf_tool.svbrdf import SVBRDF

    R = 4
    z = np.zeros((R, R, 3), np.float32)
    n = z.copy()
    n[..., 2] = 1
    t = z.copy()
    t[..., 0] = 1
    sv = SVBRDF(diffuse_albedo=z + 0.5, specular_albedo=z + 0.1, normal=n, tangent=t,
                roughness=np.full((R, R, 2), 0.2, np.float32), mask=np.ones((R, R), bool))
    sv.save(tmp_path / "recon", previews=False)
    return tmp_path / "recon"


def _corrupt_png_frame(d):
    rng = np.random.default_rng(3)
    path = d / "frames/p00_e1.png"
    write_png16(path, rng.uniform(0.1, 0.3, (CAMERA_PX, CAMERA_PX, 3)))
    data = bytearray(path.read_bytes())
    data[len(data) // 2:len(data) // 2 + 64] = bytes(64)
    path.write_bytes(bytes(data))
    edit_manifest(d, lambda m: m["captures"][0]["frames"][1].update(file="frames/p00_e1.png"))


@pytest.mark.parametrize(
    "breakage,fragment",
    [
        (lambda d: os.remove(d / "frames/p00_e0.tif"), "p00_e0.tif: frame file not found"),
        (lambda d: edit_manifest(d, lambda m: m["captures"][0]["frames"][0].update(file="../x.tif")), "leaves the scan folder"),
        (lambda d: (d / "scan.json").write_text("{"), "malformed JSON"),
        (lambda d: edit_manifest(d, lambda m: m.update(device="builtin:nope")), "unknown device preset"),
        (lambda d: edit_manifest(d, lambda m: m["patterns"].update(sha256="0" * 64)), "does not match"),
        (lambda d: edit_manifest(d, lambda m: m["captures"].pop()), "pattern count mismatch"),
        (lambda d: (d / "frames/p00_e1.tif").write_bytes((d / "frames/p00_e1.tif").read_bytes()[:3000]), "cannot read pixels"),
        (lambda d: _corrupt_png_frame(d), "p00_e1.png: cannot read pixels"),  # libpng's own stderr line held back
    ],
)
def test_cli_one_line_exit_2(scan_dir, recon_dir, capfd, breakage, fragment):
    """Through the console entry point: exit status 2, one line ``error: <file>: <problem>``, no traceback.

    ``capfd`` (file-descriptor capture) also sees what C libraries print on fd 2.
    """
    breakage(scan_dir)
    code, err = _cli(capfd, "validate", str(recon_dir), str(scan_dir), "--capture", "0", "-q")
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], err
    assert "Traceback" not in err
