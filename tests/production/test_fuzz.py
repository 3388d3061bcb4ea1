"""Fuzz campaign: mutated inputs through the console entry point (docs/production.md, "Fuzzing").

Each target starts from a small valid input and hypothesis breaks it:

- a scan folder (``tests/capture/_synth.py``: lightstage-mini, 256 x 256 camera, 2 captures
  of 2 16-bit TIFFs, the second again as a held-out capture in ``meta.holdout``; also a
  variant with its own device.json + .npz), run through ``svbrdf-tool validate --capture 0``
  or ``--holdout 0``;
- a device.json with inline LED arrays, and one with its .npz (``device-info``, half the time
  with ``--save``: the saved file loads as the device printed, or nothing is written);
- the shipped model's card.json and patterns.npy, and its ONNX graph (one copy per run,
  linked from each case; a mutation writes the damaged head of it) (``reconstruct --model``);
- an SVBRDF maps folder with svbrdf.json (``compare``, ``relight``, ``export-gltf``);
- an earlier batch output's report.json (``batch``, resuming);
- a training config (``load_config``: the CLI would start training on a valid one).

The mutations: values replaced by any JSON value, type swaps, edge and huge numbers
(2^64, NaN, 1e400, 5000 digits), nesting up to 100,000 deep, duplicate keys, odd unicode
(lone surrogates, NUL, BOMs, UTF-16 and Latin-1 text), paths with ``..``, absolute and
Windows paths, names and paths too long for the file system, bit flips, cuts and inserted
bytes in text, images, .npy, .npz and ONNX files,
crafted TIFF headers (absurd sizes, channel counts, bit depths), and files or folders
replaced by symlinks (out of the folder, to /dev/zero, dangling, a loop), FIFOs or folders.

Every case runs ``svbrdf_tool.cli.main([...])`` in this process under file-descriptor
capture (what C libraries print counts) and must end with exit status 0, or 2 with
exactly one stderr line ``error: ...`` (batch: also 1, with one ``failed`` line per
scan); never a traceback, ``internal error``, ``out of memory``, a Python warning (pytest
keeps them off stderr; a user would see them) or a hang (SIGALRM after
:data:`CASE_TIMEOUT_S`).  Every input file keeps its sha256 (symlinks their target).

Short run, in the normal suite: :data:`SHORT` examples per target, derandomized (the same
cases every run).  Long run (figures in docs/production.md): random batches, not shrunk,
until SVBRDF_FUZZ_EXAMPLES cases per target or each target's equal share of
SVBRDF_FUZZ_MINUTES of wall time; it prints, per target, the cases begun, how many ran to
the end and with which exit status::

    SVBRDF_FUZZ_EXAMPLES=2000 SVBRDF_FUZZ_MINUTES=60 nice -n 15 python3 -m pytest -q tests/production/test_fuzz.py
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import signal
import stat
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from svbrdf_tool.cli import main
from svbrdf_tool.errors import InputError
from svbrdf_tool.schema import read_json

from capture._synth import tiff_header, write_scan  # tests/ is on sys.path (pytest prepend import mode)
from ._util import json_get, json_paths, json_set
from .test_device_properties import small_device_doc

REPO = Path(__file__).resolve().parents[2]
SHIPPED_MODEL = REPO / "models" / "default"
LONG = int(os.environ.get("SVBRDF_FUZZ_EXAMPLES") or 0)
SHORT = {"scan": 30, "device": 25, "card": 12, "maps": 20, "batch": 6, "config": 25}
TARGET_BUDGET_S = float(os.environ.get("SVBRDF_FUZZ_MINUTES") or 0) * 60 / len(SHORT)
"""Long run: wall-clock seconds per target (0: no limit)."""
CASES: dict[str, int] = {}
"""Cases begun per target in this process (the long run prints them): hypothesis stops some while they draw
(a draw beyond its data budget), before the command runs."""
ENDS: dict[str, dict[int, int]] = {}
"""Per target, how many cases ran to the end with each exit status (the long run prints them)."""
CASE_TIMEOUT_S = 60
"""A case that has not ended after this long counts as hung (a blocking read of a FIFO, say)."""


def campaign(target: str, case, capfd, bases) -> None:
    """Run ``case(capfd, bases, data)`` under hypothesis: the short run's SHORT[target] examples, derandomized; or
    the long run: random batches of 2 x SHORT[target] examples, not shrunk (a failure is reported as found, with
    its blob), until SVBRDF_FUZZ_EXAMPLES cases or the target's share of SVBRDF_FUZZ_MINUTES."""
    def run(n: int, long: bool) -> None:
        phases = [Phase.explicit, Phase.generate] if long else list(Phase)
        settings(max_examples=n, deadline=None, derandomize=not long, database=None, print_blob=True, phases=phases,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                        HealthCheck.large_base_example])(given(data=st.data())(case))(capfd, bases)

    if not LONG:
        run(SHORT[target], long=False)
        return
    t0 = time.monotonic()
    while CASES.get(target, 0) < LONG and not (TARGET_BUDGET_S and time.monotonic() - t0 > TARGET_BUDGET_S):
        run(min(2 * SHORT[target], LONG - CASES.get(target, 0)), long=True)
    with capfd.disabled():
        ends = ENDS.get(target, {})
        ran = sum(ends.values())
        print(f"\nfuzz {target}: {CASES.get(target, 0)} cases begun in {time.monotonic() - t0:.0f} s, {ran} ran to the "
              f"end ({', '.join(f'{n} exit {code}' for code, n in sorted(ends.items()))}), "
              f"{CASES.get(target, 0) - ran} stopped by hypothesis while drawing; none failed", flush=True)


