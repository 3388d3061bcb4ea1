"""Resumed reconstructions (docs/production.md, "Resuming a reconstruction"): a run killed after some chunks goes
on from them with ``--resume`` and gives the same bytes as an uninterrupted run; the disk is checked first.

The killed runs are real subprocesses: SIGKILL (nothing can clean up: the out-of-memory killer, a power cut)
and Ctrl-C (SIGINT to the process group), each sent once the run's ``progress.npz`` says that
:data:`KILL_AFTER` chunks are stored.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ._util import assert_one_line, leftovers, maps_digest, run_cli, tree_digest

RES = 48
"""The mini scan's whole texture: 2,304 texels, nine chunks of :data:`CHUNK`."""
CHUNK = 256
KILL_AFTER = 2


def _args(scan, model, out, *extra):
    return ["reconstruct", scan, "-o", out, "--model", model, "--resolution", RES, "--chunk", CHUNK,
            "--workers", 1, "-q", *extra]


def _done(out: Path) -> int:
    """Chunks the run writing ``out`` has stored so far (0 while it has none)."""
    best = 0
    for tmp in out.parent.glob(f".{out.name}.tmp-*"):
        try:
            with np.load(tmp / "chunks" / "progress.npz") as z:
                best = max(best, int(z["done"]))
        except (OSError, KeyError, ValueError):
            pass
    return best


def _stop_after_chunks(args, out: Path, sig: int, timeout: float = 600) -> tuple[int, str]:
    """Run ``svbrdf-tool ARGS``; send ``sig`` to its process group once :data:`KILL_AFTER` chunks are stored."""
    code = "import sys; from svbrdf_tool.cli import main; main(sys.argv[1:])"
    proc = subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        t0 = time.monotonic()
        while _done(out) < KILL_AFTER:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() - t0 < timeout, "no chunk stored in time"
            time.sleep(0.005)
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, err


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, prod_scan, prod_model):
    """The same reconstruction (RES, CHUNK) run in one go: what a resumed run must equal."""
    from svbrdf_tool.reconstruct import reconstruct_to_folder

    out = tmp_path_factory.mktemp("resume-ref") / "whole"
    reconstruct_to_folder(prod_scan, out, model=prod_model, resolution=RES, chunk=CHUNK, workers=1, progress=False)
    return out


def _without_report(out: Path) -> dict:
    d = tree_digest(out)
    d.pop("report.json"), d.pop("report.html")
    return d


def _statistics(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())["statistics"]


@pytest.mark.slow
def test_a_run_killed_outright_resumes_to_the_same_bytes(capfd, prod_scan, prod_model, uninterrupted, tmp_path):
    out = tmp_path / "out"
    code, err = _stop_after_chunks(_args(prod_scan, prod_model, out), out, signal.SIGKILL)
    assert code == -signal.SIGKILL, err
    assert not out.exists()
    [tmp] = leftovers(tmp_path)  # killed outright: its temp folder stays, with the stored chunks
    assert (tmp_path / tmp / "chunks" / "progress.npz").is_file()

    code, stdout, err = run_cli(capfd, *_args(prod_scan, prod_model, out, "--resume"))
    assert code == 0, err
    report = json.loads((out / "report.json").read_text())
    taken = report["resumed"]["chunks_taken_over"]
    assert KILL_AFTER <= taken < report["resumed"]["chunks"] == 9, report["resumed"]
    assert f"resumed: {taken} of 9 chunks" in err
    assert _without_report(out) == _without_report(uninterrupted)  # maps, previews, viz, materials
    assert maps_digest(out) == maps_digest(uninterrupted)
    assert _statistics(out) == _statistics(uninterrupted)
    assert "chunks" not in {p.name for p in out.rglob("*")} and "chunks" not in " ".join(report["outputs"])
    assert leftovers(tmp_path) == [] and not (tmp_path / ".out.partial").exists()


