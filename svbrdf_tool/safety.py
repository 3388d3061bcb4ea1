"""What an output path may be: the one rule every command that writes applies first.

Checked before anything is created or removed (docs/production.md, "What an output
path may be"):

1. **Never an input.**  The output path must not be, contain or lie inside any input
   of the same call: a scan folder (its frames, device file and patterns file lie
   inside it: ``capture/scan.py`` refuses scan paths that resolve outside), a model
   package, a patterns file, a device file with its arrays and flat field, a maps
   folder, a training run.  Paths are compared resolved (``os.path.realpath``:
   symlinks, ``.`` and ``..``) and ``os.path.normcase``-d, and two existing paths
   are also the same when they are the same file on disk (device and inode, the
   test of ``os.path.samefile``), which covers case-insensitive file systems.
   ``--overwrite`` never overrides this.
2. **What may be replaced.**  An existing output folder is replaced only if it is
   empty, an earlier output of the same kind (its marker file, such as a
   ``report.json`` whose ``format`` is ``svbrdf-tool/report``), or, with
   ``--overwrite``, some other folder; and never a folder that holds, anywhere
   inside, a ``scan.json``, ``card.json`` or ``device.json`` that is not that
   earlier output's own (a simulated scan's scan.json and device.json, a model
   package's card.json), not even with ``--overwrite``.  An existing regular
   file is never replaced by a folder.  The earlier folder is removed only after
   the new one is complete (:func:`svbrdf_tool.outdir.atomic_output_dir`).

Every refusal is an :class:`~svbrdf_tool.errors.OutputError`: one line naming both
paths, exit status 2 in the CLI.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from .errors import OutputError, SvbrdfError
from .schema import read_json

#: Short statement of the rule for the ``--help`` of commands that write a folder.
FOLDER_RULE_HELP = ("Must not be, contain or lie inside an input; a folder holding scan.json, card.json or "
                    "device.json is never replaced, not even with --overwrite (docs/production.md).")
#: The same for commands that write files.
FILE_RULE_HELP = "Must not be, contain or lie inside an input (docs/production.md)."

#: Files that mark a folder the tool must never replace, and what such a folder is.
PROTECTED = {"scan.json": "a scan", "card.json": "a model package or training run", "device.json": "a device file"}

#: Most entries :func:`check_not_protected` walks through before it gives up (and refuses).
MAX_CHECKED = 100_000

#: Largest marker or device JSON file read to recognise it (larger ones are not recognised).
MARKER_MAX_BYTES = 4 << 20

#: Longest name of one file or folder, and longest path, in bytes (Linux: NAME_MAX, and PATH_MAX less its NUL).
#: A path an input file gives beyond these is refused by :func:`path_too_long`'s callers before the file system
#: answers ENAMETOOLONG (an OSError that ``Path.exists`` does not catch).
MAX_NAME_BYTES = 255
MAX_PATH_BYTES = 4095

#: Marker file of each kind of output -> (its ``format``, the protected files that kind holds itself).
OWN_OUTPUTS = {
    "report.json": ("svbrdf-tool/report", ()),       # reconstruct, batch
    "scan.json": ("svbrdf-tool/scan", ("scan.json", "device.json")),  # simulate (meta.simulator set)
    "card.json": ("svbrdf-tool/model", ("card.json",)),  # export-onnx
}


class _Place:
    """A path as given, its resolved form, and the (device, inode) of it and of each existing ancestor."""

    def __init__(self, path):
        self.shown = os.fspath(path)
        self.real = os.path.normcase(os.path.realpath(os.path.abspath(self.shown)))
        ids, p = [], self.real
        while True:
            try:
                st = os.stat(p)
                ids.append((st.st_dev, st.st_ino))
            except OSError:
                ids.append(None)
            parent = os.path.dirname(p)
            if parent == p:
                break
            p = parent
        self.id = ids[0]
        self.ids = frozenset(i for i in ids if i is not None)

    def within(self, other: "_Place") -> bool:
        """True when this path is ``other`` or lies inside it."""
        if self.real == other.real or self.real.startswith(other.real.rstrip(os.sep) + os.sep):
            return True
        return other.id is not None and other.id in self.ids


def check_output(outputs, inputs) -> None:
    """Rule 1: raise :class:`OutputError` if an output is, contains or lies inside an input.

    ``outputs`` is a path or a list of paths (the files or folders the call writes);
    ``inputs`` is an iterable of ``(label, path)``, e.g. ``("scan folder", "scans/s1")``;
    pairs whose path is None are skipped.
    """
    if isinstance(outputs, (str, os.PathLike)):
        outputs = [outputs]
    ins = [(label, _Place(p)) for label, p in inputs if p is not None]
    for out in outputs:
        o = _Place(out)
        for label, i in ins:
            inside, contains = o.within(i), i.within(o)
            if not (inside or contains):
                continue
            how = "is" if inside and contains else "lies inside" if inside else "contains"
            real = "" if o.real == os.path.normcase(os.path.abspath(o.shown)) else f" (resolved: {o.real})"
            raise OutputError(f"the output{real} {how} the {label} {i.shown}; choose another output path "
                              f"(--overwrite does not change this)", o.shown)


def _doc(path: Path) -> dict | None:
    """The JSON object in ``path``; None if it is missing, unreadable or not an object."""
    if not path.is_file():
        return None
    try:
        doc = read_json(path, max_bytes=MARKER_MAX_BYTES)
    except SvbrdfError:
        return None
    return doc if isinstance(doc, dict) else None


def format_of(path) -> str | None:
    """The ``format`` of the JSON file ``path``; None if it is missing, unreadable or has none."""
    return (_doc(Path(path)) or {}).get("format")


def is_own_output(folder, marker: str) -> bool:
    """True when ``folder/marker`` is the marker of an earlier output of that kind (:data:`OWN_OUTPUTS`).

    A report.json or card.json cut short (a run killed while writing it) still counts when
    its first bytes name our format (the tool writes ``format`` first); a scan.json must parse.
    """
    path = Path(folder) / marker
    fmt = OWN_OUTPUTS[marker][0]
    doc = _doc(path)
    if doc is None and marker != "scan.json" and path.is_file() and not path.is_symlink():
        try:
            with open(path, "rb") as f:
                head = f.read(4096).decode("utf-8", "replace")
        except OSError:
            return False
        return re.match(r'\s*\{\s*"format"\s*:\s*"' + re.escape(fmt) + '"', head) is not None
    if doc is None or doc.get("format") != fmt:
        return False
    if marker == "scan.json":  # a simulated scan; a captured one is never ours to replace
        meta = doc.get("meta")
        return isinstance(meta, dict) and isinstance(meta.get("simulator"), dict)
    return True


def check_not_protected(folder, allowed=(), deep: bool = False) -> None:
    """Raise :class:`OutputError` if ``folder`` holds a scan.json, card.json or device.json.

    ``allowed``: names accepted at the top of ``folder`` (an earlier output's own files).
    ``deep``: look through every subfolder too (for a folder about to be replaced;
    symlinks are not followed), refusing a tree of more than :data:`MAX_CHECKED`
    entries or one with a subfolder that cannot be listed.  No-op if ``folder`` is no folder.
    """
    top = os.fspath(folder)
    if not os.path.isdir(top):
        return

    def unreadable(e: OSError):
        raise OutputError(f"cannot look inside {e.filename} ({e.strerror}) to make sure it holds no scan, model "
                          f"or device; refusing to replace it", top)

    seen = 0
    for root, dirs, files in os.walk(top, onerror=unreadable) if deep else [(top, [], os.listdir(top))]:
        seen += len(dirs) + len(files)
        for name in [n for n in PROTECTED if n in files or n in dirs]:
            if not (name in allowed and root == top):
                rel = os.path.relpath(os.path.join(root, name), top)
                raise OutputError(f"holds {rel} ({PROTECTED[name]}); svbrdf-tool never replaces or writes into "
                                  f"such a folder, not even with --overwrite", top)
        if seen > MAX_CHECKED:
            raise OutputError(f"holds more than {MAX_CHECKED} files and folders, too many to make sure it holds no "
                              f"scan, model or device; refusing to replace it (remove it yourself)", top)


def check_replaceable(target, marker: str, overwrite: bool = False) -> None:
    """Rule 2: raise :class:`OutputError` unless the folder ``target`` may be replaced (or does not exist)."""
    target = Path(target)
    if not os.path.lexists(target):
        return
    if not target.is_dir():
        raise OutputError("exists and is not a folder; refusing to overwrite it", target)
    if not any(target.iterdir()):
        return
    own = is_own_output(target, marker)
    check_not_protected(target, OWN_OUTPUTS[marker][1] if own else (), deep=True)
    if not (own or overwrite):
        raise OutputError(f"exists and is not an earlier svbrdf-tool output (no {marker} of format "
                          f"{OWN_OUTPUTS[marker][0]}); refusing to overwrite (--overwrite replaces it)", target)


def device_inputs(device, label: str = "device file") -> list[tuple[str, str]]:
    """``(label, path)`` of a device file and of the arrays and flat field it names; [] for a preset or object."""
    if not isinstance(device, (str, os.PathLike)) or not os.path.isfile(device):
        return []
    path = Path(device)
    out = [(label, os.fspath(path))]
    doc = _doc(path) or {}
    for section, key, what in (("leds", "arrays", "arrays"), ("radiometry", "flat_field", "flat field")):
        ref = doc[section].get(key) if isinstance(doc.get(section), dict) else None
        if isinstance(ref, str) and ref:
            out.append((f"{label}'s {what}", os.fspath(path.parent / ref)))
    return out


def path_input(label: str, value) -> tuple[str, str | None]:
    """``(label, path)`` of an input that may also be given as data (an array, an object): path None then."""
    return label, os.fspath(value) if isinstance(value, (str, os.PathLike)) else None


def scan_folder(scan_dir) -> str:
    """The folder of a scan given as its folder or as its ``scan.json``."""
    p = Path(os.fspath(scan_dir))
    return os.fspath(p.parent if p.suffix == ".json" and not p.is_dir() else p)


def path_too_long(path: str) -> str | None:
    """Why the file system would refuse ``path`` as too long (one of its names over :data:`MAX_NAME_BYTES`, the
    whole over :data:`MAX_PATH_BYTES`, counted in the bytes the file system gets), or None."""
    try:
        raw = os.fsencode(path)
    except UnicodeEncodeError:  # a lone surrogate that is no escaped byte
        raw = path.encode("utf-8", "surrogatepass")
    if len(raw) > MAX_PATH_BYTES:
        return f"{len(raw)} bytes; at most {MAX_PATH_BYTES} are allowed"
    longest = max(len(name) for name in raw.split(os.fsencode(os.sep)))
    if longest > MAX_NAME_BYTES:
        return f"a name of {longest} bytes; at most {MAX_NAME_BYTES} are allowed in one name"
    return None


def shown_path(rel: str, keep: int = 60) -> str:
    """``rel`` for a message: cut to its first ``keep`` characters, and its length said, when it is longer."""
    return rel if len(rel) <= keep + 20 else f"{rel[:keep]}... ({len(rel)} characters)"