_RUNNING: list[str | None] = [None]
"""The target of the case now running (its end is counted under it)."""


def count_case(target: str) -> None:
    CASES[target] = CASES.get(target, 0) + 1
    _RUNNING[0] = target


def count_end(code: int) -> None:
    if _RUNNING[0] is not None:
        ends = ENDS.setdefault(_RUNNING[0], {})
        ends[code] = ends.get(code, 0) + 1


# ------------------------------------------------------------------ running a case
def digest(*roots) -> dict:
    """{path: sha256} of every file under ``roots``; symlinks as their target text (never followed), FIFOs by mode."""
    out = {}
    for root in map(os.fspath, roots):
        for dirpath, dirnames, filenames in os.walk(root):  # symlinked folders are listed, not entered
            for name in dirnames + filenames:
                p = os.path.join(dirpath, name)
                mode = os.lstat(p).st_mode
                if stat.S_ISLNK(mode):
                    out[p] = "link:" + os.readlink(p)
                elif stat.S_ISREG(mode):
                    with open(p, "rb") as f:
                        out[p] = hashlib.sha256(f.read()).hexdigest()
                else:
                    out[p] = f"mode {stat.S_IFMT(mode):o}"
    return out


class Hung(Exception):
    pass


def _alarm(signum, frame):
    raise Hung(f"no end after {CASE_TIMEOUT_S} s")


def run_case(capfd, args, inputs, batch: bool = False) -> tuple[int, str, str]:
    """``svbrdf-tool ARGS``; checks the end (see the module docstring) and that ``inputs`` are unchanged."""
    before = digest(*inputs)
    capfd.readouterr()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(CASE_TIMEOUT_S)
    try:
        with warnings.catch_warnings(record=True) as caught:  # what the console would print on stderr
            warnings.simplefilter("always")
            main([os.fspath(a) for a in args])
        code = 0
    except SystemExit as e:
        code = 0 if e.code is None else e.code
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    out, err = capfd.readouterr()
    assert not caught, "a warning on stderr: " + "; ".join(f"{w.filename}:{w.lineno}: {w.category.__name__}: "
                                                          f"{w.message}" for w in caught)
    for bad in ("Traceback", "internal error", "out of memory"):
        assert bad not in err, err
    lines = err.strip().splitlines()
    if batch and code in (0, 1):
        assert all(line.startswith(("done ", "skipped ", "failed ")) for line in lines), err
    elif code != 0:
        assert code == 2, f"exit status {code}: {err!r}"
        assert len(lines) == 1 and lines[0].startswith("error: "), f"not one error line: {err!r}"
    assert digest(*inputs) == before, "an input file changed"
    count_end(code)
    return code, out, err


# ------------------------------------------------------------------ mutations
ODD_STRINGS = ["", "\x00", "\ud800", "\udfff", "\ud83d\ude00", "\u202e", "e\u0301", "\ufeff", "\uffff", "\n", "\\",
               "\u00fc" * 3, "a" * 10000, " ", "CON", "nul"]
PATH_STRINGS = ["../x", "../../etc/passwd", "/etc/passwd", "frames/../../x", "frames/../scan.json", "C:\\x",
                "\\\\srv\\share\\x", "frames/./p00_e0.tif", ".", "..", "frames", "frames/", "scan.json",
                "frames\\p00_e0.tif", "frames/p00_e0.tif\x00.png", "~/x", "frames//p00_e0.tif", "../outside/x",
                "/dev/zero", "/proc/self/mem", "device.json", "device.npz", "maps/normal.exr",
                "builtin:lightstage-mini",
                "builtin:", "builtin:../x", "patterns.npy", "model.onnx", "frames/" + "a" * 300,
                "\u00fc" * 200 + ".npy", "a" * 300 + ".onnx", "a/" * 2100]
EDGE_NUMBERS = [0, -0.0, -1, 1, 0.5, 1e308, -1e308, 5e-324, 1e-300, 2**31, 2**53 + 1, 2**63 - 1, -2**63, 2**64,
                10**30, True, False, None]
RAW_TOKENS = ["NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1e-400", "9" * 5000, "-0", "1E+308", "[]", "{}"]
DEPTHS = [10, 63, 64, 65, 1000, 100_000]
# no subnormal floats: ONNX Runtime's session.set_denormal_as_zero (svbrdf_tool/inference/session.py) leaves the
# thread that opened a session treating them as zero, and hypothesis refuses to draw them then
JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_subnormal=False) | st.text(max_size=12)
    | st.sampled_from(ODD_STRINGS + PATH_STRINGS),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=3),
    max_leaves=10,
)
KEYS = st.sampled_from(["format", "version", "extra", "file", "device", "\ud800", "", "a" * 1000, "__proto__"]) \
    | st.text(max_size=8)