@pytest.mark.slow
def test_ctrl_c_keeps_the_chunks_beside_the_output_and_resume_takes_them(capfd, prod_scan, prod_model, uninterrupted,
                                                                         tmp_path):
    out = tmp_path / "out"
    code, err = _stop_after_chunks(_args(prod_scan, prod_model, out), out, signal.SIGINT)
    assert code == 130, err
    assert_one_line(code, err, prefix="interrupted")
    assert not out.exists() and leftovers(tmp_path) == []  # no temp folder: the chunks moved to .out.partial
    partial = tmp_path / ".out.partial"
    with np.load(partial / "progress.npz") as z:
        stored = int(z["done"])
    assert stored >= KILL_AFTER

    code, _, err = run_cli(capfd, *_args(prod_scan, prod_model, out, "--resume"))
    assert code == 0, err
    assert json.loads((out / "report.json").read_text())["resumed"]["chunks_taken_over"] == stored
    assert maps_digest(out) == maps_digest(uninterrupted)
    assert _without_report(out) == _without_report(uninterrupted)
    assert not partial.exists() and leftovers(tmp_path) == []


def _fake_result(n: int, n_experts: int, n_leds: int, seed: int):
    from svbrdf_tool.chunks import STATUS_BITS, ChunkResult, SparseStats

    r = np.random.default_rng(seed)
    f = lambda *s: r.random(s, dtype=np.float32)
    return ChunkResult(normal=f(n, 3), tangent=f(n, 3), roughness=f(n, 2), rho_d=f(n, 3), rho_s=f(n, 3),
                       expert=r.integers(0, n_experts, n).astype(np.int32), gate=f(n), cost=f(n), residual=f(n, 2),
                       counts=r.integers(0, 9, n_experts), lum_sum=r.random((n_experts, n_leds)),
                       lum_counts=r.integers(0, 9, n_experts), status_counts=r.integers(0, 9, STATUS_BITS),
                       normals_clamped=int(r.integers(0, 3)), refined=0, sparse=SparseStats(5, 1, 2),
                       timings={"inference": 0.5, "fitting": 1.0})


def test_disk_store_takes_over_only_chunks_of_the_same_identity(tmp_path):
    from svbrdf_tool.chunkstore import DiskStore, MemoryStore

    ident = {"format": "svbrdf-tool/chunks", "measurements_sha256": "a" * 64, "settings": {"resolution": 32},
             "chunk": 256}
    results = [_fake_result(n, 4, 10, seed) for seed, n in enumerate((256, 256, 100))]
    whole = MemoryStore(612, 4, 10)
    for i, res in enumerate(results):
        whole.write(i, 256 * i, res)

    store, note = DiskStore.open(tmp_path / "c", ident, 612, 4, 10)
    assert note is None and store.done == 0 and not (tmp_path / "c").exists()  # nothing to keep before a chunk
    for i, res in enumerate(results[:2]):
        store.write(i, 256 * i, res)
    store.close()

    again, note = DiskStore.open(tmp_path / "c", ident, 612, 4, 10)
    assert note is None and again.done == again.resumed == 2
    again.write(2, 512, results[2])
    again.close()
    for name, a in whole.arrays.items():
        assert np.array_equal(again.read(name), a), name
    assert np.array_equal(again.totals.lum_sum, whole.totals.lum_sum)
    assert again.totals.sparse == whole.totals.sparse and again.totals.normals_clamped == whole.totals.normals_clamped
    with pytest.raises(ValueError, match="chunk 1 written after 3"):
        again.write(1, 256, results[1])

    other = dict(ident, settings={"resolution": 64})
    fresh, note = DiskStore.open(tmp_path / "c", other, 612, 4, 10)
    assert fresh.done == 0 and "resolution" in note and "\n" not in note and not (tmp_path / "c").exists()


