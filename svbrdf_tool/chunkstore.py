"""The completed chunks of a reconstruction: in memory, or on disk so that an interrupted run resumes.

A reconstruction processes its chunks of valid texels in order (:mod:`svbrdf_tool.chunks`)
and hands each :class:`~svbrdf_tool.chunks.ChunkResult` to a store:

- :class:`MemoryStore` keeps the per-texel arrays in memory (the library's
  :func:`~svbrdf_tool.reconstruct.reconstruct` without a folder);
- :class:`DiskStore` writes them to one raw file per quantity (``normal.bin``, ...:
  :data:`~svbrdf_tool.chunks.TEXEL_FIELDS`, 76 bytes per valid texel) in a folder
  inside the output's temp folder, then the running sums (:class:`~svbrdf_tool.chunks.ChunkTotals`)
  and the count of completed chunks to ``progress.npz``, each file flushed to the disk
  (``fsync``) before ``progress.npz`` is renamed into place.  A chunk counts as done
  only once ``progress.npz`` says so, so a run killed at any moment (Ctrl-C, SIGKILL,
  the out-of-memory killer, a reboot) leaves a consistent folder.

``run.json`` beside them records what the chunks were computed from (:func:`run_identity`:
the measurements' sha256, the model's, the settings that change the maps); a resumed run
uses the chunks only when its own identity is the same, and then continues with the next
chunk.  The per-texel values of a chunk do not depend on the other chunks, and the sums
are added in chunk order either way, so the maps and the report's statistics of a resumed
run are byte-identical to an uninterrupted run's (tests/production/test_resume.py).

Writes go through ``os.pwrite`` and reads through ``readinto``, not ``np.memmap``: the pages of a mapping count towards the process's resident set while
they are cached, file writes do not.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from ._version import __version__
from .chunks import TEXEL_BYTES, TEXEL_FIELDS, ChunkResult, ChunkTotals
from .errors import InputError, OutputError
from .schema import read_json

FORMAT = "svbrdf-tool/chunks"
RUN_FILE = "run.json"
PROGRESS_FILE = "progress.npz"


def measurements_digest(rgb, mask) -> str:
    """sha256 of the ingested measurements (``rgb`` of every texel, then the mask): what the chunks were fitted to."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mask, bool).tobytes())
    n = len(rgb)  # an array or a MeasurementFile: read by blocks of texels, hashed in texel-major order
    step = max(1, (1 << 26) // max(1, int(np.prod(rgb.shape[1:])) * 4))
    for t in range(0, n, step):
        h.update(np.ascontiguousarray(rgb[t:t + step], np.float32).view(np.uint8).reshape(-1))
    return h.hexdigest()


def runtime_identity(providers, executor: str) -> str:
    """The inference runtime a run's chunks were decoded with: ONNX Runtime's version and execution providers
    (a CPU and a CUDA session, or two versions, may round differently in the last bit)."""
    import onnxruntime  # already loaded with the model; imported here so that the store reads without it

    return f"onnxruntime {onnxruntime.__version__}, {executor}: {', '.join(providers)}"


def run_identity(*, measurements_sha256: str, model_sha256: str, device_fingerprint: str, patterns_sha256: str,
                 settings: dict, n_valid: int, chunk: int, runtime: str = "") -> dict:
    """What chunks must have been computed from to be taken over: JSON-ready."""
    return json.loads(json.dumps({
        "format": FORMAT, "version": 1, "svbrdf_tool_version": __version__,
        "measurements_sha256": measurements_sha256, "model_sha256": model_sha256,
        "device_fingerprint": device_fingerprint, "patterns_sha256": patterns_sha256,
        "settings": settings, "n_valid": int(n_valid), "chunk": int(chunk), "runtime": runtime,
    }))


STORE_FILES = {RUN_FILE, RUN_FILE + ".part", PROGRESS_FILE, PROGRESS_FILE + ".part.npz",
               *(f"{f.name}.bin" for f in TEXEL_FIELDS)}
"""The only names a chunk store folder holds."""


def remove_store(folder) -> None:
    """Remove the chunk store ``folder`` (nothing when it does not exist); a folder that holds anything else is
    refused (:class:`~svbrdf_tool.errors.OutputError`), never removed."""
    folder = Path(folder)
    if not folder.exists() and not folder.is_symlink():
        return
    if folder.is_symlink() or not folder.is_dir() or any(p.name not in STORE_FILES or not p.is_file()
                                                         for p in folder.iterdir()):
        raise OutputError("not a chunk store of svbrdf-tool (it holds other files): not removed", folder)
    shutil.rmtree(folder)


class MemoryStore:
    """The per-texel arrays of all valid texels in memory."""

    def __init__(self, n_valid: int, n_experts: int, n_leds: int):
        self.arrays = {f.name: np.zeros((n_valid, f.width), f.dtype) for f in TEXEL_FIELDS}
        self.totals = ChunkTotals(n_experts, n_leds)
        self.done = 0
        self.resumed = 0

    def write(self, index: int, start: int, result: ChunkResult) -> None:
        if index != self.done:
            raise ValueError(f"chunk {index} written after {self.done} chunks")
        for name, a in result.texel_arrays().items():
            self.arrays[name][start:start + len(result)] = a
        self.totals.add(result)
        self.done += 1

    def read(self, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        return self.arrays[name][start:stop]

    def close(self) -> None:
        pass


class DiskStore:
    """The per-texel arrays and running sums of the completed chunks in ``folder`` (see the module docstring).

    Create with :meth:`open`.  ``done`` chunks are complete; ``resumed`` of them were taken
    over from an earlier run.  ``folder`` is created at the first completed chunk, so it
    exists only where there is something to resume.
    """

    def __init__(self, folder: Path, identity: dict, n_valid: int, n_experts: int, n_leds: int):
        self.folder = Path(folder)
        self.identity = identity
        self.n_valid = int(n_valid)
        self.totals = ChunkTotals(n_experts, n_leds)
        self.done = 0
        self.resumed = 0
        self._fds: dict[str, int] = {}

    @classmethod
    def open(cls, folder, identity: dict, n_valid: int, n_experts: int, n_leds: int) -> tuple["DiskStore", str | None]:
        """The store in ``folder``: its completed chunks when ``folder`` holds an earlier run of the same identity.

        Returns ``(store, note)``; ``note`` is one line saying why an earlier run's chunks
        were not used (None when there were none, or they were taken over).
        """
        store = cls(folder, identity, n_valid, n_experts, n_leds)
        folder = Path(folder)
        if not folder.exists():
            return store, None
        note = store._take_over()
        if note is not None:
            remove_store(folder)
        return store, note

    def _take_over(self) -> str | None:
        try:
            earlier = read_json(self.folder / RUN_FILE)
        except InputError as e:
            return f"the interrupted run's chunks are unreadable ({e.problem}); starting from the first chunk"
        if not isinstance(earlier, dict) or earlier.get("format") != FORMAT:
            return "the interrupted run's chunks are not svbrdf-tool chunks; starting from the first chunk"
        differs = sorted(k for k in set(earlier) | set(self.identity) if earlier.get(k) != self.identity.get(k))
        if differs:
            detail = differs
            if differs == ["settings"]:
                a, b = earlier.get("settings") or {}, self.identity["settings"]
                detail = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            return (f"the interrupted run's chunks were made from other inputs or settings ({', '.join(detail)}); "
                    f"starting from the first chunk")
        try:
            with np.load(self.folder / PROGRESS_FILE, allow_pickle=False) as z:
                done = int(z["done"])
                totals = ChunkTotals.from_arrays(z)
        except Exception as e:  # whatever a damaged archive raises (BadZipFile, EOFError, ...): start over
            return f"the interrupted run's progress file is unreadable ({type(e).__name__}); starting from the first chunk"
        if totals.lum_sum.shape != self.totals.lum_sum.shape or done < 0:
            return "the interrupted run's progress file does not fit this model; starting from the first chunk"
        texels = min(done * int(self.identity.get("chunk") or 0), self.n_valid)
        for f in TEXEL_FIELDS:  # every chunk counted as done must be on disk (a file lost or cut short reads as zeros)
            p = self.folder / f"{f.name}.bin"
            if not p.is_file() or p.stat().st_size < texels * f.width * np.dtype(f.dtype).itemsize:
                return f"the interrupted run's chunks are incomplete ({p.name}); starting from the first chunk"
        self.done = self.resumed = done
        self.totals = totals
        return None

    def _fd(self, name: str) -> int:
        fd = self._fds.get(name)
        if fd is None:
            fd = os.open(self.folder / f"{name}.bin", os.O_RDWR | os.O_CREAT, 0o644)
            self._fds[name] = fd
        return fd

    def write(self, index: int, start: int, result: ChunkResult) -> None:
        """Chunk ``index`` (its first texel is valid texel ``start``): its arrays, then the sums and the count."""
        if index != self.done:
            raise ValueError(f"chunk {index} written after {self.done} chunks")
        if not self.folder.exists():
            self.folder.mkdir(parents=True)
            tmp = self.folder / (RUN_FILE + ".part")
            tmp.write_text(json.dumps(self.identity, indent=1) + "\n")
            os.replace(tmp, self.folder / RUN_FILE)
        for f in TEXEL_FIELDS:
            a = np.ascontiguousarray(getattr(result, f.name), f.dtype).reshape(len(result), f.width)
            fd = self._fd(f.name)
            offset = start * f.width * a.itemsize
            view = memoryview(a).cast("B")
            while view:
                n = os.pwrite(fd, view, offset)
                view, offset = view[n:], offset + n
            os.fsync(fd)
        self.totals.add(result)
        part = self.folder / (PROGRESS_FILE + ".part.npz")
        with open(part, "wb") as fh:
            np.savez(fh, done=np.int64(index + 1), **self.totals.arrays())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(part, self.folder / PROGRESS_FILE)
        self.done = index + 1

    def read(self, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Valid texels ``start:stop`` of the quantity ``name``, (n, width) of its dtype."""
        f = next(f for f in TEXEL_FIELDS if f.name == name)
        stop = self.n_valid if stop is None else stop
        out = np.empty((max(stop - start, 0), f.width), f.dtype)
        if out.size:
            with open(self.folder / f"{name}.bin", "rb") as fh:
                fh.seek(start * f.width * out.itemsize)
                if fh.readinto(memoryview(out).cast("B")) != out.nbytes:
                    raise OSError(f"{self.folder / (name + '.bin')}: cut short")
        return out

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()


def disk_bytes(n_texels: int) -> int:
    """Bytes the on-disk store takes for ``n_texels`` valid texels (the running sums aside)."""
    return int(n_texels) * TEXEL_BYTES
