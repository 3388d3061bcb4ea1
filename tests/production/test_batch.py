"""``svbrdf-tool batch`` and ``svbrdf_tool.batch.batch`` (docs/production.md).

Many copies of the good scan, one broken; one output folder each; resumable
(finished scans skipped, interrupted or incomplete ones redone); a failing scan
isolated and reported; the summary table on stdout and batch-summary.json;
exit status 1 when any scan failed; ``--jobs 2``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from svbrdf_tool.batch import SUMMARY_FILE, batch, is_complete, output_names, summary_table

from ._util import (FAULT_RES, assert_one_line, frame_path, interrupt_while_writing, leftovers, maps_digest,
                    run_cli, tree_digest)


@pytest.fixture
def scans(tmp_path, prod_scan):
    """scans/alpha, scans/beta (good) and scans/gamma (one frame cut in half)."""
    root = tmp_path / "scans"
    for name in ("alpha", "beta", "gamma"):
        shutil.copytree(prod_scan, root / name)
    bad = frame_path(root / "gamma", 3, 1)
    bad.write_bytes(bad.read_bytes()[:2000])
    return [root / "alpha", root / "beta", root / "gamma"]


def _batch(capfd, model, out_root, *scans, extra=()):
    return run_cli(capfd, "batch", *scans, "-o", out_root, "--model", model, "--resolution", FAULT_RES,
                   "--workers", 1, "-q", *extra)


def _summary(out_root) -> dict:
    return json.loads((Path(out_root) / SUMMARY_FILE).read_text())


@pytest.mark.slow
def test_one_failing_scan_is_isolated_and_reported(capfd, scans, prod_model, tmp_path):
    out_root = tmp_path / "out"
    code, out, err = _batch(capfd, prod_model, out_root, *scans)
    assert code == 1, (out, err)
    assert "Traceback" not in err
    # the table on stdout: one row per scan, then the counts
    assert out.strip().splitlines()[-1] == "2 done, 0 skipped, 1 failed"
    rows = {line.split()[0]: line.split()[1] for line in out.strip().splitlines()[2:-1]}
    assert rows == {"alpha": "done", "beta": "done", "gamma": "failed"}
    # progress log on stderr: one line per scan; the failure names the file and the problem
    log = err.strip().splitlines()
    assert len(log) == 3
    (failed_line,) = [line for line in log if line.startswith("failed")]
    assert "gamma" in failed_line and frame_path(scans[2], 3, 1).name in failed_line and "cannot read pixels" in failed_line
    summary = _summary(out_root)
    assert summary["counts"] == {"done": 2, "skipped": 0, "failed": 1}
    by_scan = {Path(it["scan"]).name: it for it in summary["items"]}
    assert by_scan["gamma"]["status"] == "failed" and "\n" not in by_scan["gamma"]["error"]
    assert is_complete(out_root / "alpha") and is_complete(out_root / "beta")
    assert not (out_root / "gamma").exists()
    assert leftovers(out_root) == []


@pytest.mark.slow
def test_resume_skips_finished_and_redoes_interrupted(capfd, scans, prod_model, tmp_path):
    out_root = tmp_path / "out"
    scans = scans + [scans[0].parent / "delta"]
    shutil.copytree(scans[0], scans[3])
    code, _, _ = _batch(capfd, prod_model, out_root, *scans)
    assert code == 1
    alpha = tree_digest(out_root / "alpha")
    alpha_mtime = (out_root / "alpha" / "report.json").stat().st_mtime_ns
    # beta: interrupted before its rename (temp folder left, nothing in place)
    shutil.rmtree(out_root / "beta")
    tmp = out_root / ".beta.tmp-dead0001"
    (tmp / "maps").mkdir(parents=True)
    (tmp / "maps" / "normal.exr").write_bytes(b"half")
    # delta: an incomplete folder of ours (its report.json cut short)
    report = out_root / "delta" / "report.json"
    report.write_text(report.read_text()[:100])

    code, out, err = _batch(capfd, prod_model, out_root, *scans)
    assert code == 1, (out, err)
    assert out.strip().splitlines()[-1] == "2 done, 1 skipped, 1 failed"
    items = {Path(it["scan"]).name: it["status"] for it in _summary(out_root)["items"]}
    assert items == {"alpha": "skipped", "beta": "done", "gamma": "failed", "delta": "done"}
    assert tree_digest(out_root / "alpha") == alpha
    assert (out_root / "alpha" / "report.json").stat().st_mtime_ns == alpha_mtime
    assert is_complete(out_root / "beta") and is_complete(out_root / "delta")
    assert maps_digest(out_root / "beta") == maps_digest(out_root / "alpha")  # redone from scratch, same result
    assert leftovers(out_root) == []


@pytest.mark.slow
def test_output_listing_a_missing_file_is_redone(capfd, scans, prod_model, tmp_path):
    out_root = tmp_path / "out"
    assert _batch(capfd, prod_model, out_root, scans[0])[0] == 0
    (out_root / "alpha" / "maps" / "normal.exr").unlink()
    assert not is_complete(out_root / "alpha")
    code, out, _ = _batch(capfd, prod_model, out_root, scans[0])
    assert code == 0 and out.strip().splitlines()[-1] == "1 done, 0 skipped, 0 failed"
    assert is_complete(out_root / "alpha")


@pytest.mark.slow
def test_all_finished_exits_zero(capfd, scans, prod_model, tmp_path):
    out_root = tmp_path / "out"
    assert _batch(capfd, prod_model, out_root, *scans[:2])[0] == 0
    code, out, _ = _batch(capfd, prod_model, out_root, *scans[:2])
    assert code == 0 and out.strip().splitlines()[-1] == "0 done, 2 skipped, 0 failed"


def test_a_folder_that_is_not_ours_is_never_deleted(capfd, scans, prod_model, tmp_path):
    out_root = tmp_path / "out"
    (out_root / "alpha").mkdir(parents=True)
    (out_root / "alpha" / "notes.txt").write_text("mine")
    code, out, err = _batch(capfd, prod_model, out_root, *scans[:2])
    assert code == 1
    assert (out_root / "alpha" / "notes.txt").read_text() == "mine"
    item = {Path(it["scan"]).name: it for it in _summary(out_root)["items"]}["alpha"]
    assert item["status"] == "failed" and "not an earlier svbrdf-tool output" in item["error"]
    assert is_complete(out_root / "beta")


def test_output_root_equal_to_the_scans_folder_leaves_the_scans_intact(capfd, scans, prod_model):
    """``batch scans/* -o scans``: every output path is a scan folder; the batch is refused, nothing is touched."""
    before = tree_digest(scans[0].parent)
    code, out, err = _batch(capfd, prod_model, scans[0].parent, *scans[:2])
    assert_one_line(code, err, scans[0], "is the scan folder")
    assert code == 2 and out == ""
    assert tree_digest(scans[0].parent) == before  # no batch-summary.json either


@pytest.mark.slow
def test_jobs_2(capfd, scans, prod_model, tmp_path):
    """Two scans in two processes: both done, maps byte-identical to one scan reconstructed alone."""
    out_root = tmp_path / "out"
    code, out, err = _batch(capfd, prod_model, out_root, *scans[:2], extra=["--jobs", 2])
    assert code == 0, (out, err)
    assert out.strip().splitlines()[-1] == "2 done, 0 skipped, 0 failed"
    alone = tmp_path / "alone"
    assert _batch(capfd, prod_model, alone, scans[0])[0] == 0
    assert maps_digest(out_root / "alpha") == maps_digest(out_root / "beta") == maps_digest(alone / "alpha")


def test_json_summary_on_stdout(capfd, scans, prod_model, tmp_path):
    code, out, _ = _batch(capfd, prod_model, tmp_path / "out", scans[0], scans[2], extra=["--json"])
    assert code == 1
    items = json.loads(out)
    assert [it["status"] for it in items] == ["done", "failed"]


@pytest.mark.slow
def test_library_api(scans, prod_model, tmp_path):
    lines = []
    items = batch(scans, tmp_path / "out", model=prod_model, resolution=FAULT_RES, workers=1, progress=False,
                  log=lines.append)
    assert [it.status for it in items] == ["done", "done", "failed"]
    assert len(lines) == 3
    table = summary_table(items)
    assert table.splitlines()[-1] == "2 done, 0 skipped, 1 failed"
    assert "gamma" in table and "cannot read pixels" in table


def test_repeated_scan_names_get_suffixes(tmp_path):
    assert output_names([tmp_path / "a" / "s", tmp_path / "b" / "s", tmp_path / "t", tmp_path / "c" / "s"]) == \
        ["s", "s-2", "t", "s-3"]


def test_no_scans_is_one_line(capfd, tmp_path, prod_model):
    code, _, err = run_cli(capfd, "batch", tmp_path / "missing", "-o", tmp_path / "out", "--model", prod_model, "-q")
    assert code == 1 and "not found" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "text",
    ["", "[1, 2]", '"report"', "{", '{"format": "svbrdf-tool/report"}',
     '{"format": "svbrdf-tool/report", "outputs": "maps"}',
     '{"format": "svbrdf-tool/report", "outputs": [5, "report.json"]}',
     '{"format": "svbrdf-tool/report", "outputs": ["../../etc/hostname", "report.json"]}',
     '{"format": "svbrdf-tool/report", "outputs": ["maps/gone.exr", "report.json"]}',
     '{"format": "other", "outputs": ["report.json"]}'],
)
def test_is_complete_never_raises(tmp_path, text):
    d = tmp_path / "o"
    d.mkdir()
    (d / "report.json").write_text(text)
    assert is_complete(d) is False


def test_is_complete_on_a_real_output(reference_out):
    assert is_complete(reference_out)


@pytest.mark.slow
def test_ctrl_c_with_jobs_2_then_resume(capfd, scans, prod_model, tmp_path):
    """Ctrl-C while two worker processes reconstruct: exit 130, one line, no temp folder, no scan started after it;
    the next run finishes the batch."""
    out_root = tmp_path / "out"
    good = [scans[0], scans[1], scans[0].parent / "delta"]
    shutil.copytree(scans[0], good[2])
    code, err = interrupt_while_writing(["batch", *good, "-o", out_root, "--model", prod_model, "--resolution", 128,
                                         "--jobs", 2, "-q"], watch=out_root, delay_s=1.5)
    assert code == 130, err
    assert_one_line(code, err, prefix="interrupted")
    assert leftovers(out_root) == []
    assert not (out_root / "delta").exists(), "a scan was started after the interrupt"
    code, out, _ = _batch(capfd, prod_model, out_root, *good, extra=["--jobs", 2])
    assert code == 0 and out.strip().splitlines()[-1].endswith("0 failed")
    assert all(is_complete(out_root / s.name) for s in good)


@pytest.mark.slow
def test_batch_killed_outright_leaves_no_worker_and_no_temp_folder(scans, prod_model, tmp_path):
    """SIGKILL of the batch process alone (no Ctrl-C, no SIGTERM: it cannot stop its workers): each worker notices
    its parent is gone, removes its temp folder and ends, instead of reconstructing on as an orphan."""
    import signal

    out_root = tmp_path / "out"
    code, _ = interrupt_while_writing(["batch", scans[0], scans[1], "-o", out_root, "--model", prod_model,
                                       "--resolution", 128, "--jobs", 2, "-q"], watch=out_root, delay_s=1.0,
                                      timeout=120, temp_folders=2, kill=True)
    assert code == -signal.SIGKILL
    assert leftovers(out_root) == []
    assert not any((out_root / s.name).exists() for s in scans[:2])


def test_reconstruct_options_pass_through(capfd, scans, prod_model, tmp_path):
    """--no-materials, --threads, --patterns and --all-leds reach every scan's reconstruction."""
    out_root = tmp_path / "out"
    patterns = Path(prod_model) / "patterns.npy"
    code, out, err = _batch(capfd, prod_model, out_root, scans[0], extra=("--no-materials", "--threads", 1,
                                                                          "--patterns", patterns, "--all-leds"))
    assert code == 0, (out, err)
    report = json.loads((out_root / "alpha" / "report.json").read_text())
    assert report["config"]["threads"] == 1 and report["config"]["sparse"] is False
    assert "materials" not in report and not (out_root / "alpha" / "material.gltf").exists()
    wrong = tmp_path / "wrong.npy"
    import numpy as np

    np.save(wrong, np.zeros((2, 3), np.float32))
    code, out, err = _batch(capfd, prod_model, tmp_path / "out2", scans[0], extra=("--patterns", wrong))
    assert code == 1 and "wrong.npy" in err and "Traceback" not in err


def test_jobs_that_would_not_fit_in_memory_together_are_refused(capfd, scans, prod_model, tmp_path, monkeypatch):
    """Each job checks its own memory as if alone: the batch checks --jobs of them together, before any work."""
    import svbrdf_tool.batch as batch_module
    from svbrdf_tool.capture import load_scan
    from svbrdf_tool.reconstruct import memory_needed

    one = memory_needed(4096, load_scan(scans[0]).n_patterns, in_memory=False)  # a batch writes folders
    monkeypatch.setattr(batch_module, "physical_memory_bytes", lambda: int(2.5 * one))  # room for two, not three
    out_root = tmp_path / "out"
    code, _, err = run_cli(capfd, "batch", *scans, "-o", out_root, "--model", prod_model, "--resolution", 4096,
                           "--jobs", 3, "-q")
    assert_one_line(code, err, "--jobs 3 at 4096x4096", "fewer --jobs")
    assert not any(p.name not in (".", "..") for p in out_root.iterdir() if not p.name.startswith("."))
