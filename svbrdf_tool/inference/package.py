"""Model packages (``models/NAME/``: model.onnx + patterns.npy + card.json) and chunked inference.

:func:`load_model` validates a package (card.json against ``schemas/card.schema.json``,
the ONNX graph's inputs and outputs against docs/model-contract.md, the sha256 of
model.onnx and patterns.npy against the card) and opens one ONNX Runtime session.
:meth:`ModelPackage.iter_chunks` streams the network over texels in chunks so the
(N, L) specular lumitexels never exist for all texels at once;
:meth:`ModelPackage.run` collects the chunks into whole arrays (for small N, or
for the outputs you ask for).

Thread safety: a :class:`ModelPackage` holds one ``InferenceSession``; ONNX
Runtime allows concurrent ``Run`` calls on one session, so one call per thread
on a shared package is safe (the threads then share its intra-op pool; for
parallel throughput give each thread its own ``load_model`` with ``threads=1``).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError, MismatchError
from ..patterns import load_patterns, patterns_sha256
from ..progress import Progress
from ..safety import path_too_long, shown_path
from ..schema import read_json
from .session import DEFAULT_THREADS, open_session

CARD_FILE = "card.json"
OUTPUTS = ("diffuse", "specular", "expert", "gate")
OUTPUT_TYPES = {"diffuse": "tensor(float)", "specular": "tensor(float)", "expert": "tensor(int64)",
                "gate": "tensor(float)"}
DEFAULT_CHUNK = 16384
"""Rows per ONNX Runtime call: 8k-16k rows ran fastest here (docs/inference.md); 16k rows
hold 0.8 GB of 12,288-LED specular lumitexels."""


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _short(h: str) -> str:
    return h[:16] + "..." if isinstance(h, str) and len(h) > 16 else str(h)


def _static_dim(d):
    return d if isinstance(d, int) else None


@dataclass(eq=False)
class ModelPackage:
    """A loaded model package.  Create with :func:`load_model`.

    Attributes
    ----------
    path : Path
        The package folder.
    card : dict
        card.json (validated).
    n_patterns, n_experts, n_groups, n_leds : int
        K (inputs), n, G (diffuse length), L (specular length).
    use_position : bool
        The graph takes ``position`` [N, 3] (mm).
    providers : list of str
        Execution providers of the session, in priority order.
    """

    path: Path
    card: dict
    session: object = field(repr=False)
    supports_specular_leds: bool = False

    @property
    def n_patterns(self) -> int:
        return int(self.card["n_patterns"])

    @property
    def n_experts(self) -> int:
        return int(self.card["n_experts"])

    @property
    def n_groups(self) -> int:
        return int(self.card["n_groups"])

    @property
    def n_leds(self) -> int:
        return int(self.card["n_leds"])

    @property
    def use_position(self) -> bool:
        return bool(self.card["use_position"])

    @property
    def providers(self) -> list:
        return list(self.session.get_providers())

    @property
    def patterns_sha256(self) -> str:
        return self.card["patterns"]["sha256"]

    @property
    def device_fingerprint(self) -> str:
        return self.card["device"]["fingerprint"]

    def patterns(self) -> np.ndarray:
        """The package's patterns, float32 (K, L) on the 8-bit grid."""
        return load_patterns(self.path / self.card["patterns"]["file"], self.n_leds)

    # ------------------------------------------------------------------ checks

    def check(self, device, patterns_sha256: str | None, source=None) -> None:
        """Refuse a device or patterns the model was not trained for.

        The device must have the card's fingerprint, or, where the card records one,
        its lighting fingerprint (:attr:`Device.lighting_fingerprint`: same LEDs,
        camera centre and sample region; camera intrinsics may differ, since
        ingestion maps any camera's photos to the same per-texel measurements).

        Parameters
        ----------
        device : Device or str
            The scan's device (or its fingerprint).
        patterns_sha256 : str or None
            :func:`svbrdf_tool.patterns.patterns_sha256` of the scan's patterns (None: not checked).
        source : path, optional
            Named in the error (the scan); defaults to the model folder.

        Raises
        ------
        MismatchError
            Naming both fingerprints (or hashes) and the model.
        """
        where = source if source is not None else self.path
        fp = getattr(device, "fingerprint", device)
        name = getattr(device, "name", None)
        if not isinstance(fp, str):
            raise InputError(f"expected a Device or a fingerprint string, got {type(device).__name__}")
        want = self.device_fingerprint
        lighting = self.card["device"].get("lighting_fingerprint")
        if fp != want and lighting is not None and getattr(device, "lighting_fingerprint", None) == lighting:
            fp = want  # another camera (intrinsics, resolution) at the trained pose and LEDs: the network applies
        if fp != want:
            want_name = self.card["device"].get("name")
            raise MismatchError(
                f"device fingerprint {_short(fp)}{f' ({name})' if name else ''} differs from the fingerprint "
                f"{_short(want)}{f' ({want_name})' if want_name else ''} of model {self.path}", where)
        if patterns_sha256 is not None and patterns_sha256 != self.patterns_sha256:
            raise MismatchError(
                f"patterns sha256 {_short(patterns_sha256)} differs from the sha256 {_short(self.patterns_sha256)} "
                f"of the patterns model {self.path} was trained with", where)

    def _prepare(self, measurements_gray, positions_mm, specular_leds):
        m = np.asarray(measurements_gray)
        if m.ndim != 2 or m.shape[1] != self.n_patterns:
            raise InputError(f"measurements must be (N, {self.n_patterns}) (one per pattern of model {self.path.name}), "
                             f"got shape {m.shape}")
        if m.dtype.kind not in "fiu":
            raise InputError(f"measurements must be numbers, got dtype {m.dtype}")
        m = np.ascontiguousarray(m, dtype=np.float32)
        if not np.all(np.isfinite(m)):
            bad = int(np.count_nonzero(~np.isfinite(m).all(axis=1)))
            raise InputError(f"measurements hold NaN or Inf in {bad} rows")
        p = None
        if self.use_position:
            if positions_mm is None:
                raise InputError(f"model {self.path.name} was trained with texel positions: pass positions_mm (N, 3)")
            p = np.asarray(positions_mm)
            if p.shape != (m.shape[0], 3):
                raise InputError(f"positions_mm must be ({m.shape[0]}, 3), got shape {p.shape}")
            p = np.ascontiguousarray(p, dtype=np.float32)
            if not np.all(np.isfinite(p)):
                raise InputError("positions_mm hold NaN or Inf")
        leds = None
        if specular_leds is not None:
            if not self.supports_specular_leds:
                raise InputError(f"model {self.path} has no specular_leds input (re-export it)")
            leds = np.asarray(specular_leds)
            if leds.ndim != 1 or leds.size == 0 or leds.dtype.kind not in "iu":
                raise InputError("specular_leds must be a non-empty 1-D array of LED indices")
            if leds.min() < 0 or leds.max() >= self.n_leds:
                raise InputError(f"specular_leds must lie in [0, {self.n_leds - 1}]")
            leds = np.ascontiguousarray(leds, dtype=np.int64)
        return m, p, leds

    def _feeds(self, m, p, leds, chunk):
        N = m.shape[0]
        for start in range(0, N, chunk):
            stop = min(start + chunk, N)
            feed = {"measurements": m[start:stop]}
            if p is not None:
                feed["position"] = p[start:stop]
            if leds is not None:
                feed["specular_leds"] = leds
            yield start, stop, feed

    # ------------------------------------------------------------------ inference

    def iter_chunks(self, measurements_gray, positions_mm=None, chunk: int = DEFAULT_CHUNK, outputs=None,
                    specular_leds=None, progress=False) -> Iterator[tuple[slice, dict]]:
        """Run the network chunk by chunk; yields ``(rows, outputs)`` per chunk.

        Parameters
        ----------
        measurements_gray : (N, K) array
            Gray measurements (mean of R, G, B) in device units, one column per pattern.
        positions_mm : (N, 3) array, optional
            Texel positions (mm, world frame); used only by models trained with them.
        chunk : int
            Rows per session call (memory ~ chunk x L x 4 bytes per specular array).
        outputs : sequence of str, optional
            Which of ``diffuse``, ``specular``, ``expert``, ``gate`` to return (default all).
        specular_leds : (M,) int array, optional
            Return the specular lumitexel only at these LEDs ((rows, M)); the graph then
            evaluates only those columns of the last layer (cost ~ M / L of it).
        progress : bool or object with ``update(n)``
            True shows a progress bar on stderr.

        Yields
        ------
        rows : slice
            The rows of the input this chunk covers.
        outputs : dict of str -> array
            ``diffuse`` (rows, G) float32, ``specular`` (rows, L or M) float32,
            ``expert`` (rows,) int64, ``gate`` (rows,) float32.
        """
        names = self._output_names(outputs)
        chunk = self._chunk(chunk)
        m, p, leds = self._prepare(measurements_gray, positions_mm, specular_leds)
        bar, own = self._progress(progress, m.shape[0])
        try:
            for start, stop, feed in self._feeds(m, p, leds, chunk):
                res = self.session.run(names, feed)
                if bar is not None:
                    bar.update(stop - start)
                yield slice(start, stop), dict(zip(names, res))
        finally:
            if own:
                bar.__exit__(None, None, None)

    def run(self, measurements_gray, positions_mm=None, chunk: int = DEFAULT_CHUNK, progress=False, outputs=None,
            specular_leds=None) -> dict:
        """Run the network on all rows; returns whole arrays (see :meth:`iter_chunks` for arguments).

        The full specular output is N x L float32 (0.8 GB per 16k texels at L = 12,288):
        for whole textures use :meth:`iter_chunks` or ``outputs``/``specular_leds``.
        """
        names = self._output_names(outputs)
        m, p, leds = self._prepare(measurements_gray, positions_mm, specular_leds)
        N = m.shape[0]
        n_spec = self.n_leds if leds is None else leds.size
        shapes = {"diffuse": ((N, self.n_groups), np.float32), "specular": ((N, n_spec), np.float32),
                  "expert": ((N,), np.int64), "gate": ((N,), np.float32)}
        out = {k: np.empty(*shapes[k]) for k in names}
        if N == 0:
            return out
        for rows, res in self.iter_chunks(m, p, chunk, names, leds, progress):
            for k in names:
                out[k][rows] = res[k]
        return out

    def _output_names(self, outputs):
        names = list(OUTPUTS if outputs is None else outputs)
        bad = [k for k in names if k not in OUTPUTS]
        if bad or not names:
            raise InputError(f"unknown outputs {bad}; valid outputs: {', '.join(OUTPUTS)}")
        return names

    @staticmethod
    def _chunk(chunk):
        if not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise InputError(f"chunk must be an integer >= 1, got {chunk}")
        return int(chunk)

    @staticmethod
    def _progress(progress, total):
        if progress is True:
            return Progress(total, "inference", unit="texels").__enter__(), True
        if progress is False or progress is None:
            return None, False
        if not hasattr(progress, "update"):
            raise InputError("progress must be a bool or an object with update(n)")
        return progress, False