def test_too_little_disk_is_refused_before_any_work(capfd, prod_scan, prod_model, tmp_path, monkeypatch):
    import svbrdf_tool.reconstruct as rec

    real = os.statvfs

    class Small:
        f_frsize = 4096
        f_bavail = 10  # 40 KiB free

    monkeypatch.setattr(rec.os, "statvfs", lambda p: Small() if Path(p).parent == tmp_path else real(p))
    monkeypatch.setattr(rec, "run", lambda *a, **k: pytest.fail("work started"))
    code, _, err = run_cli(capfd, "reconstruct", prod_scan, "-o", tmp_path / "out", "--model", prod_model,
                           "--resolution", 8192, "-q")
    line = assert_one_line(code, err, "8192x8192", "no space left on device", "needs up to 15.13", "GiB", "0.00 GiB free")
    assert str(tmp_path) in line
    assert not (tmp_path / "out").exists() and leftovers(tmp_path) == []
    assert round(rec.disk_needed(8192) / 2**30, 1) == 15.1


def test_too_little_memory_is_refused_before_any_pixel_is_read(capfd, prod_scan, prod_model, tmp_path, monkeypatch):
    """An 8192² run on a machine of 1 GiB: one line naming scan.json, before ingest (not a kill hours later)."""
    import svbrdf_tool.capture as capture
    import svbrdf_tool.reconstruct as rec

    monkeypatch.setattr(rec, "physical_memory_bytes", lambda: 1 << 30)
    monkeypatch.setattr(rec, "check_disk", lambda *a, **k: None)  # whatever this machine's disk holds
    monkeypatch.setattr(capture, "ingest", lambda *a, **k: pytest.fail("pixels were read"))
    code, _, err = run_cli(capfd, "reconstruct", prod_scan, "-o", tmp_path / "out", "--model", prod_model,
                           "--resolution", 8192, "-q")
    need = rec.memory_needed(8192, capture.load_scan(prod_scan).n_patterns, in_memory=False)  # into a folder
    line = assert_one_line(code, err, "scan.json", "8192x8192", f"about {need / 2**30:.1f} GiB of memory", "1.0 GiB",
                           "lower resolution")
    assert str(prod_scan) in line
    assert not (tmp_path / "out").exists() and leftovers(tmp_path) == []
    assert rec.memory_needed(1024, 12) < 3 << 30 < rec.memory_needed(4096, 12) < 8 << 30  # 2.2 and 5.9 GiB
    # the measurements in a file, the outputs written from the chunk store: 2.3 GiB at 8192² against 17.8 held in memory
    assert rec.memory_needed(8192, 12, in_memory=False) < 3 * 10**9 < 17 << 30 < rec.memory_needed(8192, 12)