BOMS = [b"\xef\xbb\xbf", b"\xff\xfe", b"\xfe\xff", b"\x00\x00\xfe\xff"]


def _raw(draw) -> str:
    if draw(st.booleans(), label="deep"):
        n = draw(st.sampled_from(DEPTHS), label="depth")
        return "[" * n + "]" * n if draw(st.booleans(), label="arrays") else '{"a":' * n + "0" + "}" * n
    return draw(st.sampled_from(RAW_TOKENS), label="token")


@st.composite
def json_bytes(draw, doc) -> bytes:
    """The JSON text of ``doc`` after 1-3 edits, optionally with its bytes damaged too."""
    doc = copy.deepcopy(doc)
    raws = {}  # placeholder string -> raw JSON text put in its place
    for _ in range(draw(st.integers(1, 3), label="edits")):
        path = draw(st.sampled_from(list(json_paths(doc))), label="path")
        node = json_get(doc, path)
        kind = draw(st.sampled_from(["any", "swap", "edge", "odd", "path", "raw", "delete", "add", "duplicate"]),
                    label="kind")
        if kind == "delete" and path:
            del json_get(doc, path[:-1])[path[-1]]
        elif kind == "add" and isinstance(node, dict):
            node[draw(KEYS, label="key")] = draw(JSON, label="value")
        elif kind in ("raw", "duplicate"):
            key = f"\x01raw{len(raws)}\x01"
            if kind == "duplicate" and isinstance(node, dict) and node:
                k = draw(st.sampled_from(sorted(node)), label="dup")
                raws[key] = json.dumps(node)[:-1] + f", {json.dumps(k)}: {json.dumps(draw(JSON, label='value'))}}}"
            else:
                raws[key] = _raw(draw)
            doc = json_set(doc, path, key)
        else:
            value = {
                "any": lambda: draw(JSON, label="value"),
                "swap": lambda: draw(st.sampled_from([str(node)[:50], [node], {"v": node}, None, True, 0, "", []]),
                                     label="swap"),
                "edge": lambda: draw(st.sampled_from(EDGE_NUMBERS), label="number"),
                "odd": lambda: draw(st.sampled_from(ODD_STRINGS), label="string"),
                "path": lambda: draw(st.sampled_from(PATH_STRINGS), label="path string"),
            }.get(kind, lambda: draw(JSON, label="value"))()
            doc = json_set(doc, path, value)
    text = json.dumps(doc, ensure_ascii=draw(st.booleans(), label="ascii"), indent=draw(st.sampled_from([None, 1])))
    for key in reversed(list(raws)):  # later placeholders may sit inside earlier raw texts
        text = text.replace(json.dumps(key), raws[key])
    data = text.encode("utf-8", "surrogatepass")  # a raw lone surrogate becomes bytes no UTF-8 decoder takes
    if draw(st.booleans(), label="damage bytes"):
        data = draw(damaged(data, text=True))
    return data


@st.composite
def damaged(draw, data: bytes, text: bool = False, header: int = 512) -> bytes:
    """``data`` with bits flipped (mostly in the first ``header`` bytes), cut, bytes inserted or overwritten, ..."""
    kinds = ["flip", "cut", "insert", "span", "empty", "append"] + (["bom", "encoding"] if text else [])
    kind = draw(st.sampled_from(kinds), label="damage")
    b = bytearray(data)
    n = len(b)

    def at():
        return draw(st.integers(0, max(min(header, n) - 1, 0)) | st.integers(0, max(n - 1, 0)), label="offset")

    if kind == "flip" and n:
        for _ in range(draw(st.integers(1, 8), label="flips")):
            b[at()] ^= 1 << draw(st.integers(0, 7), label="bit")
    elif kind == "cut" and n:
        b = b[:draw(st.integers(0, n - 1), label="cut at")]
    elif kind == "insert":
        i = at()
        b[i:i] = draw(st.binary(min_size=1, max_size=16), label="inserted")
    elif kind == "span" and n:
        i, k = at(), draw(st.integers(1, 64), label="span")
        b[i:i + k] = bytes([draw(st.sampled_from([0, 0xFF, 0x80]), label="fill")]) * len(b[i:i + k])
    elif kind == "empty":
        b = bytearray()
    elif kind == "append":
        b += draw(st.binary(min_size=1, max_size=64), label="appended")
    elif kind == "bom":
        b = bytearray(draw(st.sampled_from(BOMS), label="bom")) + b
    elif kind == "encoding":
        enc = draw(st.sampled_from(["utf-16", "utf-16-le", "utf-32", "latin-1"]), label="encoding")
        b = bytearray(bytes(data).decode("utf-8", "replace").encode(enc, "replace"))
    return bytes(b)


TIFF_SIZES = st.sampled_from([0, 1, 255, 256, 257, 65535, 65536, 2**31 - 1, 2**32 - 1]) | st.integers(0, 2**32 - 1)


