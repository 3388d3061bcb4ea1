"""Helpers of the production suite: CLI runs, one-line error checks, folder digests."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

REF_RES = 24
"""Texture resolution of the reference reconstruction: 576 texels = 3 fitting chunks of 256,
so a second fitting worker really runs (the fit is serial for a single chunk)."""
FAULT_RES = 16
"""Texture resolution of fault cases that run to the end (256 texels: about a second)."""
MAP_FILES = ("diffuse_albedo.exr", "specular_albedo.exr", "normal.exr", "tangent.exr", "roughness.exr",
             "mask.png", "expert.exr", "gate.exr")


def tree_digest(root: Path) -> dict:
    """{relative path: sha256 of the bytes} of every file under ``root`` (symlinks as their target text)."""
    root = Path(root)
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "link:" + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def maps_digest(out_dir: Path) -> dict:
    """sha256 of each map file of an output folder."""
    return {name: hashlib.sha256((Path(out_dir) / "maps" / name).read_bytes()).hexdigest() for name in MAP_FILES}


def leftovers(folder: Path) -> list[str]:
    """Hidden temp folders of atomic writes (``.NAME.tmp-*``, ``.NAME.old-*``) left in ``folder``."""
    return sorted(p.name for p in Path(folder).iterdir() if p.name.startswith(".") and (".tmp-" in p.name or ".old-" in p.name))


def run_cli(capfd, *args) -> tuple[int, str, str]:
    """``svbrdf-tool ARGS`` in this process through the console entry point; returns (exit code, stdout, stderr).

    ``capfd`` captures file descriptors 1 and 2, so lines C libraries print are seen too.
    """
    from svbrdf_tool.cli import main

    capfd.readouterr()
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    out, err = capfd.readouterr()
    code = e.value.code
    return (0 if code is None else code), out, err


def assert_one_line(code: int, err: str, *fragments, prefix: str = "error: ") -> str:
    """Exit status != 0, exactly one line on stderr starting with ``prefix`` holding every fragment, no traceback."""
    lines = err.strip().splitlines()
    assert code != 0, f"exit status {code}; stderr: {err!r}"
    assert "Traceback" not in err, err
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}: {err!r}"
    assert lines[0].startswith(prefix), lines[0]
    for f in fragments:
        assert str(f) in lines[0], f"{f!r} not in {lines[0]!r}"
    return lines[0]


def edit_manifest(scan_dir: Path, fn) -> None:
    """Apply ``fn(doc)`` to ``scan_dir/scan.json`` and write it back."""
    path = Path(scan_dir) / "scan.json"
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc, indent=1) + "\n")


def edit_json(path: Path, fn) -> None:
    doc = json.loads(Path(path).read_text())
    fn(doc)
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")


def json_paths(doc, prefix=()):
    """Every path (tuple of keys and indices) into the JSON document ``doc``, the root ``()`` first."""
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from json_paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from json_paths(v, prefix + (i,))


def json_get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def json_set(doc, path, value):
    """Set the node at ``path`` of ``doc`` to ``value`` (in place); returns the document (``value`` for the root)."""
    if not path:
        return value
    json_get(doc, path[:-1])[path[-1]] = value
    return doc


def frame_path(scan_dir: Path, capture: int, frame: int) -> Path:
    doc = json.loads((Path(scan_dir) / "scan.json").read_text())
    return Path(scan_dir) / doc["captures"][capture]["frames"][frame]["file"]


def camera_size(scan_dir: Path) -> tuple[int, int]:
    """(height, width) of the scan's frames."""
    from svbrdf_tool.io.images import image_spec

    w, h, _, _ = image_spec(frame_path(scan_dir, 0, 0))
    return h, w


def noise_image(shape, seed: int = 1) -> np.ndarray:
    """Uniform noise in [0.1, 0.3]: compresses badly, so cutting a file in half cuts pixel data."""
    return np.random.default_rng(seed).uniform(0.1, 0.3, shape).astype(np.float32)


def interrupt_while_writing(args, watch: Path, delay_s: float = 2.0, timeout: float = 90, temp_folders: int = 1,
                            kill: bool = False) -> tuple[int, str]:
    """Run ``svbrdf-tool ARGS`` in a subprocess; Ctrl-C it ``delay_s`` after ``temp_folders`` temp output folders
    have appeared in ``watch``.

    The process runs in its own session and SIGINT goes to its whole process group,
    as a terminal's Ctrl-C does (worker processes included).  With ``kill``, SIGKILL goes
    to the parent process alone instead (it can stop no worker).  Returns (exit code, stderr)
    once every process holding the pipes has ended.
    """
    import signal
    import subprocess
    import sys
    import time

    code = "import sys; from svbrdf_tool.cli import main; main(sys.argv[1:])"
    proc = subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    ended = False
    try:
        t0 = time.monotonic()
        while not (Path(watch).is_dir() and sum(".tmp-" in p.name for p in Path(watch).iterdir()) >= temp_folders):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() - t0 < timeout, "the run never started writing"
            time.sleep(0.05)
        time.sleep(delay_s)  # model loaded, pixels being read or texels fitted
        assert proc.poll() is None, "finished before the interrupt: make the case longer"
        if kill:
            os.kill(proc.pid, signal.SIGKILL)
        else:
            os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=timeout)
        ended = True
    finally:
        if not ended:  # a failed check or a timeout: whatever is left of the group
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
    return proc.returncode, err
