"""Batch reconstruction of many scans: resumable, failure-isolated, with a summary.

Each scan ``SCAN`` gets ``OUT_ROOT/<name of SCAN>`` (a suffix ``-2``, ``-3`` ...
where names repeat).  A scan whose output folder holds a complete
``report.json`` (every file it lists exists) is skipped; an interrupted one left
no folder in place (outputs are written atomically) and resumes from the chunks its
run completed (``reconstruct --resume``: kept in ``.NAME.partial``, or in the hidden
temp folder ``.NAME.tmp-*`` of a run killed outright, whose other files are removed);
one whose folder holds an incomplete or unreadable ``report.json`` is redone.  A folder at the
output path that is not an svbrdf-tool output is never deleted: that scan
fails with a one-line error.  An output folder that is, contains or lies inside
any scan, the model or the patterns file of the batch refuses the whole batch
before anything is written (:mod:`svbrdf_tool.safety`).
One failing scan is recorded with its one-line error and the others go on.
The summary is printed as a table and written to ``OUT_ROOT/batch-summary.json`` and
``OUT_ROOT/batch-summary.html``.
"""

from __future__ import annotations

import json
import os
import signal
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

from ._pools import RecordingSpawnContext, sigint_blocked, worker_signals
from .capture import load_scan
from .capture.ingest import physical_memory_bytes
from .errors import InputError, SvbrdfError
from .outdir import salvage_temp_folders
from .outputs.report_html import write_batch_summary_html
from .outputs.textures import DEFAULT_TEXTURE_SIZE
from .reconstruct import CHUNKS_DIR, counted_texture_size, memory_needed, reconstruct_to_folder, reconstruction_inputs
from .safety import check_output
from .schema import read_json

SUMMARY_FILE = "batch-summary.json"


@dataclass
class BatchItem:
    """Outcome of one scan: ``status`` is ``done``, ``skipped`` or ``failed``."""

    scan: str
    out: str
    status: str
    seconds: float = 0.0
    error: str | None = None


def is_complete(out_dir: Path) -> bool:
    """True when ``out_dir/report.json`` parses and every output it lists is a file inside ``out_dir``."""
    out_dir = Path(out_dir)
    try:
        doc = read_json(out_dir / "report.json")
    except InputError:  # missing, cut short, too deep, ...: redone
        return False
    if not isinstance(doc, dict) or doc.get("format") != "svbrdf-tool/report":
        return False
    outputs = doc.get("outputs")
    if not isinstance(outputs, list) or "report.json" not in outputs:
        return False
    root = os.path.realpath(out_dir)
    for rel in outputs:
        if not isinstance(rel, str) or not rel or "\x00" in rel:
            return False
        real = os.path.realpath(os.path.join(root, rel))
        if os.path.commonpath([root, real]) != root or not os.path.isfile(real):
            return False
    return True


def output_names(scans) -> list[str]:
    """Output folder names: each scan folder's name, made unique with -2, -3, ..."""
    seen: dict[str, int] = {}
    names = []
    for s in scans:
        base = Path(s).resolve().name or "scan"
        k = seen.get(base, 0) + 1
        seen[base] = k
        names.append(base if k == 1 else f"{base}-{k}")
    return names


def _clean_leftovers(out_root: Path) -> None:
    """Temp folders a killed batch left: their completed chunks are kept for the scan's resumed run
    (``.NAME.partial``), the rest is removed; a folder a live run holds is left alone (:mod:`svbrdf_tool.outdir`)."""
    salvage_temp_folders(out_root, CHUNKS_DIR)


_IN_WORKER = False


def _exit_on_sigterm(signum, frame):
    raise SystemExit(128 + signum)  # unwinds: atomic output folders remove their temp folders