@st.composite
def crafted_tiff(draw) -> bytes:
    """A TIFF header claiming any size, channel count, bit depth and sample format (16 bytes of pixels)."""
    return tiff_header(draw(TIFF_SIZES, label="width"), draw(TIFF_SIZES, label="height"),
                       draw(st.sampled_from([0, 1, 2, 3, 4, 5, 16, 17, 255, 65535]), label="channels"),
                       draw(st.sampled_from([0, 1, 8, 12, 16, 32, 64, 255]), label="bits"),
                       draw(st.sampled_from([0, 1, 2, 3, 4]), label="sample format"))


FS_KINDS = ["outside", "zero", "null", "dangling", "loop", "fifo", "folder", "root"]


def _fifos(folder, names):
    """The FIFOs among ``names`` (copying one would wait for a writer forever)."""
    return [n for n in names if stat.S_ISFIFO(os.lstat(os.path.join(folder, n)).st_mode)]


def replace_path(draw, path: Path, root: Path, outside: Path) -> None:
    """Replace the file or folder ``path`` by a symlink (out of ``root``, /dev/zero, dangling, ...), a FIFO or a
    folder."""
    kind = draw(st.sampled_from(FS_KINDS), label="replace by")
    if kind == "outside" and not path.is_symlink():  # the same content, out of the folder (FIFOs left out)
        if path.is_dir():
            shutil.copytree(path, outside / path.name, symlinks=True, ignore=_fifos)
        elif path.is_file():
            shutil.copy(path, outside / path.name)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
    if kind == "outside":
        path.symlink_to(outside / path.name)
    elif kind in ("zero", "null"):
        path.symlink_to(f"/dev/{kind}")
    elif kind == "dangling":
        path.symlink_to(root / "no-such-file")
    elif kind == "loop":
        path.symlink_to(path.name)
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "folder":
        path.mkdir()
    else:
        path.symlink_to(root)


def replace_one(data, candidates, root: Path, outside: Path) -> None:
    """Replace one of ``candidates`` that is still there (see :func:`replace_path`)."""
    target = data.draw(st.sampled_from(candidates), label="replaced")
    if target.exists() or target.is_symlink():
        replace_path(data.draw, target, root, outside)


def workspace(tmp_root: Path, base: Path, name: str) -> tuple[Path, Path, Path]:
    """A fresh folder holding a copy of ``base`` as ``name`` and an ``outside`` folder (targets of escaping links)."""
    ws = Path(tempfile.mkdtemp(dir=tmp_root))
    shutil.copytree(base, ws / name, symlinks=True)
    (ws / "outside").mkdir()
    return ws, ws / name, ws / "outside"


# ------------------------------------------------------------------ valid inputs
def _maps(d: Path, device: str | None = None) -> Path:
    from svbrdf_tool.svbrdf import SVBRDF

    r = 4
    z = np.zeros((r, r, 3), np.float32)
    n, t = z.copy(), z.copy()
    n[..., 2] = 1
    t[..., 0] = 1
    meta = {"device": device} if device else {}
    SVBRDF(diffuse_albedo=z + 0.5, specular_albedo=z + 0.1, normal=n, tangent=t,
           roughness=np.full((r, r, 2), 0.2, np.float32),
           mask=np.ones((r, r), bool), meta=meta).save(d, previews=False)
    return d


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    """The valid inputs every case starts from (never mutated themselves) and a folder for the cases."""
    from svbrdf_tool.device import load_device
    from svbrdf_tool.training.config import CONFIG_DIR

    root = tmp_path_factory.mktemp("fuzz")
    b = {"tmp": root / "cases"}
    b["tmp"].mkdir()
    doc = write_scan(root / "scan")
    doc["meta"] = {"holdout": {"patterns": dict(doc["patterns"]),  # capture 1 again, as a held-out one (validate)
                               "captures": [{"pattern": 1, "frames": doc["captures"][1]["frames"]}]}}
    (root / "scan" / "scan.json").write_text(json.dumps(doc, indent=1))
    b["scan"] = root / "scan"
    write_scan(root / "scan-device")
    load_device("builtin:lightstage-mini").save(root / "scan-device" / "device.json")  # + device.npz
    doc = json.loads((root / "scan-device" / "scan.json").read_text())
    doc["device"] = "device.json"
    (root / "scan-device" / "scan.json").write_text(json.dumps(doc, indent=1))
    b["scan-device"] = root / "scan-device"
    (root / "device").mkdir()
    (root / "device" / "device.json").write_text(json.dumps(small_device_doc(), indent=1))
    load_device("builtin:lightstage-mini").save(root / "device-npz" / "device.json")
    b["device"], b["device-npz"] = root / "device", root / "device-npz"
    (root / "model").mkdir()
    (root / "graph").mkdir()
    for name in ("card.json", "patterns.npy"):
        shutil.copy(SHIPPED_MODEL / name, root / "model" / name)
    # the 30 MB graph once, linked from each case's copy (the shipped model may be replaced while a long run goes on)
    b["graph"] = Path(shutil.copy(SHIPPED_MODEL / "model.onnx", root / "graph" / "model.onnx"))
    (root / "model" / "model.onnx").symlink_to(b["graph"])
    b["model"] = root / "model"
    b["recon"] = _maps(root / "recon", device="builtin:lightstage-mini")
    b["truth"] = _maps(root / "truth")
    earlier = _maps(root / "earlier" / "scan")  # an earlier batch output of the scan named "scan"
    outputs = sorted(str(p.relative_to(earlier)) for p in earlier.rglob("*") if p.is_file()) + ["report.json"]
    (earlier / "report.json").write_text(json.dumps({"format": "svbrdf-tool/report", "version": 1, "outputs": outputs}))
    b["earlier"] = earlier
    b["config"] = json.loads((CONFIG_DIR / "tiny.json").read_text())
    kept = [p for p in root.iterdir() if p != b["tmp"]]
    before = digest(*kept)
    yield b
    assert digest(*kept) == before, "a valid input every case starts from changed"
    try:  # IEEE subnormals back for later tests in this process (see JSON above)
        import torch

        torch.set_flush_denormal(False)
    except ImportError:
        pass