# --------------------------------------------------------------------------- loading


def _check_interface(session, card, onnx_path):
    """The graph's inputs/outputs against docs/model-contract.md and the card; returns specular_leds support."""
    K, G, L = int(card["n_patterns"]), int(card["n_groups"]), int(card["n_leds"])
    inputs = {i.name: i for i in session.get_inputs()}
    want = {"measurements": ("tensor(float)", K)}
    if card["use_position"]:
        want["position"] = ("tensor(float)", 3)
    for name, (dtype, width) in want.items():
        i = inputs.get(name)
        if i is None:
            raise InputError(f"graph has no input '{name}' (inputs: {', '.join(inputs) or 'none'})", onnx_path)
        if i.type != dtype or len(i.shape) != 2 or _static_dim(i.shape[1]) not in (width, None):
            raise InputError(f"graph input '{name}' is {i.type} {i.shape}, expected {dtype} [N, {width}]", onnx_path)
    extra = set(inputs) - set(want) - {"specular_leds"}
    if extra:
        raise InputError(f"graph has unexpected inputs {sorted(extra)} (the card says use_position="
                         f"{str(card['use_position']).lower()})", onnx_path)
    # an input with a default initializer is listed by get_overridable_initializers, not get_inputs
    leds = {i.name: i for i in session.get_overridable_initializers()}.get("specular_leds", inputs.get("specular_leds"))
    if leds is not None and (leds.type != "tensor(int64)" or len(leds.shape) != 1):
        raise InputError(f"graph input 'specular_leds' is {leds.type} {leds.shape}, expected tensor(int64) [M]", onnx_path)
    outputs = {o.name: o for o in session.get_outputs()}
    widths = {"diffuse": G, "specular": L}
    for name in OUTPUTS:
        o = outputs.get(name)
        if o is None:
            raise InputError(f"graph has no output '{name}' (outputs: {', '.join(outputs) or 'none'})", onnx_path)
        rank = 2 if name in widths else 1
        if o.type != OUTPUT_TYPES[name] or len(o.shape) != rank or (
                rank == 2 and _static_dim(o.shape[1]) not in (widths[name], None)):
            expect = f"[N, {widths[name]}]" if rank == 2 else "[N]"
            raise InputError(f"graph output '{name}' is {o.type} {o.shape}, expected {OUTPUT_TYPES[name]} {expect}",
                             onnx_path)
    return leds is not None


