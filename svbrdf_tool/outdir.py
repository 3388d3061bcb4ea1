"""Atomic output folders: build in a hidden temp folder beside the target, then rename.

A failed or interrupted run leaves nothing half-written in place, and an earlier
output at the same path stays untouched until the new one is complete (if the
final swap itself fails, the earlier output is moved back).  What the target may
be (never an input, never a scan, model or device folder) is checked first, by
:mod:`svbrdf_tool.safety`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import uuid
from pathlib import Path

from .errors import OutputError
from .safety import check_output, check_replaceable


@contextlib.contextmanager
def atomic_output_dir(target: str | os.PathLike, marker: str = "report.json", overwrite: bool = False,
                      inputs=()):
    """Yield a temp folder; on success it replaces ``target`` in one rename.

    Before anything is created: ``target`` must not be, contain or lie inside any
    ``(label, path)`` of ``inputs`` (:func:`svbrdf_tool.safety.check_output`), and
    may already exist only if it is empty, an earlier output whose ``marker`` file
    names our format, or ``overwrite`` is set, and never if it holds a scan.json,
    card.json or device.json of something else (:func:`svbrdf_tool.safety.check_replaceable`);
    otherwise :class:`OutputError`.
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
    old = None
    try:
        yield tmp
        if target.exists():
            old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(target, old)
        os.rename(tmp, target)
    except BaseException as e:
        if old is not None and old.exists() and not target.exists():
            os.rename(old, target)  # the swap failed half-way: put the earlier output back
        shutil.rmtree(tmp, ignore_errors=True)
        if not isinstance(e, OSError):
            raise
        if e.errno == errno.ENOSPC:
            raise OutputError("no space left on device; nothing was written", target) from None
        raise OutputError(f"cannot write output ({e.strerror or e})", getattr(e, "filename", None) or target) from None
    if old is not None:
        if old.is_symlink():  # the target was a link to a folder: the link was replaced, not its folder
            old.unlink()
        else:
            shutil.rmtree(old, ignore_errors=True)


def write_json(path: str | os.PathLike, doc) -> None:
    Path(path).write_text(json.dumps(doc, indent=1, default=_json_default) + "\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
