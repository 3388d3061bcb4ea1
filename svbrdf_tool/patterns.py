"""Lighting patterns files (docs/design.md sections 3-4).

A patterns file is a ``.npy`` of float32 (#, L) with values in [0, 1] on the
8-bit grid (multiples of 1/255), one row per physical capture.  Its identity is
:func:`patterns_sha256`: the sha256 of the canonical array content (the
float32 C-order little-endian bytes), so it does not depend on how the ``.npy``
header was written.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from .errors import InputError

LEVELS = 255
MAX_PATTERNS = 1024


def quantize(patterns: np.ndarray) -> np.ndarray:
    """Clip to [0, 1] and round to the 8-bit grid; float32."""
    return (np.round(np.clip(np.asarray(patterns, np.float64), 0, 1) * LEVELS) / LEVELS).astype(np.float32)


def patterns_sha256(patterns: np.ndarray) -> str:
    """sha256 of the float32 C-order little-endian content of a (#, L) pattern matrix."""
    a = np.ascontiguousarray(np.asarray(patterns, dtype="<f4"))
    return hashlib.sha256(a.tobytes()).hexdigest()


def load_patterns(path: str | os.PathLike, n_leds: int | None = None) -> np.ndarray:
    """Read and check a patterns file; returns float32 (#, L).

    Refused: not a .npy, object arrays, not 2-D, NaN/Inf, values outside [0, 1]
    or off the 8-bit grid, a width other than ``n_leds``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("patterns file not found", path)
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)  # header only: refuse huge shapes early
    except Exception:
        raise InputError("not a .npy array file", path) from None
    if len(shape) != 2:
        raise InputError(f"patterns must be a 2-D (#, L) array, got shape {shape}", path)
    if shape[0] < 1 or shape[0] > MAX_PATTERNS or shape[1] < 1 or shape[1] > 100_000:
        raise InputError(f"patterns shape {shape} is outside (1..{MAX_PATTERNS}, 1..100000)", path)
    if dtype.kind != "f":
        raise InputError(f"patterns must be floating point, got {dtype}", path)
    try:
        p = np.load(path, allow_pickle=False)
    except Exception as e:
        raise InputError(f"cannot read patterns ({e})", path) from None
    p = np.asarray(p)
    if not np.all(np.isfinite(p)):
        raise InputError("patterns hold NaN or Inf", path)
    if p.min() < 0 or p.max() > 1:
        raise InputError(f"pattern values must lie in [0, 1], found [{p.min():.4g}, {p.max():.4g}]", path)
    if np.abs(p * LEVELS - np.round(p * LEVELS)).max() > 1e-3:
        raise InputError("pattern values are not on the 8-bit grid (multiples of 1/255)", path)
    if n_leds is not None and p.shape[1] != n_leds:
        raise InputError(f"patterns have {p.shape[1]} columns but the device has {n_leds} LEDs", path)
    return quantize(p)


def save_patterns(path: str | os.PathLike, patterns: np.ndarray) -> str:
    """Quantise and write a patterns file; returns its sha256."""
    q = quantize(patterns)
    np.save(path, q)
    return patterns_sha256(q)