def test_controls(capfd, bases):
    """Each unmutated input ends as expected, so a case fails for its mutation alone."""
    b = bases
    for scan, which in (("scan", "--capture"), ("scan", "--holdout"), ("scan-device", "--capture")):
        code, _, _ = run_case(capfd, ["validate", b["recon"], b[scan], which, "0", "-q", "--downsample", "8",
                                      "--workers", "1"], [b["recon"], b[scan]])
        assert code == 0
    for d in ("device", "device-npz"):
        assert run_case(capfd, ["device-info", b[d] / "device.json"], [b[d]])[0] == 0
    assert run_case(capfd, ["compare", b["recon"], b["truth"]], [b["recon"], b["truth"]])[0] == 0
    code, _, err = run_case(capfd, ["reconstruct", "--model", b["model"], b["scan"], "-o", b["tmp"] / "never", "-q",
                                 "--resolution", "8", "--workers", "1"], [b["model"], b["scan"]])
    assert code == 2 and "device fingerprint" in err and not (b["tmp"] / "never").exists()  # the card loaded
    _, earlier, _ = workspace(b["tmp"], b["earlier"], "root/scan")  # the batch writes its summary beside it
    code, out, _ = run_case(capfd, ["batch", b["scan"], "-o", earlier.parent, "-q"], [earlier], batch=True)
    assert code == 0 and "1 skipped" in out, out


# ------------------------------------------------------------------ targets
def mutate_folder(data, root: Path, outside: Path, actions: dict) -> None:
    """1-2 mutations of the folder ``root``: each an action drawn from ``actions`` (name: (kind, files)), where a
    kind is ``json`` (:func:`json_bytes`), ``bytes`` (:func:`damaged`), ``tiff`` (:func:`crafted_tiff`) or a
    callable; plus ``fs``: any file or folder replaced (:func:`replace_path`)."""
    entries = sorted(root.rglob("*"))
    for _ in range(data.draw(st.integers(1, 2), label="mutations")):
        name = data.draw(st.sampled_from(sorted(actions) + ["fs"]), label="action")
        if name == "fs":
            replace_one(data, entries, root, outside)
            continue
        kind, files = actions[name]
        if callable(kind):  # it looks at what is there itself
            files = [f for f in files if os.path.lexists(f)]
        else:  # a regular file still: an earlier mutation may have replaced it
            files = [f for f in files if f.is_file() and not f.is_symlink()]
        if not files:
            continue
        f = data.draw(st.sampled_from(files), label=name)
        try:  # parsed by the tool's own loader: an earlier mutation may have made it deep, or broken it
            doc = read_json(f) if kind == "json" else None
        except InputError:  # then its bytes are damaged instead
            kind = "bytes"
        if kind == "json":
            f.write_bytes(data.draw(json_bytes(doc), label=f.name))
        elif kind == "bytes":
            f.write_bytes(data.draw(damaged(f.read_bytes()), label=f.name))
        elif kind == "tiff":
            f.write_bytes(data.draw(crafted_tiff(), label=f.name))
        else:
            kind(data, f)


def onnx_head(graph: Path):
    """An action of :func:`mutate_folder`: the file (or link) replaced by the first 4 KiB of ``graph``, damaged."""
    def act(data, f: Path) -> None:
        if not (f.is_symlink() or f.is_file()):  # an earlier mutation made it a folder or a FIFO
            return
        with open(graph, "rb") as src:
            head = src.read(4096)
        f.unlink()
        f.write_bytes(data.draw(damaged(head), label="onnx"))
    return act


def fresh_copy(data, bases, target: str, of: list[str], name: str) -> tuple[Path, Path, Path]:
    """A case of ``target`` begins: a fresh :func:`workspace` holding a copy of one of the inputs ``of``."""
    count_case(target)
    base = of[0] if len(of) == 1 else data.draw(st.sampled_from(of), label="base")
    return workspace(bases["tmp"], bases[base], name)


def run_and_clear(capfd, ws: Path, args, inputs, batch: bool = False, then=None) -> None:
    """:func:`run_case` (``ws/outside`` counts as an input too), ``then(exit status, stdout)`` if given, then ``ws``
    removed."""
    code, out, _ = run_case(capfd, args, [*inputs, ws / "outside"], batch=batch)
    if then is not None:
        then(code, out)
    shutil.rmtree(ws)