def _check_metadata(session, card, onnx_path):
    meta = session.get_modelmeta().custom_metadata_map
    for key, value in (("device_fingerprint", card["device"]["fingerprint"]),
                       ("patterns_sha256", card["patterns"]["sha256"]),
                       ("n_patterns", str(card["n_patterns"])), ("n_experts", str(card["n_experts"]))):
        if key in meta and meta[key] != value:
            raise InputError(f"metadata {key} = {_short(meta[key])} disagrees with card.json ({_short(value)})", onnx_path)


def load_model(model_dir, threads: int = DEFAULT_THREADS, providers=None, spinning: bool = True,
               arena: bool = False) -> ModelPackage:
    """Open and validate a model package folder.

    Parameters
    ----------
    model_dir : path
        Folder with card.json, the ONNX file and the patterns file it names.
    threads : int
        ONNX Runtime intra-op threads (default 2).
    providers : list of str, optional
        Execution providers; default CUDA when available, then CPU.
    spinning : bool
        Allow ONNX Runtime's idle threads to spin (set False on a shared machine).
    arena : bool
        ONNX Runtime's CPU memory arena (off: ~3.4 GB peak at 16k rows instead of ~5.2 GB).

    Raises
    ------
    InputError
        One line naming the file: missing/invalid card, not an ONNX model, wrong
        graph inputs/outputs, a file whose sha256 differs from the card.
    """
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise InputError("model folder not found", model_dir)
    card_path = model_dir / CARD_FILE
    if not card_path.is_file():
        raise InputError(f"not a model package (no {CARD_FILE})", model_dir)
    card = read_json(card_path, "card")
    if card["patterns"]["count"] != card["n_patterns"]:
        raise InputError(f"patterns.count {card['patterns']['count']} differs from n_patterns {card['n_patterns']}",
                         card_path)
    for key in ("patterns", "onnx"):  # a name Path.is_file would answer with OSError ENAMETOOLONG
        too_long = path_too_long(os.fspath(model_dir / card[key]["file"]))
        if too_long:
            raise InputError(f"{key}.file: name '{shown_path(card[key]['file'])}' is too long for the file system "
                             f"({too_long})", card_path)
    pat_path = model_dir / card["patterns"]["file"]
    if not pat_path.is_file():
        raise InputError("patterns file named by card.json not found", pat_path)
    onnx_path = model_dir / card["onnx"]["file"]
    if not onnx_path.is_file():
        raise InputError("ONNX file named by card.json not found", onnx_path)
    if file_sha256(onnx_path) != card["onnx"]["sha256"]:
        raise InputError("file sha256 differs from card.json (model.onnx was changed or replaced)", onnx_path)
    patterns = load_patterns(pat_path, int(card["n_leds"]))
    if patterns.shape[0] != card["n_patterns"]:
        raise InputError(f"has {patterns.shape[0]} patterns, card.json says {card['n_patterns']}", pat_path)
    if patterns_sha256(patterns) != card["patterns"]["sha256"]:
        raise InputError("patterns sha256 differs from card.json", pat_path)
    session = open_session(onnx_path, threads=threads, providers=providers, spinning=spinning, arena=arena)
    leds = _check_interface(session, card, onnx_path)
    _check_metadata(session, card, onnx_path)
    return ModelPackage(path=model_dir, card=card, session=session, supports_specular_leds=leds)


def read_card(model_dir) -> dict:
    """card.json of a package, validated (no session opened)."""
    return read_json(Path(model_dir) / CARD_FILE, "card")