def _worker_init() -> None:
    """Batch worker processes leave Ctrl-C to the parent, which stops them with SIGTERM."""
    global _IN_WORKER
    _IN_WORKER = True
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    # a parent killed outright stops this worker as a stopping batch does: SIGTERM, temp folder removed
    worker_signals(lambda: os.kill(os.getpid(), signal.SIGTERM))


def _stop_workers(pool: ProcessPoolExecutor, processes: list) -> None:
    """SIGTERM every worker (``processes``, as :class:`~svbrdf_tool._pools.RecordingSpawnContext` recorded them),
    cancel what has not started, and wait until they have cleaned up."""
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        proc.join(timeout=30)


def _run_one(scan: str, out: str, kwargs: dict) -> BatchItem:
    try:
        return _reconstruct_one(scan, out, kwargs)
    except SystemExit as e:
        if _IN_WORKER:  # SIGTERM from a stopping batch, temp folder removed: end this worker, take no next scan
            os._exit(e.code if isinstance(e.code, int) else 1)
        raise


def _reconstruct_one(scan: str, out: str, kwargs: dict) -> BatchItem:
    t0 = time.perf_counter()
    try:
        reconstruct_to_folder(scan, out, overwrite=False, resume=True, **kwargs)
    except SvbrdfError as e:
        return BatchItem(scan, out, "failed", round(time.perf_counter() - t0, 3), str(e))
    except MemoryError:
        return BatchItem(scan, out, "failed", round(time.perf_counter() - t0, 3), "out of memory")
    except Exception as e:  # isolate internal errors of one scan too
        return BatchItem(scan, out, "failed", round(time.perf_counter() - t0, 3), f"internal error: {type(e).__name__}: {e}")
    return BatchItem(scan, out, "done", round(time.perf_counter() - t0, 3))


def batch(
    scans,
    out_root,
    model=None,
    jobs: int = 1,
    executor: str = "local",
    address: str | None = None,
    progress: bool = True,
    log=print,
    **reconstruct_kwargs,
) -> list[BatchItem]:
    """Reconstruct every scan of ``scans`` into ``out_root``; returns one :class:`BatchItem` per scan.

    Parameters
    ----------
    jobs : int
        Scans reconstructed at once by the local executor (processes; each then
        fits with one worker unless ``workers`` is given).
    executor : "local" or "ray"
        ``ray`` sends tiles of texels of each scan to Ray actors that hold the
        ONNX session (see :mod:`svbrdf_tool.dist`); ``address`` names the cluster.
    reconstruct_kwargs
        Passed to :func:`svbrdf_tool.reconstruct.reconstruct_to_folder` (resolution, chunk, ...).
    """
    scans = [str(s) for s in scans]
    if not scans:
        raise InputError("no scan folders given")
    if executor not in ("local", "ray"):
        raise InputError(f"unknown executor '{executor}'; valid executors: local, ray")
    out_root = Path(out_root)
    outs = [str(out_root / n) for n in output_names(scans)]
    # before anything is created: no output folder may be, contain or lie inside any input of the batch
    check_output(outs, reconstruction_inputs(scans, model, reconstruct_kwargs.get("patterns")))
    out_root.mkdir(parents=True, exist_ok=True)
    _clean_leftovers(out_root)
    items: list[BatchItem | None] = [None] * len(scans)
    todo = []
    for i, (s, o) in enumerate(zip(scans, outs)):
        if is_complete(Path(o)):
            items[i] = BatchItem(s, o, "skipped")
        else:
            # resumed from the chunks an interrupted run kept (else redone); an incomplete earlier output of ours
            # (it holds a report.json) is replaced atomically once the new one is complete, and any other folder at that
            # path (not ours: a scan, user data) is refused by atomic_output_dir, never deleted
            todo.append(i)
    kwargs = dict(reconstruct_kwargs, model=model, progress=progress and jobs == 1)
    if executor == "ray":
        kwargs.update(executor="ray", address=address)
    if jobs > 1 and executor == "local" and len(todo) > 1:
        _check_jobs_memory(min(jobs, len(todo)), scans[todo[0]], reconstruct_kwargs.get("resolution", 1024),
                           counted_texture_size(reconstruct_kwargs.get("materials", True),
                                                reconstruct_kwargs.get("texture_size", DEFAULT_TEXTURE_SIZE)))
        kwargs.setdefault("workers", 1)
        # spawn, not fork: this process may already hold ONNX Runtime / BLAS thread pools,
        # and a forked child can deadlock on a lock one of their threads held
        context = RecordingSpawnContext()
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_worker_init)
        try:
            with sigint_blocked():  # workers start in submit(); see svbrdf_tool._pools
                futures = {pool.submit(_run_one, scans[i], outs[i], kwargs): i for i in todo}
            for f in as_completed(futures):
                i = futures[f]
                try:
                    items[i] = f.result()
                except Exception as e:  # the worker process died (killed for memory, crashed)
                    items[i] = BatchItem(scans[i], outs[i], "failed", 0.0, f"worker process failed: {type(e).__name__}: {e}")
                log(_line(items[i]))
        except BaseException:  # Ctrl-C: stop the workers; each removes its temp folder on SIGTERM
            _stop_workers(pool, context.processes)
            raise
        pool.shutdown(wait=True)
    else:
        for i in todo:
            items[i] = _run_one(scans[i], outs[i], kwargs)
            log(_line(items[i]))
    result = [it for it in items if it is not None]
    summary = {
        "format": "svbrdf-tool/batch-summary",
        "version": 1,
        "counts": {k: sum(it.status == k for it in result) for k in ("done", "skipped", "failed")},
        "items": [asdict(it) for it in result],
    }
    (out_root / SUMMARY_FILE).write_text(json.dumps(summary, indent=1) + "\n")
    write_batch_summary_html(out_root, result)  # the same rows, with thumbnails and links to each report.html
    return result