@pytest.mark.slow
def test_fuzz_scan_folder(capfd, bases):
    """``validate`` of a mutated scan: manifest, frames, crafted TIFF headers, patterns, device files, symlinks."""
    campaign("scan", _scan_case, capfd, bases)


def _scan_case(capfd, bases, data):
    ws, scan, outside = fresh_copy(data, bases, "scan", ["scan", "scan-device"], "scan")
    frames = sorted(scan.glob("frames/*.tif"))
    mutate_folder(data, scan, outside, {
        "manifest": ("json", [scan / "scan.json"]), "manifest again": ("json", [scan / "scan.json"]),
        "device.json": ("json", [scan / "device.json"]), "frame": ("bytes", frames), "tiff": ("tiff", frames),
        "arrays": ("bytes", [scan / "patterns.npy", scan / "device.npz"]),
    })
    which = data.draw(st.sampled_from(["--capture", "--holdout"]), label="photo")
    run_and_clear(capfd, ws, ["validate", bases["recon"], scan, which, "0", "-q", "--downsample", "8",
                              "--workers", "1"], [scan, bases["recon"]])


@pytest.mark.slow
def test_fuzz_device_file(capfd, bases):
    """``device-info [--save]`` of a mutated device.json (inline arrays, or beside its .npz), or of a replaced file."""
    campaign("device", _device_case, capfd, bases)


def _device_case(capfd, bases, data):
    ws, d, outside = fresh_copy(data, bases, "device", ["device", "device-npz"], "dev")
    mutate_folder(data, d, outside, {"json": ("json", [d / "device.json"]), "json again": ("json", [d / "device.json"]),
                                     "npz": ("bytes", [d / "device.npz"])})
    saved = ws / "saved" / "device.json"
    save = data.draw(st.booleans(), label="--save")

    def saved_whole_or_not_at_all(code, out):  # --save: the device as printed, or no file
        if not save:
            return
        if code == 0:
            from svbrdf_tool.device import load_device

            assert load_device(saved).fingerprint == json.loads(out)["fingerprint"]
        else:
            assert not saved.parent.exists() or os.listdir(saved.parent) == []

    run_and_clear(capfd, ws, ["device-info", d / "device.json", *(["--save", saved] if save else [])], [d],
                  then=saved_whole_or_not_at_all)


@pytest.mark.slow
def test_fuzz_model_card(capfd, bases):
    """``reconstruct --model`` with a mutated card.json or patterns.npy, a replaced ONNX: refused, nothing written."""
    campaign("card", _card_case, capfd, bases)


def _card_case(capfd, bases, data):
    ws, model, outside = fresh_copy(data, bases, "card", ["model"], "model")
    mutate_folder(data, model, outside, {
        "card": ("json", [model / "card.json"]), "card again": ("json", [model / "card.json"]),
        "patterns": ("bytes", [model / "patterns.npy"]), "onnx": (onnx_head(bases["graph"]), [model / "model.onnx"]),
    })
    out = ws / "out"

    def nothing_written(code, _):  # the scan is not the shipped model's device: a valid model is refused too
        assert code == 2 and not out.exists() and not [p for p in os.listdir(ws) if ".tmp-" in p]

    run_and_clear(capfd, ws, ["reconstruct", "--model", model, bases["scan"], "-o", out, "-q", "--resolution", "8",
                              "--workers", "1"], [model, bases["scan"]], then=nothing_written)


@pytest.mark.slow
def test_fuzz_maps_folder(capfd, bases):
    """``compare``, ``relight`` or ``export-gltf`` of a maps folder with a mutated svbrdf.json, map image or symlink."""
    campaign("maps", _maps_case, capfd, bases)


def _maps_case(capfd, bases, data):
    ws, recon, outside = fresh_copy(data, bases, "maps", ["recon"], "recon")
    images = sorted(recon.glob("maps/*"))
    mutate_folder(data, recon, outside, {"json": ("json", [recon / "svbrdf.json"]),
                                         "json again": ("json", [recon / "svbrdf.json"]),
                                         "image": ("bytes", images), "tiff": ("tiff", images)})
    args = data.draw(st.sampled_from([
        ["compare", recon, bases["truth"]],
        ["relight", recon, "--led", "0", "-o", ws / "relit.exr", "--camera-scale", "0.05", "--workers", "1", "-q"],
        ["export-gltf", recon, "-o", ws / "material.gltf"],
    ]), label="command")
    run_and_clear(capfd, ws, args, [recon, bases["truth"]])


@pytest.mark.slow
def test_fuzz_batch_resume(capfd, bases):
    """``batch`` over an earlier output whose report.json (or a file it lists) is mutated: skipped or redone, the
    earlier folder untouched either way (the redo fails: the scan is not the shipped model's device)."""
    campaign("batch", _batch_case, capfd, bases)


def _batch_case(capfd, bases, data):
    ws, earlier, outside = fresh_copy(data, bases, "batch", ["earlier"], "root/scan")
    mutate_folder(data, earlier, outside, {"report": ("json", [earlier / "report.json"]),
                                           "report again": ("json", [earlier / "report.json"])})
    run_and_clear(capfd, ws, ["batch", bases["scan"], "-o", ws / "root", "-q", "--resolution", "8", "--workers", "1"],
                  [earlier, bases["scan"]], batch=True)


