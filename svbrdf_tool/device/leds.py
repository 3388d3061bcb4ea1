"""Neighbour tables of the device's LEDs: which LEDs lie near which, by 3D distance (mm).

The GGX fit reads, per texel, the LEDs around the brightest one and lobe LEDs drawn
from a fixed coarse subset and a window around the peak
(:mod:`svbrdf_tool.fitting.leds` has the selection and why); sparse inference
decodes just those LEDs (:mod:`svbrdf_tool.inference.sparse`).  Both read the same
per-device tables, built here from the LED positions alone and cached per layout:

- for each LED, its ``k`` nearest LEDs (itself first), by distance;
- fixed pseudo-random priorities per LED (:data:`PRIORITY_SEED`: the fit's random
  subsample is reproducible);
- the coarse subset, ``L / COARSE_FRACTION`` LEDs of a farthest-point sample (one every
  ~37 mm on lightstage-12288), and its mean spacing;
- for each LED, the LEDs within :data:`WINDOW_SPACINGS` coarse spacings (74 mm there).

>>> t = led_tables(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [30.0, 0.0, 0.0]]), 2)
>>> t.neighbours.tolist()
[[0, 1], [1, 0], [2, 1]]
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

PRIORITY_SEED = 20240611  # fixed LED priorities: the selection is reproducible
COARSE_FRACTION = 16
"""The coarse subset holds ``L // COARSE_FRACTION`` LEDs (at least one)."""
WINDOW_SPACINGS = 2.0
"""Radius of the dense candidate window around the peak, in mean coarse-LED spacings."""
CORE_NEIGHBOURS = 48
"""Nearest LEDs listed per LED by default: the fit's fine core (``FitConfig.k_core_fine``), which
sparse inference must hold whole."""
CACHED_LAYOUTS = 4
"""LED layouts whose tables :func:`led_tables` keeps."""


def farthest_point_subset(positions: np.ndarray, n: int) -> np.ndarray:
    """``n`` indices of a farthest-point sample of ``positions`` (L, 3), deterministic (starts at index 0), sorted."""
    p = np.asarray(positions, np.float64)
    L = p.shape[0]
    n = int(min(max(n, 1), L))
    chosen = np.empty(n, np.int64)
    chosen[0] = 0
    d2 = np.sum((p - p[0]) ** 2, axis=1)
    for i in range(1, n):
        j = int(np.argmax(d2))
        chosen[i] = j
        np.minimum(d2, np.sum((p - p[j]) ** 2, axis=1), out=d2)
    return np.sort(chosen)


@dataclass(frozen=True)
class Windows:
    """For each LED, the LEDs within ``radius_mm`` of it (itself included), as CSR lists in ascending order."""

    ptr: np.ndarray
    idx: np.ndarray
    radius_mm: float

    @classmethod
    def build(cls, tree, positions: np.ndarray, radius_mm: float) -> "Windows":
        """The windows of ``positions`` (L, 3), mm, with ``tree`` a ``scipy.spatial.cKDTree`` of them."""
        lists = tree.query_ball_point(positions, radius_mm, return_sorted=True)  # ascending LEDs per list
        lengths = np.fromiter((len(x) for x in lists), np.int64, len(lists))
        ptr = np.zeros(len(lists) + 1, np.int64)
        np.cumsum(lengths, out=ptr[1:])
        idx = np.fromiter((i for x in lists for i in x), np.int32, int(ptr[-1]))
        return cls(ptr=ptr, idx=idx, radius_mm=float(radius_mm))

    def gather(self, leds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(row, led)`` pairs: every LED of the windows of ``leds`` (M,), ``row`` the position in ``leds``."""
        leds = np.asarray(leds, np.int64)
        start, stop = self.ptr[leds], self.ptr[leds + 1]
        lengths = stop - start
        row = np.repeat(np.arange(leds.size), lengths)
        offset = np.arange(row.size) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        return row, self.idx[np.repeat(start, lengths) + offset]


@dataclass(frozen=True)
class LedTables:
    """Per-rig tables of the selection.

    Attributes
    ----------
    neighbours : (L, k) int32, for each LED the k nearest LEDs (itself first), by distance in mm
    priority : (L,) float64 in [0, 1), the spread priorities
    coarse : (C,) int64 sorted, the coarse candidate subset (farthest-point sample)
    coarse_spacing_mm : mean distance of a coarse LED to its nearest coarse neighbour
    window : :class:`Windows` of radius ``WINDOW_SPACINGS * coarse_spacing_mm``, the dense candidates
    """

    neighbours: np.ndarray
    priority: np.ndarray
    coarse: np.ndarray
    coarse_spacing_mm: float
    window: Windows

    @property
    def n_leds(self) -> int:
        return int(self.neighbours.shape[0])

    @classmethod
    def build(cls, led_positions_mm: np.ndarray, k: int) -> "LedTables":
        """The tables of LEDs at ``led_positions_mm`` (L, 3), mm, with ``k`` neighbours per LED (at most L)."""
        pos = np.asarray(led_positions_mm, np.float64)
        L = pos.shape[0]
        k = min(int(k), L)
        tree = cKDTree(pos)
        _, nb = tree.query(pos, k=k)
        nb = np.asarray(nb, np.int32).reshape(L, k)
        priority = np.random.default_rng(PRIORITY_SEED).random(L)
        coarse = farthest_point_subset(pos, max(1, L // COARSE_FRACTION))
        spacing = float(np.mean(cKDTree(pos[coarse]).query(pos[coarse], k=2)[0][:, 1])) if coarse.size > 1 else 0.0
        window = Windows.build(tree, pos, WINDOW_SPACINGS * spacing)
        return cls(neighbours=nb, priority=priority, coarse=coarse, coarse_spacing_mm=spacing, window=window)

    def window_mask(self, peak: np.ndarray) -> np.ndarray:
        """(N, L) bool: the LEDs within the window of each texel's brightest LED ``peak`` (N,)."""
        mask = np.zeros((peak.size, self.n_leds), bool)
        row, led = self.window.gather(peak)
        mask[row, led] = True
        return mask

    def candidates(self, peak: np.ndarray) -> np.ndarray:
        """(N, L) bool: the spread's candidate LEDs of texels whose brightest LED is ``peak`` (N,)."""
        cand = self.window_mask(peak)
        cand[:, self.coarse] = True
        return cand


_LOCK = threading.Lock()
_CACHE: "OrderedDict[tuple, LedTables]" = OrderedDict()  # (layout hash, k) -> tables, last used last


def led_tables(led_positions_mm: np.ndarray, k: int = CORE_NEIGHBOURS) -> LedTables:
    """The :class:`LedTables` of LEDs at ``led_positions_mm`` (L, 3), mm, with ``k`` neighbours per LED.

    Cached per layout (the positions' content) and ``k``, the last :data:`CACHED_LAYOUTS`
    kept: building takes ~1 s at 12,288 LEDs.  Thread-safe.
    """
    pos = np.ascontiguousarray(led_positions_mm, np.float64)
    key = (hashlib.sha1(pos.tobytes()).hexdigest(), int(k))
    with _LOCK:
        tables = _CACHE.get(key)
        if tables is None:
            tables = _CACHE[key] = LedTables.build(pos, int(k))
            layouts = list(dict.fromkeys(h for h, _ in _CACHE))
            for old in layouts[: max(len(layouts) - CACHED_LAYOUTS, 0)]:
                for kk in [kk for kk in _CACHE if kk[0] == old]:
                    del _CACHE[kk]
        _CACHE.move_to_end(key)
    return tables
