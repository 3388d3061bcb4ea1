"""Bad input and faults, end to end through ``svbrdf-tool reconstruct`` (docs/production.md).

Every case copies the good scan (and, where it breaks it, the model), breaks one
thing, and runs the console entry point in this process with an earlier output
folder at ``-o``.  Each must give: exit status != 0, exactly one line on stderr
starting with ``error:`` (``interrupted`` for Ctrl-C) that names the file and the
problem, no traceback, no temp folder left beside the output, and the earlier
output byte-identical (``tree_digest``).  A few cases write to a fresh path
instead and check that nothing appears there.

The capture layer's own tests (tests/capture/test_bad_input.py, through
``load_scan``/``ingest`` and ``svbrdf-tool validate``) cover more variants of the
same scan defects on a synthetic scan (TIFF truncation, 8-bit frames, dark-frame
size, NUL in paths, Windows/UNC absolute paths, schema violations, pattern
coverage, huge TIFF headers); this file does not repeat those and adds the whole
command: model packages, device files, output folders, disk full and Ctrl-C.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from svbrdf_tool.io.images import read_image, write_exr, write_png8, write_png16, write_tiff16
from svbrdf_tool.patterns import save_patterns

from ._util import (FAULT_RES, assert_one_line, camera_size, edit_json, edit_manifest, frame_path,
                    interrupt_while_writing, leftovers, noise_image, run_cli, tree_digest)

ALLOC_LIMIT_BYTES = 64 << 20
"""Peak traced allocation allowed while refusing a huge declared size: the declared
arrays would be gigabytes; the refusal itself needs a few MB (the good scan's headers)."""


class Bench:
    """One case: a broken copy of the scan (and model), an earlier output in place, the CLI."""

    def __init__(self, tmp_path, scan, model, out, capfd):
        self.tmp, self.scan, self.model, self.out, self.capfd = tmp_path, scan, model, out, capfd
        self.before = tree_digest(out)
        self.hw = camera_size(scan)  # (height, width) of the frames, read before anything is broken

    def reconstruct(self, *extra, scan=None, model=None, out=None, res=FAULT_RES):
        args = ["reconstruct", scan or self.scan, "-o", out or self.out, "--model", model or self.model,
                "--resolution", res, "--workers", 1, "-q", *extra]
        return run_cli(self.capfd, *args)

    def fails(self, *fragments, extra=(), scan=None, model=None, out=None, res=FAULT_RES, prefix="error: ") -> str:
        """Run; assert the one-line refusal and that nothing was written or damaged. Returns the line."""
        existed = out is None or Path(out).exists() or Path(out).is_symlink()
        code, _, err = self.reconstruct(*extra, scan=scan, model=model, out=out, res=res)
        line = assert_one_line(code, err, *fragments, prefix=prefix)
        assert code == 2, (code, err)
        self.assert_untouched(out, existed)
        return line

    def assert_untouched(self, out=None, existed=True):
        assert tree_digest(self.out) == self.before, "the earlier output was changed"
        for folder in {self.out.parent, Path(out or self.out).parent}:
            if folder.is_dir():
                assert leftovers(folder) == [], leftovers(folder)
        if not existed:
            assert not Path(out).exists(), f"{out} was created"


@pytest.fixture
def bench(tmp_path, scan_copy, prod_model, earlier_out, capfd):
    return Bench(tmp_path, scan_copy, prod_model, earlier_out, capfd)


def _use_frame(scan, capture, frame, new_name):
    """Point captures[capture].frames[frame] at ``frames/new_name``."""
    edit_manifest(scan, lambda d: d["captures"][capture]["frames"][frame].update(file=f"frames/{new_name}"))
    return scan / "frames" / new_name


def test_control_the_good_scan_reconstructs(bench):
    """Control: the unbroken copies reconstruct, so each case below fails for its one defect."""
    fresh = bench.tmp / "fresh"
    code, out, err = bench.reconstruct(out=fresh)
    assert code == 0, err
    assert (fresh / "report.json").is_file() and err.strip() == ""
    assert leftovers(bench.tmp) == []


# ---------------------------------------------------------------------------- frames
@pytest.mark.parametrize("fmt,writer", [("exr", write_exr), ("png", write_png16)])
def test_truncated_frame(bench, fmt, writer):
    path = _use_frame(bench.scan, 2, 1, f"cut.{fmt}")
    writer(path, noise_image(bench.hw + (3,)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # header intact, pixels cut
    bench.fails(f"cut.{fmt}", "cannot read pixels")


def test_corrupt_exr_header(bench):
    path = _use_frame(bench.scan, 0, 0, "bad.exr")
    write_exr(path, noise_image(bench.hw + (3,)))
    data = bytearray(path.read_bytes())
    data[0:4] = b"XXXX"  # the magic number
    path.write_bytes(bytes(data))
    bench.fails("bad.exr", "cannot open image")


def test_corrupt_png_data(bench):
    """A zeroed run inside the IDAT stream; libpng's own stderr line must not appear beside ours."""
    path = _use_frame(bench.scan, 1, 2, "bad.png")
    write_png16(path, noise_image(bench.hw + (3,), seed=2))
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)
    path.write_bytes(bytes(data))
    bench.fails("bad.png", "cannot read pixels")


def test_garbage_frame(bench):
    frame_path(bench.scan, 3, 0).write_bytes(b"not an image at all " * 50)
    bench.fails(frame_path(bench.scan, 3, 0).name, "cannot open image")


@pytest.mark.parametrize("channels", [1, 2])
def test_wrong_channel_count(bench, channels):
    """(An RGBA frame is accepted: channels are looked up by name, extra ones ignored.)"""
    path = _use_frame(bench.scan, 0, 1, "ch.exr")
    names = {1: ["Y"], 2: ["R", "G"]}[channels]
    write_exr(path, np.full(bench.hw + (channels,), 0.2, np.float32), channel_names=names)
    bench.fails("ch.exr", f"{channels} channel")


def test_eight_bit_frame(bench):
    path = _use_frame(bench.scan, 0, 2, "eight.png")
    write_png8(path, np.full(bench.hw + (3,), 0.2), srgb=False)
    bench.fails("eight.png", "16-bit")


def test_frames_of_different_sizes_in_one_bracket(bench):
    h, w = bench.hw
    path = frame_path(bench.scan, 4, 2)
    write_tiff16(path, np.full((h, w - 56, 3), 0.2))
    bench.fails(path.name, "same bracket")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
def test_nan_inf_pixels(bench, bad):
    src = frame_path(bench.scan, 1, 0)
    img = read_image(src, channels=3)
    h, w = img.shape[:2]
    img[h // 2:h // 2 + 3, w // 2] = bad  # inside the sample's footprint
    write_exr(_use_frame(bench.scan, 1, 0, "nonfinite.exr"), img)
    bench.fails("nonfinite.exr", "NaN or Inf")


def test_every_frame_of_a_capture_saturated(bench):
    doc = json.loads((bench.scan / "scan.json").read_text())
    for fr in doc["captures"][5]["frames"]:
        write_tiff16(bench.scan / fr["file"], np.ones(bench.hw + (3,)))
    bench.fails("scan.json", "captures[5]", "saturated")


@pytest.mark.parametrize("exposure", [0, -0.004])
def test_exposure_not_positive(bench, exposure):
    edit_manifest(bench.scan, lambda d: d["captures"][2]["frames"][1].update(exposure_s=exposure))
    bench.fails("scan.json", "captures[2].frames[1].exposure_s", "must be > 0")


# ---------------------------------------------------------------------------- manifest
@pytest.mark.parametrize("field", ["device", "patterns", "captures", "version"])
def test_missing_manifest_field(bench, field):
    edit_manifest(bench.scan, lambda d: d.pop(field))
    bench.fails("scan.json", field)


def test_missing_frame_field(bench):
    edit_manifest(bench.scan, lambda d: d["captures"][0]["frames"][0].pop("file"))
    bench.fails("scan.json", "captures[0].frames[0]", "file")


@pytest.mark.parametrize("version", [2, 99])
def test_unknown_format_version(bench, version):
    edit_manifest(bench.scan, lambda d: d.update(version=version))
    bench.fails("scan.json", "unsupported scan format version")


def test_malformed_manifest(bench):
    (bench.scan / "scan.json").write_text('{"format": "svbrdf-tool/scan", "version": 1,')
    bench.fails("scan.json", "malformed JSON")


def test_scan_folder_missing(bench):
    bench.fails("nowhere", "not found", scan=bench.tmp / "nowhere")


# ---------------------------------------------------------------------------- paths
def test_path_with_dotdot(bench):
    shutil.copy(frame_path(bench.scan, 0, 0), bench.tmp / "outside.tif")
    edit_manifest(bench.scan, lambda d: d["captures"][0]["frames"][0].update(file="../outside.tif"))
    bench.fails("scan.json", "leaves the scan folder")


def test_absolute_path(bench):
    shutil.copy(frame_path(bench.scan, 0, 0), bench.tmp / "outside.tif")
    edit_manifest(bench.scan, lambda d: d["captures"][0]["frames"][0].update(file=str(bench.tmp / "outside.tif")))
    bench.fails("scan.json", "absolute path")


def test_symlinked_frame_leaving_the_folder(bench):
    path = frame_path(bench.scan, 6, 1)
    shutil.move(path, bench.tmp / "elsewhere.tif")
    os.symlink(bench.tmp / "elsewhere.tif", path)
    bench.fails("scan.json", "outside the scan folder")


def test_symlinked_frames_folder_leaving_the_scan(bench):
    shutil.move(bench.scan / "frames", bench.tmp / "frames-elsewhere")
    os.symlink(bench.tmp / "frames-elsewhere", bench.scan / "frames")
    bench.fails("scan.json", "outside the scan folder")


def _scan_with_device_file(scan) -> Path:
    """Write the scan's device afresh as scan/device.json + device.npz (Device.save) and point scan.json at it."""
    from svbrdf_tool.device import load_device

    ref = json.loads((scan / "scan.json").read_text())["device"]
    if not ref.startswith("builtin:") and (scan / ref).resolve() == (scan / "device.json").resolve():
        return scan / "device.json"  # already a device file of its own (Device.save never writes over its source)
    dev = load_device(ref) if ref.startswith("builtin:") else load_device(scan / ref)
    path = dev.save(scan / "device.json")
    edit_manifest(scan, lambda d: d.update(device="device.json"))
    return path


def test_device_arrays_leaving_the_folder(bench):
    """The scan's device.json names its LED arrays outside the scan ('../'): refused, never read."""
    dev = _scan_with_device_file(bench.scan)
    shutil.move(bench.scan / "device.npz", bench.tmp / "device.npz")
    edit_json(dev, lambda d: d["leds"].update(arrays="../device.npz"))
    bench.fails("device.json", "leds.arrays", "inside the device file's folder")


def test_device_flat_field_absolute(bench):
    dev = _scan_with_device_file(bench.scan)
    edit_json(dev, lambda d: d["radiometry"].update(flat_field="/etc/passwd"))
    bench.fails("device.json", "radiometry.flat_field", "inside the device file's folder")


def test_device_file_with_own_arrays_still_reconstructs(bench):
    """Control for the two cases above: the same device.json with its arrays beside it works."""
    _scan_with_device_file(bench.scan)
    fresh = bench.tmp / "fresh"
    code, _, err = bench.reconstruct(out=fresh)
    assert code == 0, err


# ---------------------------------------------------------------------------- patterns and device identity
def test_patterns_option_with_another_file(bench, prod_model):
    """``--patterns`` names a valid patterns file with other content than the scan's."""
    from svbrdf_tool.patterns import load_patterns

    other = load_patterns(prod_model / "patterns.npy").copy()
    other[0, :5] = 1.0 - other[0, :5]
    save_patterns(bench.tmp / "other.npy", other)
    bench.fails("other.npy", "not captured with these patterns", extra=["--patterns", bench.tmp / "other.npy"])


def test_patterns_option_not_a_patterns_file(bench):
    (bench.tmp / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    bench.fails("junk.npy", "not a .npy", extra=["--patterns", bench.tmp / "junk.npy"])


def test_scan_patterns_differ_from_the_model(bench, prod_model, monkeypatch):
    """A consistent scan captured with other patterns than the model was trained with (refused from the headers)."""
    _no_pixels(monkeypatch)
    from svbrdf_tool.patterns import load_patterns

    other = load_patterns(prod_model / "patterns.npy").copy()
    other[1, :7] = 1.0 - other[1, :7]
    sha = save_patterns(bench.scan / "patterns.npy", other)
    edit_manifest(bench.scan, lambda d: d["patterns"].update(sha256=sha))
    bench.fails("patterns sha256", "trained with")


def _no_pixels(monkeypatch):
    """Make reading pixels (``capture.ingest``) fail the test: a refusal must come from the headers."""
    import svbrdf_tool.capture as capture

    def ingest(*a, **k):
        raise AssertionError("pixels were read before the refusal")

    monkeypatch.setattr(capture, "ingest", ingest)


def test_device_fingerprint_differs_from_the_model(bench, monkeypatch):
    """The scan's device (sample region 180 mm instead of 200 mm, recorded fingerprint updated) is not the
    model's device: the lighting fingerprint differs too.  Refused from the headers, before any pixel is read.
    """
    from svbrdf_tool.device import load_device

    dev = _scan_with_device_file(bench.scan)
    edit_json(dev, lambda d: d["sample"].update(size_mm=[180.0, 180.0]))
    fp = load_device(dev).fingerprint
    edit_manifest(bench.scan, lambda d: d.update(device_fingerprint=fp))
    _no_pixels(monkeypatch)
    bench.fails("device fingerprint", "differs from the fingerprint", "of model")


# ---------------------------------------------------------------------------- model packages
def _update_card_sha(model):
    from svbrdf_tool.inference.package import file_sha256

    edit_json(model / "card.json", lambda d: d["onnx"].update(sha256=file_sha256(model / "model.onnx")))


def test_onnx_file_not_a_model(bench, model_copy):
    (model_copy / "model.onnx").write_bytes(os.urandom(4096))
    _update_card_sha(model_copy)  # so the file reaches ONNX Runtime
    bench.fails("model.onnx", "not a loadable ONNX model", model=model_copy)


def test_onnx_file_replaced(bench, model_copy):
    (model_copy / "model.onnx").write_bytes(b"\x08\x07")
    bench.fails("model.onnx", "sha256 differs from card.json", model=model_copy)


def _write_graph(path, inputs, outputs):
    """A small valid ONNX graph: each output a Constant-free function of the first input."""
    import onnx
    from onnx import TensorProto, helper

    nodes, outs = [], []
    first = inputs[0][0]
    for name, elem, dims in outputs:
        if elem == TensorProto.INT64:
            nodes.append(helper.make_node("ArgMax", [first], [name], axis=1, keepdims=0))
        elif len(dims) == 1:
            nodes.append(helper.make_node("ReduceMax", [first], [name], keepdims=0, axes=[1]))
        else:
            nodes.append(helper.make_node("Identity", [first], [name]))
        outs.append(helper.make_tensor_value_info(name, elem, dims))
    ins = [helper.make_tensor_value_info(n, e, d) for n, e, d in inputs]
    model = helper.make_model(helper.make_graph(nodes, "wrong", ins, outs), opset_imports=[helper.make_opsetid("", 13)])
    onnx.save(model, path)


def test_onnx_with_wrong_input_name(bench, model_copy):
    pytest.importorskip("onnx")
    from onnx import TensorProto

    F, I = TensorProto.FLOAT, TensorProto.INT64
    _write_graph(model_copy / "model.onnx", [("x", F, ["N", 8])],
                 [("diffuse", F, ["N", 8]), ("specular", F, ["N", 8]), ("expert", I, ["N"]), ("gate", F, ["N"])])
    _update_card_sha(model_copy)
    bench.fails("model.onnx", "no input 'measurements'", model=model_copy)


def test_onnx_with_wrong_input_width(bench, model_copy):
    pytest.importorskip("onnx")
    from onnx import TensorProto

    F, I = TensorProto.FLOAT, TensorProto.INT64
    _write_graph(model_copy / "model.onnx", [("measurements", F, ["N", 5])],
                 [("diffuse", F, ["N", 5]), ("specular", F, ["N", 5]), ("expert", I, ["N"]), ("gate", F, ["N"])])
    _update_card_sha(model_copy)
    bench.fails("model.onnx", "graph input 'measurements'", "[N, 8]", model=model_copy)


def _refused_without_allocating(bench, *fragments, **kw):
    tracemalloc.start()
    try:
        bench.fails(*fragments, **kw)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < ALLOC_LIMIT_BYTES, f"peak allocation {peak / 2**20:.0f} MiB while refusing"


def test_model_card_with_huge_group_count(bench, model_copy):
    """card.json claims 10^12 diffuse groups: (N, G) float32 would be terabytes; refused from the graph's shape."""
    edit_json(model_copy / "card.json", lambda d: d.update(n_groups=10**12))
    _refused_without_allocating(bench, "model.onnx", "graph output 'diffuse'", model=model_copy)


def test_model_card_with_huge_expert_count(bench, model_copy):
    edit_json(model_copy / "card.json", lambda d: d.update(n_experts=65536))
    _refused_without_allocating(bench, "model.onnx", "n_experts", "disagrees with card.json", model=model_copy)


def test_model_card_with_huge_led_count(bench, model_copy):
    edit_json(model_copy / "card.json", lambda d: d.update(n_leds=10**9))
    _refused_without_allocating(bench, "card.json", "n_leds", model=model_copy)


def test_model_card_malformed(bench, model_copy):
    (model_copy / "card.json").write_text('{"format": "svbrdf-tool/model", ')
    bench.fails("card.json", "malformed JSON", model=model_copy)


def test_model_folder_missing(bench):
    bench.fails("no-model", "not found", model=bench.tmp / "no-model")


# ---------------------------------------------------------------------------- device files with huge sizes
def test_device_with_huge_camera(bench):
    """A device.json claiming a 32768 x 32768 camera (the schema's maximum): refused from the frame headers."""
    from svbrdf_tool.device import load_device

    dev = _scan_with_device_file(bench.scan)
    edit_json(dev, lambda d: d["camera"].update(width=32768, height=32768))
    edit_manifest(bench.scan, lambda d: d.update(device_fingerprint=load_device(dev).fingerprint))
    _refused_without_allocating(bench, "32768")


def test_device_with_huge_led_count(bench):
    dev = _scan_with_device_file(bench.scan)
    edit_json(dev, lambda d: d["leds"].update(count=10**8))
    _refused_without_allocating(bench, "device.json", "leds.count")


def test_device_arrays_with_huge_header(bench):
    """device.npz whose positions_mm header claims 10^9 LEDs (24 GB) in a few hundred bytes: refused from the header."""
    dev = _scan_with_device_file(bench.scan)
    edit_json(dev, lambda d: d["leds"].pop("count"))
    header = {"descr": "<f8", "fortran_order": False, "shape": (10**9, 3)}
    with zipfile.ZipFile(bench.scan / "device.npz", "w") as z:
        with z.open("positions_mm.npy", "w") as f:
            np.lib.format.write_array_header_1_0(f, header)
            f.write(bytes(64))
    _refused_without_allocating(bench, "device.npz", "leds.positions_mm", "(1000000000, 3)")


def test_device_arrays_truncated(bench):
    dev = _scan_with_device_file(bench.scan)
    data = (bench.scan / "device.npz").read_bytes()
    (bench.scan / "device.npz").write_bytes(data[: len(data) // 3])
    bench.fails("device.npz")


# ---------------------------------------------------------------------------- output folders
def test_output_below_a_regular_file(bench):
    (bench.tmp / "afile").write_text("x")
    bench.fails("afile", "cannot create folder", out=bench.tmp / "afile" / "out")


def test_output_is_a_regular_file(bench):
    (bench.tmp / "result").write_text("keep me")
    bench.fails("result", "refusing to overwrite", out=bench.tmp / "result")
    assert (bench.tmp / "result").read_text() == "keep me"


def test_output_is_a_folder_that_is_not_ours(bench):
    (bench.tmp / "photos").mkdir()
    (bench.tmp / "photos" / "holiday.jpg").write_bytes(b"\xff\xd8 precious")
    bench.fails("photos", "not an earlier svbrdf-tool output", out=bench.tmp / "photos")
    assert (bench.tmp / "photos" / "holiday.jpg").read_bytes() == b"\xff\xd8 precious"


@pytest.mark.slow
def test_disk_full_at_the_final_rename(bench, monkeypatch):
    def rename(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(src))

    monkeypatch.setattr(os, "rename", rename)
    bench.fails("out", "no space left on device")


def test_swap_failing_half_way_restores_the_earlier_output(bench, monkeypatch):
    """The earlier output is moved aside, then the new one cannot be moved in: the earlier one is put back."""
    real = os.rename
    calls = []

    def rename(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:  # tmp -> target
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(src))
        return real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    bench.fails("cannot write output")
    assert len(calls) == 3  # aside, (failed) in, back


def test_disk_full_while_writing_maps(bench, monkeypatch):
    """The 3rd image written raises ENOSPC (as OpenImageIO's write would on a full disk)."""
    import svbrdf_tool.io.images as images

    real = images._write
    count = []

    def write(path, *a, **k):
        count.append(path)
        if len(count) == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(images, "_write", write)
    bench.fails("no space left on device")


def _tmpfs(path: Path, size: str, readonly: bool = False) -> bool:
    """Mount a small tmpfs at ``path`` (needs root and CAP_SYS_ADMIN); False where not permitted."""
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if readonly else "")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    if shutil.which("mount") is None or not _tmpfs(mnt, "1m"):
        pytest.skip("cannot mount a tmpfs here (needs root with CAP_SYS_ADMIN)")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=True)


def test_real_disk_full(bench, small_disk, reference_out):
    """A 1 MiB filesystem holding an earlier output, then filled up to the last ~40 kB: the second run cannot write."""
    earlier = small_disk / "out"
    code, _, err = bench.reconstruct("--no-materials", out=earlier)
    assert code == 0, err
    before = tree_digest(earlier)
    (small_disk / "filler").write_bytes(bytes(max(0, _free(small_disk) - 40_000)))  # leave ~40 kB
    code, _, err = bench.reconstruct("--no-materials", out=earlier)
    assert_one_line(code, err, "no space left on device")
    assert tree_digest(earlier) == before
    assert leftovers(small_disk) == []


def _free(path) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def test_read_only_filesystem(bench, tmp_path):
    mnt = tmp_path / "ro"
    if shutil.which("mount") is None or not _tmpfs(mnt, "64k", readonly=True):
        pytest.skip("cannot mount a tmpfs here (needs root with CAP_SYS_ADMIN)")
    try:
        bench.fails("ro", "Read-only file system", out=mnt / "out")
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


# ---------------------------------------------------------------------------- Ctrl-C
def _interrupt(scan, model, out, workers):
    """Ctrl-C ``reconstruct`` at resolution 128 (about 10 s of work here) 1.5 s after its temp folder appears."""
    return interrupt_while_writing(["reconstruct", scan, "-o", out, "--model", model, "--resolution", 128,
                                    "--workers", workers, "-q"], watch=Path(out).parent, delay_s=1.5)


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_with_an_earlier_output(scan_copy, prod_model, earlier_out, workers):
    before = tree_digest(earlier_out)
    code, err = _interrupt(scan_copy, prod_model, earlier_out, workers)
    assert code == 130, err
    assert_one_line(code, err, prefix="interrupted")
    assert tree_digest(earlier_out) == before
    assert leftovers(earlier_out.parent) == []


@pytest.mark.slow
def test_ctrl_c_fresh_output(scan_copy, prod_model, tmp_path):
    out = tmp_path / "fresh"
    code, err = _interrupt(scan_copy, prod_model, out, 1)
    assert code == 130, err
    assert_one_line(code, err, prefix="interrupted")
    assert not out.exists()
    assert leftovers(tmp_path) == []
