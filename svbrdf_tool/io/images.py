"""Image I/O through OpenImageIO.

Pitfalls of the OpenImageIO wheel handled here: EXR sorts channels by name, so channels
are looked up by name; ``ImageInput.open`` returns ``None`` on failure; PNGs of
data must be tagged Raw so no sRGB chunk is written.  Every failure raises
:class:`~svbrdf_tool.errors.InputError` naming the file.

The writers take an array, or a :class:`RowImage` that makes a block of rows when it is due:
that one is converted and handed to OpenImageIO a block at a time (``ImageOutput.write_scanlines``),
so an image larger than memory is never held whole (:func:`_write`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from ..errors import InputError, OutputError

MAX_PIXELS = 1 << 28
"""Most values (width x height x channels) of an image read: 2^28 float32 values are 1 GiB, an
RGB frame of about 9,460 x 9,460; headers claiming more are refused before any pixel is allocated."""
MAX_CHANNELS = 16
"""Most channels of an image read: the tool reads RGB(A) frames and maps, single-channel masks."""
_STDERR_LOCK = threading.Lock()
"""Held while file descriptor 2 points elsewhere (:func:`_c_stderr_held`): two threads swapping it at once
could leave it on a deleted temporary file."""


def _oiio():
    import OpenImageIO as oiio  # loads its plugins (~0.3 s): only when an image is read or written

    return oiio


@contextlib.contextmanager
def _c_stderr_held(path):
    """Hold back what C libraries print on file descriptor 2 while reading ``path`` (PNG data only).

    libpng prints its own ``libpng error: ...`` line before OpenImageIO reports
    the failure, which would put a second line beside our one-line error.  The
    text is kept in a temporary file and replayed to stderr if the read
    succeeds; if it fails, the InputError raised says the same thing.  A file is
    PNG data by its name or its first bytes (a PNG under another name reaches
    libpng too); other formats are read untouched.  File descriptor 2 belongs to
    the whole process, so one thread at a time holds it (:data:`_STDERR_LOCK`):
    PNG reads of concurrent threads take turns.
    """
    if not os.path.isfile(path):  # refused by _open; opening a FIFO to look would wait forever
        yield
        return
    try:
        with open(path, "rb") as f:
            png = f.read(8) == b"\x89PNG\r\n\x1a\n" or Path(path).suffix.lower() == ".png"
    except OSError:
        png = False
    if not png:
        yield
        return
    with _STDERR_LOCK:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError):
            saved = None
        if saved is None:
            yield
            return
        with _fd2_held(saved):
            yield


@contextlib.contextmanager
def _fd2_held(saved: int):
    """Point file descriptor 2 at a temporary file; put ``saved`` back after, replaying the text on success."""
    ok = False
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                held.seek(0)
                text = held.read()
                if text:
                    sys.stderr.write(text.decode("utf-8", "replace"))


def _open(path):
    """An open ``ImageInput`` of the regular file ``path`` whose header passed :func:`_check_spec`."""
    oiio = _oiio()
    path = os.fspath(path)
    if not os.path.isfile(path):  # also keeps FIFOs and devices away from the readers
        raise InputError("file not found" if not os.path.exists(path) else "not a regular file", path)
    try:
        inp = oiio.ImageInput.open(path)
    except Exception as e:  # OpenImageIO raising instead of returning None
        raise InputError(f"cannot open image ({type(e).__name__}: {e})", path) from None
    if inp is None:
        raise InputError(f"cannot open image ({_first_line(oiio.geterror, 'unreadable or corrupt')})", path)
    try:
        _check_spec(inp.spec(), path)
    except BaseException:
        inp.close()
        raise
    return inp


def _first_line(geterror, default: str) -> str:
    """The first line of an OpenImageIO error message; it may quote bytes of the file that are not UTF-8, which
    the binding cannot decode (a corrupt EXR channel name: found by tests/production/test_fuzz.py)."""
    try:
        msg = (geterror() or "").strip()
    except UnicodeDecodeError:
        return f"{default}; its error message is not UTF-8 text"
    return msg.splitlines()[0] if msg else default


def _check_spec(spec, path) -> None:
    """Refuse a header with no pixels, absurd sizes or channel counts, or a 3-D (volume) image."""
    w, h, c, depth = spec.width, spec.height, spec.nchannels, spec.depth
    if w < 1 or h < 1:
        raise InputError(f"image header says {w}x{h}: width and height must be at least 1", path)
    if not 1 <= c <= MAX_CHANNELS:
        raise InputError(f"image header says {c} channels; expected 1 to {MAX_CHANNELS}", path)
    if depth != 1:
        raise InputError(f"image header says depth {depth}: a volume image, expected a flat 2-D one", path)
    if w * h * c > MAX_PIXELS:
        raise InputError(f"image header says {w}x{h}x{c}, above the limit of {MAX_PIXELS} values; refused before "
                         "reading", path)


def image_spec(path) -> tuple[int, int, int, str]:
    """``(width, height, channels, format)`` of an image without reading the pixels (header checked)."""
    with _c_stderr_held(path):
        inp = _open(path)
        try:
            spec = inp.spec()
            return spec.width, spec.height, spec.nchannels, str(spec.format)
        finally:
            inp.close()


def read_image(path, channels: int | None = None, dtype: str = "float") -> np.ndarray:
    """Read an image as (H, W, C) float32 (or uint16 with ``dtype="uint16"``).

    EXR channels are picked by name (R, G, B[, A] or Y); 16-bit integer files are
    returned normalised to [0, 1] for ``dtype="float"``.  With ``channels=3`` a
    one-channel image is broadcast to RGB and an alpha channel dropped.
    """
    path = os.fspath(path)
    with _c_stderr_held(path):
        inp = _open(path)
        try:
            spec = inp.spec()
            try:
                names = list(spec.channelnames)
            except UnicodeDecodeError:
                raise InputError("channel names are not UTF-8 text (corrupt header)", path) from None
            try:
                data = inp.read_image(0, 0, 0, spec.nchannels, "uint16" if dtype == "uint16" else "float")
            except Exception as e:  # OpenImageIO raising instead of returning None
                raise InputError(f"cannot read pixels ({type(e).__name__}: {e})", path) from None
            if data is None:
                raise InputError(f"cannot read pixels ({_first_line(inp.geterror, 'truncated or corrupt')})", path)
        finally:
            inp.close()
    data = np.asarray(data)
    if data.size != spec.height * spec.width * spec.nchannels:
        raise InputError(f"cannot read pixels (got {data.size} values for a {spec.width}x{spec.height}x"
                         f"{spec.nchannels} header)", path)
    data = data.reshape(spec.height, spec.width, spec.nchannels)
    if channels is None:
        return data
    wanted = ["R", "G", "B", "A"][:channels] if channels > 1 else ["Y"]
    idx = []
    for c, name in enumerate(wanted):
        if name in names:
            idx.append(names.index(name))
        elif len(names) == 1:
            idx.append(0)
        elif c < len(names) and not any(n in names for n in ("R", "G", "B")):
            idx.append(c)
        else:
            raise InputError(f"image has channels {','.join(names)}; expected {','.join(wanted)}", path)
    return np.ascontiguousarray(data[..., idx])


class RowImage:
    """An (H, W) or (H, W, C) image made a block of rows at a time: ``image[r0:r1]`` is ``read(slice(r0, r1))``.

    The writers below take one wherever they take an array, so that an image larger than memory
    (a map read from a reconstruction's chunk store, a preview computed from it) is written
    without being held whole.
    """

    def __init__(self, shape, read):
        self.shape = tuple(int(v) for v in shape)
        self.ndim = len(self.shape)
        self._read = read

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows: slice) -> np.ndarray:
        lo, hi, step = rows.indices(self.shape[0])
        if step != 1:
            raise IndexError(f"a {type(self).__name__} is read by contiguous blocks of rows")
        return np.asarray(self._read(slice(lo, max(lo, hi))))

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self[:], dtype)

    @classmethod
    def mapped(cls, image, f) -> "RowImage":
        """``f`` applied to ``image`` (an array or anything with a ``shape`` read by rows) a block of rows at a time;
        ``f`` maps (n, W, ...) rows to (n, W, ...) rows and must work on any number of them."""
        shape = np.shape(f(np.asarray(image[0:1])))[1:]
        return cls((image.shape[0],) + shape, lambda rows: f(np.asarray(image[rows])))


WRITE_BLOCK_VALUES = 1 << 22
"""Values of a :class:`RowImage` (width x channels x rows) made and handed to OpenImageIO at once: 16 MB of float32."""


def _write(path, image, fmt: str, attrs: dict, channel_names=None, convert=None):
    """Write ``image`` ((H, W) or (H, W, C)), converted to the file's pixel type by ``convert``.

    An array is written in one call, as it is held whole anyway; anything else with a ``shape``
    whose ``image[r0:r1]`` gives rows (a :class:`RowImage`, a map read from a chunk store) is
    made, converted and written a block of rows at a time (``ImageOutput.write_scanlines``).
    The files are the same bytes either way, but for PNGs with an alpha channel, whose pixels
    OpenImageIO's PNG writer encodes differently when they come in blocks (the same pixels).
    """
    oiio = _oiio()
    path = Path(path)
    whole = isinstance(image, np.ndarray) or not hasattr(image, "shape")
    if whole:
        image = np.asarray(image)
        image = np.ascontiguousarray(image if convert is None else convert(image))
    h, w = image.shape[:2]
    c = image.shape[2] if len(image.shape) == 3 else 1
    spec = oiio.ImageSpec(w, h, c, fmt)
    if channel_names is None:
        channel_names = {1: ["Y"], 2: ["R", "G"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}[c]
    spec.channelnames = tuple(channel_names)
    spec.attribute("DateTime", "")  # no timestamp (OIIO adds one to EXR/TIFF): same pixels, same bytes
    for k, v in attrs.items():
        spec.attribute(k, v)
    out = oiio.ImageOutput.create(os.fspath(path))
    if out is None or not out.open(os.fspath(path), spec):
        raise OutputError(f"cannot write image ({(oiio.geterror() or 'unknown error').strip()})", path)
    try:
        if whole:
            ok = out.write_image(image.reshape(h, w, c))
        else:
            step = max(1, WRITE_BLOCK_VALUES // (w * c))
            for r0 in range(0, h, step):
                block = image[r0:r0 + step]
                block = np.ascontiguousarray(block if convert is None else convert(block)).reshape(-1, w, c)
                ok = out.write_scanlines(r0, r0 + block.shape[0], 0, block)
                if not ok:
                    break
    finally:
        out.close()
    if not ok:
        raise OutputError(f"cannot write image ({(out.geterror() or 'unknown error').strip()})", path)
    return path


def write_exr(path, image, half: bool = False, channel_names=None) -> Path:
    """Write a linear EXR (zip, lossless), float32 or half, from an array or a :class:`RowImage`."""
    return _write(path, image, "half" if half else "float", {"compression": "zip"}, channel_names,
                  lambda block: np.asarray(block, np.float32))


QUANTISE_BLOCK_VALUES = 1 << 20
"""Values converted at once by :func:`_quantised` (its float64 temporaries stay a few MB at any size)."""


def _quantised(array01, dtype, srgb: bool = False) -> np.ndarray:
    """``round(clip(x, 0, 1) * max)`` as ``dtype`` (sRGB-encoded first with ``srgb``), a block of rows at a time:
    the same values as the whole array at once, without its float64 temporaries."""
    a = np.asarray(array01)
    top = np.iinfo(dtype).max
    convert = lambda x: np.round((srgb_encode(x) if srgb else np.clip(np.asarray(x, np.float64), 0, 1)) * top)
    if a.ndim == 0 or a.size <= QUANTISE_BLOCK_VALUES:
        return convert(a).astype(dtype)
    out = np.empty(a.shape, dtype)
    rows = max(1, QUANTISE_BLOCK_VALUES // (a.size // a.shape[0]))
    for r in range(0, a.shape[0], rows):
        out[r:r + rows] = convert(a[r:r + rows])
    return out


def write_png16(path, image01) -> Path:
    """Write a 16-bit linear PNG (data texture) from values in [0, 1] (an array or a :class:`RowImage`), tagged Raw."""
    return _write(path, image01, "uint16", {"oiio:ColorSpace": "Raw"}, convert=lambda b: _quantised(b, np.uint16))


def write_tiff16(path, image01) -> Path:
    """Write a 16-bit linear TIFF (capture frame) from values in [0, 1] (an array or a :class:`RowImage`)."""
    return _write(path, image01, "uint16", {"oiio:ColorSpace": "Raw", "compression": "zip"},
                  convert=lambda b: _quantised(b, np.uint16))


def write_png_codes(path, codes: np.ndarray, srgb: bool) -> Path:
    """Write integer codes (uint8 or uint16, (H, W) or (H, W, C)) as a PNG exactly as they are, tagged sRGB or Raw:
    the file :func:`write_png8` / :func:`write_png16` write for the values ``codes / max``, without their float
    temporaries (material textures)."""
    codes = np.asarray(codes)
    fmt = {np.dtype(np.uint8): "uint8", np.dtype(np.uint16): "uint16"}.get(codes.dtype)
    if fmt is None:
        raise TypeError(f"PNG codes must be uint8 or uint16, not {codes.dtype}")
    return _write(path, codes, fmt, {"oiio:ColorSpace": "sRGB" if srgb else "Raw"})


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] to sRGB-encoded [0, 1] (IEC 61966-2-1)."""
    x = np.clip(np.asarray(linear, np.float64), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def write_png8(path, image01, srgb: bool = True) -> Path:
    """Write an 8-bit PNG from an array or a :class:`RowImage`; ``srgb=True`` encodes linear values to sRGB
    (previews, baseColor)."""
    return _write(path, image01, "uint8", {"oiio:ColorSpace": "sRGB" if srgb else "Raw"},
                  convert=lambda b: _quantised(b, np.uint8, srgb))