def _check_jobs_memory(jobs: int, scan: str, resolution, texture_size: int | None = DEFAULT_TEXTURE_SIZE) -> None:
    """Refuse ``jobs`` reconstructions at once whose memory together (:func:`~svbrdf_tool.reconstruct.memory_needed`
    each) exceeds this machine's: each job checks only its own, as if it ran alone."""
    if not isinstance(resolution, int) or isinstance(resolution, bool) or resolution < 1:
        return  # the reconstruction refuses it, in its own words
    try:
        n_patterns = load_scan(scan).n_patterns  # headers only
    except SvbrdfError:
        return  # that scan fails on its own; the others are checked by their runs
    need = jobs * memory_needed(resolution, n_patterns, in_memory=False, texture_size=texture_size)
    have = physical_memory_bytes()
    if have is not None and need > have:
        raise InputError(f"--jobs {jobs} at {resolution}x{resolution} needs about {need / 2**30:.1f} GiB of memory "
                         f"({jobs} x {need / jobs / 2**30:.1f} GiB), more than this machine's {have / 2**30:.1f} GiB; "
                         f"use fewer --jobs or a lower resolution")


def _line(it: BatchItem) -> str:
    msg = f"{it.status:<8} {it.scan} -> {it.out} ({it.seconds:.1f} s)"
    return msg + (f": {it.error}" if it.error else "")


def summary_table(items: list[BatchItem]) -> str:
    """A plain-text table of the batch outcome."""
    w = max([len(Path(it.scan).name) for it in items] + [4])
    rows = [f"{'scan':<{w}}  {'status':<8} {'seconds':>8}  error", "-" * (w + 30)]
    for it in items:
        rows.append(f"{Path(it.scan).name:<{w}}  {it.status:<8} {it.seconds:>8.1f}  {it.error or ''}")
    n = {k: sum(it.status == k for it in items) for k in ("done", "skipped", "failed")}
    rows.append(f"{n['done']} done, {n['skipped']} skipped, {n['failed']} failed")
    return "\n".join(rows)