def test_full_size_material_textures_count_in_the_memory_check(capfd, prod_scan, prod_model, tmp_path, monkeypatch):
    """--texture-size 8192 at 8192² holds the maps whole for the materials: refused where the default size fits."""
    import svbrdf_tool.capture as capture
    import svbrdf_tool.reconstruct as rec

    n = capture.load_scan(prod_scan).n_patterns
    default, full = rec.memory_needed(8192, n, in_memory=False), rec.memory_needed(8192, n, False, texture_size=8192)
    assert rec.memory_needed(8192, n, False, texture_size=0) <= default < full
    assert rec.memory_needed(8192, n, False, texture_size=None) == full  # None: the maps' own size
    monkeypatch.setattr(rec, "physical_memory_bytes", lambda: (default + full) // 2)
    monkeypatch.setattr(rec, "check_disk", lambda *a, **k: None)
    monkeypatch.setattr(capture, "ingest", lambda *a, **k: pytest.fail("pixels were read"))
    code, _, err = run_cli(capfd, "reconstruct", prod_scan, "-o", tmp_path / "out", "--model", prod_model,
                           "--resolution", 8192, "--texture-size", 8192, "-q")
    assert_one_line(code, err, "scan.json", f"about {full / 2**30:.1f} GiB of memory", "--texture-size")
    assert not (tmp_path / "out").exists() and leftovers(tmp_path) == []


def _two_stored_chunks(folder: Path) -> dict:
    from svbrdf_tool.chunkstore import DiskStore

    ident = {"format": "svbrdf-tool/chunks", "settings": {"resolution": 32}, "chunk": 256}
    store, _ = DiskStore.open(folder, ident, 612, 4, 10)
    for i in range(2):
        store.write(i, 256 * i, _fake_result(256, 4, 10, i))
    store.close()
    return ident


@pytest.mark.parametrize("damage", ["file lost", "file cut", "progress garbled", "progress empty"])
def test_an_incomplete_store_is_not_taken_over(tmp_path, damage):
    """Chunks counted as done whose data is missing would read back as zeros: the run starts over instead."""
    from svbrdf_tool.chunkstore import DiskStore

    folder = tmp_path / "c"
    ident = _two_stored_chunks(folder)
    if damage == "file lost":
        (folder / "normal.bin").unlink()
    elif damage == "file cut":
        with open(folder / "residual.bin", "r+b") as f:
            f.truncate(256 * 2 * 4 * 2 - 1)
    else:
        (folder / "progress.npz").write_bytes(b"" if damage == "progress empty" else b"PK\x03\x04 not a zip")
    store, note = DiskStore.open(folder, ident, 612, 4, 10)
    assert store.done == 0 and note is not None and "starting from the first chunk" in note and "\n" not in note
    assert not folder.exists()


def test_only_a_chunk_store_is_removed(tmp_path):
    from svbrdf_tool.chunkstore import remove_store
    from svbrdf_tool.errors import OutputError

    folder = tmp_path / "c"
    _two_stored_chunks(folder)
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not a chunk store"):
        remove_store(folder)
    assert (folder / "notes.txt").is_file() and (folder / "normal.bin").is_file()
    (folder / "notes.txt").unlink()
    remove_store(folder)
    assert not folder.exists()
    remove_store(folder)  # nothing there: nothing to do


def test_run_refuses_a_store_folder_holding_other_files(prod_scan, prod_model):
    """``run(store_dir=...)`` of the library given a scan folder by mistake: refused, the scan untouched."""
    from svbrdf_tool.errors import OutputError
    from svbrdf_tool.reconstruct import run

    before = tree_digest(prod_scan)
    with pytest.raises(OutputError, match="not a chunk store"):
        run(prod_scan, prod_model, store_dir=prod_scan, resolution=16, workers=1, progress=False)
    assert tree_digest(prod_scan) == before


def test_bad_input_on_a_resumed_run_keeps_the_earlier_runs_chunks(capfd, prod_scan, tmp_path):
    """--resume with a typo in --model: one line, and the kept chunks of the earlier run are still there."""
    out = tmp_path / "out"
    partial = tmp_path / ".out.partial"
    _two_stored_chunks(partial)
    before = tree_digest(partial)
    code, _, err = run_cli(capfd, *_args(prod_scan, tmp_path / "no-such-model", out, "--resume"))
    assert_one_line(code, err, "no-such-model")
    assert tree_digest(partial) == before
    assert not out.exists() and leftovers(tmp_path) == []


def test_every_setting_the_maps_depend_on_is_in_the_run_identity():
    """A resumed run takes chunks over only when nothing the maps depend on differs: each such setting must be in
    the identity (workers, threads and pipelining are not: the maps do not depend on them, test_determinism.py)."""
    from dataclasses import fields, replace

    from svbrdf_tool.fitting import FitConfig
    from svbrdf_tool.reconstruct import ReconstructConfig

    base = ReconstructConfig()
    changed = {"resolution": 512, "chunk": 4096, "sparse": not base.sparse, "refine": not base.refine,
               "fit": FitConfig.accurate()}
    names = {f.name for f in fields(ReconstructConfig)}
    assert set(changed) | {"workers", "threads", "pipelined"} == names, "a new setting: say whether the maps depend on it"
    for name, value in changed.items():
        assert replace(base, **{name: value}).map_settings() != base.map_settings(), name
    for name in ("workers", "threads", "pipelined"):
        other = {"workers": 7, "threads": 5, "pipelined": not base.pipelined}[name]
        assert replace(base, **{name: other}).map_settings() == base.map_settings(), name


def test_the_run_identity_names_the_inputs():
    from svbrdf_tool.chunkstore import run_identity

    args = dict(measurements_sha256="m", model_sha256="a", device_fingerprint="d", patterns_sha256="p",
                settings={"resolution": 64}, n_valid=10, chunk=256, runtime="onnxruntime x")
    ident = run_identity(**args)
    for key, other in (("measurements_sha256", "m2"), ("model_sha256", "b"), ("device_fingerprint", "e"),
                       ("patterns_sha256", "q"), ("n_valid", 11), ("chunk", 512), ("runtime", "onnxruntime y")):
        assert run_identity(**dict(args, **{key: other})) != ident, key


@pytest.mark.slow
def test_a_folder_run_keeps_its_measurements_in_a_file_of_its_temp_folder(prod_scan, prod_model, uninterrupted,
                                                                           tmp_path, monkeypatch):
    """reconstruct_to_folder ingests into a file inside the output's temp folder (its memory does not grow with
    the measurements), reads it chunk by chunk, removes it before the outputs are written; the maps are the same
    bytes as a run whose measurements are in memory."""
    import svbrdf_tool.capture as capture
    import svbrdf_tool.reconstruct as rec
    from svbrdf_tool.capture.ingest import MeasurementFile
    from svbrdf_tool.svbrdf import SVBRDF

    seen = {}
    real_ingest, real_save = capture.ingest, rec.ReconstructedSVBRDF.save

    def ingest(*a, **k):
        m = real_ingest(*a, **k)
        if k.get("out") is not None:
            seen["out"] = Path(k["out"])
            seen["file"] = isinstance(m.rgb, MeasurementFile) and seen["out"].is_file()
        else:
            seen["in memory"] = isinstance(m.rgb, np.ndarray)
        return m

    def save(self, directory, *a, **k):
        seen["gone before writing"] = not seen["out"].exists()
        return real_save(self, directory, *a, **k)

    monkeypatch.setattr(capture, "ingest", ingest)
    monkeypatch.setattr(rec.ReconstructedSVBRDF, "save", save)
    out = tmp_path / "out"
    rec.reconstruct_to_folder(prod_scan, out, model=prod_model, resolution=RES, chunk=CHUNK, workers=1, progress=False)
    assert seen["out"].name == rec.MEASUREMENTS_FILE and seen["out"].parent.name.startswith(".out.tmp-")
    assert seen["file"] and seen["gone before writing"]
    assert not (out / rec.MEASUREMENTS_FILE).exists() and leftovers(tmp_path) == []
    assert _without_report(out) == _without_report(uninterrupted)
    in_memory = rec.reconstruct(prod_scan, model=prod_model, resolution=RES, chunk=CHUNK, workers=1, progress=False)
    assert seen["in memory"] and np.array_equal(in_memory.normal, SVBRDF.load(out).normal)


def test_the_disk_check_counts_the_measurements_file_where_it_is_the_larger():
    import svbrdf_tool.reconstruct as rec

    assert rec.disk_needed(1024, n_patterns=12) == rec.disk_needed(1024)  # 144 bytes per texel < the outputs' 166
    extra = rec.disk_needed(1024, n_patterns=64) - rec.disk_needed(1024)
    assert extra == 1024 ** 2 * (12 * 64 - rec.OUTPUT_BYTES_PER_TEXEL)


def test_the_run_identity_hashes_measurements_in_a_file_as_in_memory(tmp_path):
    """The resume identity's digest reads a MeasurementFile by rows: the same digest as the array, and one
    changed value changes it (a file is never silently converted whole, nor hashed as empty)."""
    from svbrdf_tool.capture.ingest import MeasurementFile
    from svbrdf_tool.chunkstore import measurements_digest

    rng = np.random.default_rng(1)
    a = rng.random((1000, 5, 3), dtype=np.float32)
    mask = rng.random(1000) > 0.3
    f = MeasurementFile(tmp_path / "m.f32", 1000, 5, create=True)
    for k in range(5):
        f.write_column(k, 0, a[:, k])
    assert measurements_digest(f, mask) == measurements_digest(a, mask)
    f.write_column(4, 999, a[999:, 4] + 1)
    assert measurements_digest(f, mask) != measurements_digest(a, mask)
    with pytest.raises(TypeError, match="read by rows"):
        np.asarray(f)
    f.remove()