def test_fuzz_training_config(capfd, bases):
    """``load_config`` of a mutated training config: a config or a one-line SvbrdfError (library level: the CLI
    would start training on a valid one)."""
    campaign("config", _config_case, capfd, bases)


def _config_case(capfd, bases, data):
    count_case("config")
    from svbrdf_tool.errors import SvbrdfError
    from svbrdf_tool.training.config import TrainConfig, load_config

    ws = Path(tempfile.mkdtemp(dir=bases["tmp"]))
    path = ws / "config.json"
    path.write_bytes(data.draw(json_bytes(bases["config"]), label="config.json"))
    try:
        assert isinstance(load_config(path), TrainConfig)
        count_end(0)
    except SvbrdfError as e:
        assert "\n" not in str(e) and str(path) in str(e), str(e)
        count_end(2)  # as the CLI would end
    shutil.rmtree(ws)


def test_training_config_nested_100000_deep_is_one_line(capfd, bases, tmp_path):
    cfg = tmp_path / "deep.json"
    cfg.write_text("[" * 100_000 + "]" * 100_000)
    run_case(capfd, ["train", "--config", cfg, "--out", tmp_path / "run", "--quiet"], [cfg])


@pytest.mark.parametrize("target", ["scan.json", "device.json", "card.json", "svbrdf.json"])
def test_nested_100000_deep_is_one_line(capfd, bases, target):
    """The case that started the campaign: 100,000 nested brackets gave ``internal error: RecursionError``."""
    base, name, args = {
        "scan.json": ("scan", "scan", lambda d: ["validate", bases["recon"], d, "--capture", "0", "-q"]),
        "device.json": ("device", "dev", lambda d: ["device-info", d / "device.json"]),
        "card.json": ("model", "model", lambda d: ["reconstruct", "--model", d, bases["scan"], "-o", d.parent / "out",
                                                   "-q"]),
        "svbrdf.json": ("recon", "recon", lambda d: ["compare", d, bases["truth"]]),
    }[target]
    ws, d, _ = workspace(bases["tmp"], bases[base], name)
    (d / target).write_text("[" * 100_000 + "]" * 100_000)
    code, _, err = run_case(capfd, args(d), [d])
    assert code == 2 and f"{target}: JSON nested deeper than 64 levels" in err, err
    shutil.rmtree(ws)


def _exr_channel_names_not_utf8(recon: Path) -> None:
    exr = recon / "maps" / "diffuse_albedo.exr"
    data = bytearray(exr.read_bytes())
    data[8:40] = b"\xff" * 32  # over "channels\0chlist\0...": OpenImageIO's error message quotes the bytes
    exr.write_bytes(bytes(data))


def _png_corrupt(path: Path) -> None:
    data = bytearray(path.read_bytes())
    i = data.index(b"IDAT") + 6
    data[i:i + 4] = b"\xff\xff\xff\xff"  # libpng prints its own line on fd 2, then OpenImageIO fails
    path.write_bytes(bytes(data))


def _png_bytes_named_exr(recon: Path) -> None:
    _png_corrupt(recon / "maps" / "mask.png")
    shutil.copy(recon / "maps" / "mask.png", recon / "maps" / "normal.exr")  # libpng reached by content


@pytest.mark.parametrize("what, breakage, fragment", [
    ("svbrdf.json sample_size_mm a string (was internal error: ValueError)",
     lambda r: (r / "svbrdf.json").write_text('{"format": "svbrdf-tool/svbrdf", "version": 1, "sample_size_mm": "x"}'),
     "sample_size_mm must be two numbers"),
    ("EXR channel names not UTF-8 (was internal error: UnicodeDecodeError)", _exr_channel_names_not_utf8,
     "diffuse_albedo.exr: cannot open image"),
    ("corrupt PNG mask (libpng's own stderr line made two lines)", lambda r: _png_corrupt(r / "maps" / "mask.png"),
     "mask.png: cannot read pixels"),
    ("corrupt PNG data in a .exr map", _png_bytes_named_exr, "normal.exr: cannot"),
    ("a map replaced by a FIFO (hung)", lambda r: ((r / "maps" / "tangent.exr").unlink(),
                                                   os.mkfifo(r / "maps" / "tangent.exr")), "not a regular file"),
])
def test_found_by_fuzzing_maps(capfd, bases, what, breakage, fragment):
    """What the campaign found in maps folders, fixed, kept as fixed cases: ``compare`` ends in one line."""
    ws, recon, _ = workspace(bases["tmp"], bases["recon"], "recon")
    breakage(recon)
    code, _, err = run_case(capfd, ["compare", recon, bases["truth"]], [recon])
    assert code == 2 and fragment in err, err
    shutil.rmtree(ws)


