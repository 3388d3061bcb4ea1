"""Atomic output folders: build in a hidden temp folder beside the target, then rename.

A failed or interrupted run leaves nothing half-written in place, and an earlier
output at the same path stays untouched until the new one is complete (if the
final swap itself fails, the earlier output is moved back).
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


def _is_replaceable(path: Path, marker: str) -> bool:
    if not path.exists():
        return True
    if not path.is_dir():
        return False
    if not any(path.iterdir()):
        return True
    return (path / marker).is_file()


@contextlib.contextmanager
def atomic_output_dir(target: str | os.PathLike, marker: str = "report.json", overwrite: bool = False):
    """Yield a temp folder; on success it replaces ``target`` in one rename.

    ``target`` may already exist only if it is empty, holds ``marker`` (an earlier
    output of ours), or ``overwrite`` is set; otherwise :class:`OutputError`.
    """
    target = Path(target).absolute()
    if not overwrite and not _is_replaceable(target, marker):
        raise OutputError(f"exists and is not an earlier svbrdf-tool output (no {marker}); refusing to overwrite", target)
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
