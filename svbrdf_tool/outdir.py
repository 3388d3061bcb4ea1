"""Atomic output folders: build in a hidden temp folder beside the target, then rename.

A failed or interrupted run leaves nothing half-written in place, and an earlier
output at the same path stays untouched until the new one is complete (if the
final swap itself fails, the earlier output is moved back).  What the target may
be (never an input, never a scan, model or device folder) is checked first, by
:mod:`svbrdf_tool.safety`.

Work worth keeping (a reconstruction's completed chunks, :mod:`svbrdf_tool.chunkstore`)
lives in a subfolder ``keep`` of the temp folder.  A run that fails for any reason but
bad input (Ctrl-C, SIGTERM, a worker killed for memory, a full disk) moves that subfolder
to ``.NAME.partial`` beside the target before it removes its temp folder; a run killed
outright leaves it in its ``.NAME.tmp-*``.  The next run with ``resume`` moves it into its
own temp folder; every run that succeeds removes the ``.NAME.partial`` of its target.
Each temp folder is locked (``flock`` on the folder) while its run lives, so that a
folder another live run is writing is never taken over or removed.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from .errors import InputError, MismatchError, OutputError
from .safety import check_output, check_replaceable

PARTIAL_SUFFIX = ".partial"


def partial_dir(target: str | os.PathLike) -> Path:
    """``.NAME.partial`` beside ``target``: the work an interrupted run kept for the next one."""
    target = Path(target).absolute()
    return target.parent / f".{target.name}{PARTIAL_SUFFIX}"


def _lock(folder: Path):
    """An exclusive ``flock`` on ``folder`` (held until the returned descriptor is closed), or None if another
    process holds it."""
    import fcntl  # POSIX only: the lock is the one thing here that needs it

    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def _unlock(fd) -> None:
    if fd is not None:
        os.close(fd)


def stale_temp_folders(target: str | os.PathLike) -> list[Path]:
    """The ``.NAME.tmp-*`` folders beside ``target`` that no live run holds (left by a killed run)."""
    target = Path(target).absolute()
    return _unheld(target.parent.glob(f".{glob.escape(target.name)}.tmp-*"))


def _unheld(candidates) -> list[Path]:
    """The real folders (no symlinks) among ``candidates`` whose lock no live run holds, sorted by name."""
    out = []
    for p in sorted(candidates):
        if p.is_dir() and not p.is_symlink():
            fd = _lock(p)
            if fd is not None:
                _unlock(fd)
                out.append(p)
    return out


def _mtime(p: Path) -> int:
    """Modification time in ns; -1 for a folder another process has just removed (no error)."""
    try:
        return p.stat().st_mtime_ns
    except OSError:
        return -1


def take_partial(target: str | os.PathLike, keep: str, into: Path) -> bool:
    """Move the work an interrupted run left for ``target`` to ``into``; True if there was some.

    Looks at ``.NAME.partial`` first, then at the ``keep`` subfolder of the newest temp folder
    that no live run holds (a run killed outright).  Stale temp folders are removed.
    """
    found = False
    partial = partial_dir(target)
    if partial.is_dir() and not partial.is_symlink():
        found = _moved(partial, into)
    stale = sorted(stale_temp_folders(target), key=_mtime)
    for p in reversed(stale):
        if not found and (p / keep).is_dir():
            found = _moved(p / keep, into)
        shutil.rmtree(p, ignore_errors=True)
    return found


def _moved(source: Path, into: Path) -> bool:
    """Rename ``source`` to ``into``; False when another process took or removed it first."""
    try:
        os.rename(source, into)
    except FileNotFoundError:
        return False
    return True


def salvage_temp_folders(root: str | os.PathLike, keep: str) -> None:
    """Every ``.NAME.tmp-*`` in ``root`` that no live run holds: its ``keep`` subfolder becomes ``.NAME.partial``
    (the newest one's, where several), the rest is removed (a batch starting over a root a killed batch left)."""
    root = Path(root)
    for p in sorted(_unheld(root.glob(".*.tmp-*")), key=_mtime, reverse=True):
        partial = partial_dir(root / p.name[1:].rsplit(".tmp-", 1)[0])
        if (p / keep).is_dir() and not (partial.exists() and _mtime(partial) >= _mtime(p / keep)):
            keep_partial(p / keep, partial.parent / partial.name[1:-len(PARTIAL_SUFFIX)])
        shutil.rmtree(p, ignore_errors=True)


def keep_partial(source: Path, target: str | os.PathLike) -> None:
    """Move ``source`` (the ``keep`` subfolder of a failed run) to ``.NAME.partial``, replacing an older one."""
    partial = partial_dir(target)
    if partial.exists():
        shutil.rmtree(partial, ignore_errors=True)
    try:
        os.rename(source, partial)
    except OSError:
        pass  # could not be kept: removed with the temp folder


@contextlib.contextmanager
def atomic_output_dir(target: str | os.PathLike, marker: str = "report.json", overwrite: bool = False,
                      inputs=(), keep: str | None = None, resume: bool = False):
    """Yield a temp folder; on success it replaces ``target`` in one rename.

    Before anything is created: ``target`` must not be, contain or lie inside any
    ``(label, path)`` of ``inputs`` (:func:`svbrdf_tool.safety.check_output`), and
    may already exist only if it is empty, an earlier output whose ``marker`` file
    names our format, or ``overwrite`` is set, and never if it holds a scan.json,
    card.json or device.json of something else (:func:`svbrdf_tool.safety.check_replaceable`);
    otherwise :class:`OutputError`.

    ``keep`` names a subfolder of the temp folder that a failed run keeps for the next
    one (see the module docstring), unless it failed on bad input
    (:class:`~svbrdf_tool.errors.InputError`, :class:`~svbrdf_tool.errors.MismatchError`);
    with ``resume`` the work an earlier run kept is moved to that subfolder first, and
    goes back to ``.NAME.partial`` whatever the run fails on (a typo in ``--model`` on a
    resumed run must not lose the earlier run's work).  The subfolder is removed just
    before the final rename: it is never part of the output.
    """
    check_output(target, inputs)
    check_replaceable(target, marker, overwrite)
    target = Path(target).absolute()
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create folder ({e.strerror})", target.parent) from None
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        tmp.mkdir()
    except OSError as e:
        raise OutputError(f"cannot write here ({e.strerror})", target.parent) from None
    lock = _lock(tmp)
    old = None
    took = False
    try:
        if keep is not None and resume:
            took = take_partial(target, keep, tmp / keep)
        yield tmp
        if keep is not None:
            shutil.rmtree(tmp / keep, ignore_errors=True)
        if target.exists():
            old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(target, old)
        os.rename(tmp, target)
    except BaseException as e:
        if old is not None and old.exists() and not target.exists():
            os.rename(old, target)  # the swap failed half-way: put the earlier output back
        # bad input leaves nothing of this run, but what it took over from an earlier one goes back
        if keep is not None and (tmp / keep).is_dir() and (took or not isinstance(e, (InputError, MismatchError))):
            keep_partial(tmp / keep, target)
        shutil.rmtree(tmp, ignore_errors=True)
        _unlock(lock)
        if not isinstance(e, OSError):
            raise
        if e.errno == errno.ENOSPC:
            raise OutputError("no space left on device; nothing was written", target) from None
        raise OutputError(f"cannot write output ({e.strerror or e})", getattr(e, "filename", None) or target) from None
    _unlock(lock)
    if keep is not None:  # superseded: what interrupted runs of this target left
        shutil.rmtree(partial_dir(target), ignore_errors=True)
        for stale in stale_temp_folders(target):
            shutil.rmtree(stale, ignore_errors=True)
    if old is not None:
        if old.is_symlink():  # the target was a link to a folder: the link was replaced, not its folder
            old.unlink()
        else:
            shutil.rmtree(old, ignore_errors=True)


def write_json(path: str | os.PathLike, doc) -> None:
    Path(path).write_text(json.dumps(doc, indent=1, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