def test_found_by_fuzzing_npz_fifo(capfd, bases):
    """A FIFO in place of a device's LED arrays .npz hung ``device-info`` (np.load waited for a writer)."""
    ws, d, _ = workspace(bases["tmp"], bases["device-npz"], "dev")
    (d / "device.npz").unlink()
    os.mkfifo(d / "device.npz")
    code, _, err = run_case(capfd, ["device-info", d / "device.json"], [d])
    assert code == 2 and "device.npz: LED arrays file not found or not a regular file" in err, err
    shutil.rmtree(ws)


def test_found_by_fuzzing_newline_in_a_path(capfd, bases):
    """A device file naming its arrays ``"\\n"`` gave a two-line error: the path is now shown escaped."""
    ws, d, _ = workspace(bases["tmp"], bases["device-npz"], "dev")
    doc = json.loads((d / "device.json").read_text())
    doc["leds"]["arrays"] = "\n"
    (d / "device.json").write_text(json.dumps(doc))
    code, _, err = run_case(capfd, ["device-info", d / "device.json"], [d])
    assert code == 2 and "dev/\\n: LED arrays file not found" in err, err
    shutil.rmtree(ws)


@pytest.mark.parametrize("what", ["frame", "arrays", "card patterns", "maps device"])
def test_found_by_fuzzing_names_too_long(capfd, bases, what):
    """A path of 10,000 characters, or with a 300-character name, in an input file ended in ``internal error:
    OSError: [Errno 36] File name too long`` (``Path.exists`` and ``Path.is_file`` raise ENAMETOOLONG)."""
    base, name, file, edit, args, fragment = {
        "frame": ("scan", "scan", "scan.json", lambda doc: doc["captures"][1]["frames"][1].update(file="a" * 10_000),
                  lambda d: ["validate", bases["recon"], d, "--capture", "0", "-q"],
                  "scan.json: captures[1].frames[1]: path 'aaaa"),
        "arrays": ("device-npz", "dev", "device.json", lambda doc: doc["leds"].update(arrays="x/" + "a" * 300),
                   lambda d: ["device-info", d / "device.json"], "device.json: leds.arrays: path 'x/aaaa"),
        "card patterns": ("model", "model", "card.json",
                          lambda doc: doc["patterns"].update(file="\u00fc" * 200 + ".npy"),
                          lambda d: ["reconstruct", "--model", d, bases["scan"], "-o", d.parent / "out", "-q"],
                          "card.json: patterns.file: name '\u00fc\u00fc"),  # 404 bytes in 204 characters
        "maps device": ("recon", "recon", "svbrdf.json", lambda doc: doc.update(device="a" * 300),  # the default then
                        lambda d: ["relight", d, "--led", "0", "-o", d.parent / "relit.exr", "--camera-scale", "0.05",
                                   "--workers", "1", "-q"], None),
    }[what]
    ws, d, _ = workspace(bases["tmp"], bases[base], name)
    doc = json.loads((d / file).read_text())
    edit(doc)
    (d / file).write_text(json.dumps(doc))
    code, _, err = run_case(capfd, args(d), [d])
    if fragment is None:
        assert code == 0, err
    else:
        assert code == 2 and fragment in err and "is too long for the file system" in err, err
    shutil.rmtree(ws)


def _edit_scan_json(d: Path, fn) -> None:
    doc = json.loads((d / "scan.json").read_text())
    fn(doc)
    (d / "scan.json").write_text(json.dumps(doc))


def test_found_by_fuzzing_exposure_of_1e_300_s(capfd, bases):
    """An exposure of 1e-300 s passed the schema (> 0); the merge's float32 1/t overflowed: NaN radiance and two numpy
    RuntimeWarnings on stderr beside the error line."""
    ws, d, _ = workspace(bases["tmp"], bases["scan"], "scan")
    _edit_scan_json(d, lambda doc: doc["captures"][0]["frames"][0].update(exposure_s=1e-300))
    code, _, err = run_case(capfd, ["validate", bases["recon"], d, "--capture", "1", "-q", "--downsample", "8"], [d])
    assert code == 2 and "captures[0].frames[0].exposure_s: 1e-300 s is shorter than 1e-09 s" in err, err
    shutil.rmtree(ws)


@pytest.mark.parametrize("edit", [
    lambda h: h.update(captures=5),
    lambda h: h.update(patterns=["patterns.npy"]),
    lambda h: h["captures"][0].update(frames=3),
    lambda h: h["captures"][0]["frames"][0].update(exposure_s="x"),
    lambda h: h["captures"][0]["frames"][0].update(file=7),
    lambda h: h["captures"][0]["frames"][0].pop("file"),
], ids=["captures an int", "patterns a list", "frames an int", "exposure a string", "file a number", "no file"])
def test_malformed_holdout_is_one_line(capfd, bases, edit):
    """``validate --holdout`` reads meta.holdout, which no schema covers: each of these was an internal error."""
    ws, d, _ = workspace(bases["tmp"], bases["scan"], "scan")
    _edit_scan_json(d, lambda doc: edit(doc["meta"]["holdout"]))
    code, _, err = run_case(capfd, ["validate", bases["recon"], d, "--holdout", "0", "-q", "--downsample", "8"], [d])
    assert code == 2 and "scan.json: meta.holdout is malformed" in err, err
    shutil.rmtree(ws)
