"""Which LEDs carry the specular lobe of a texel: the LED subsets the fit runs on.

Per texel, from the specular lumitexel ``y`` (N, L) and ``v = y / max(y)``:

- the *core*: the brightest LED and its nearest neighbours on the device (by
  3D distance between LEDs, precomputed once per rig), ordered by distance:
  dense samples around the peak, whatever the lobe's width;
- the *spread*: a random subsample of the other LEDs with ``v > tau`` (the
  lobe's shoulder and tails), LED ``l`` drawn with probability proportional to
  ``sqrt(v_l) - v_l``, about ``k_spread`` of them.  For a GGX lobe
  ``v = (1 + x^2)^-2`` (``x`` the half-vector angle in units of alpha), and the
  Fisher information of one LED about the normal is ``~ x^2 / (1 + x^2)^2 =
  sqrt(v) - v``: largest on the shoulder (``v = 1/4``), falling off slowly in
  the tails.  Drawing by it keeps more information per LED than a uniform draw
  (measured: ~20 % lower normal error at 256 LEDs).
- :func:`lit_leds`: all LEDs with ``v > tau`` (up to a cap), for the optional
  polishing stage.

Each LED has a fixed pseudo-random priority ``u_l`` in [0, 1); LED ``l`` is
picked when ``u_l < score_l * k / sum(score)``, so subsets of different sizes
are nested (coarse within fine) and the choice is deterministic.  Everything is
vectorised over texels (a few passes over the L values and one ``flatnonzero``);
no per-texel sort.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..physics.lumitexel import Rig

PRIORITY_SEED = 20240611  # fixed LED priorities: the selection is reproducible


@dataclass(frozen=True)
class LedTables:
    """Per-rig tables of the selection.

    Attributes
    ----------
    neighbours : (L, k) int32, for each LED the k nearest LEDs (itself first), by distance in mm
    priority : (L,) float64 in [0, 1), the spread priorities
    """

    neighbours: np.ndarray
    priority: np.ndarray

    @classmethod
    def build(cls, rig: Rig, k: int) -> "LedTables":
        from scipy.spatial import cKDTree

        pos = np.asarray(rig.led_positions_mm, np.float64)
        k = min(int(k), pos.shape[0])
        _, nb = cKDTree(pos).query(pos, k=k)
        nb = np.asarray(nb, np.int32).reshape(pos.shape[0], k)
        priority = np.random.default_rng(PRIORITY_SEED).random(pos.shape[0])
        return cls(neighbours=nb, priority=priority)


@dataclass
class Selection:
    """LED subsets per texel: ``index`` (N, K) int and ``valid`` (N, K) bool (padding is invalid)."""

    index: np.ndarray
    valid: np.ndarray


def _slots(N, r, c, k, fill):
    """Scatter the (row-sorted) picks ``(r, c)`` into (N, k) slots; unfilled slots get ``fill``, invalid.

    Returns the slots, their validity and which picks were kept (at most k per row).
    """
    counts = np.bincount(r, minlength=N)
    start = np.cumsum(counts) - counts
    slot = np.arange(r.size) - start[r]
    keep = slot < k
    idx = np.repeat(fill[:, None], k, axis=1)
    valid = np.zeros((N, k), bool)
    idx[r[keep], slot[keep]] = c[keep]
    valid[r[keep], slot[keep]] = True
    return idx, valid, keep


def select_leds(y: np.ndarray, tables: LedTables, k_core: int, k_spread: tuple[int, ...], tau: float):
    """Nested LED subsets per texel, one per entry of ``k_spread``.

    Parameters
    ----------
    y : (N, L) specular lumitexel, device units (non-negative)
    tables : :class:`LedTables` of the rig
    k_core : LEDs around the peak (at most ``tables.neighbours.shape[1]``)
    k_spread : target sizes of the spread subsets, ascending (coarse, ..., fine)
    tau : candidate threshold relative to the texel's maximum, e.g. 1e-3

    Returns
    -------
    list of :class:`Selection`, one per ``k_spread`` entry; subset ``i`` has
    ``k_core + k_spread[i]`` slots, the core first (nearest the peak first).  A
    texel with fewer candidates than ``k_spread[i]`` gets them all and invalid
    padding.
    """
    N, L = y.shape
    rows = np.arange(N)
    peak = np.argmax(y, axis=1)
    ymax = y[rows, peak]
    k_core = min(int(k_core), tables.neighbours.shape[1])
    core = tables.neighbours[peak, :k_core]  # (N, k_core)
    v = y * (1 / np.maximum(ymax, 1e-30)).astype(y.dtype)[:, None]  # value relative to the peak, in [0, 1]
    score = np.sqrt(v)
    score -= v  # sqrt(v) - v: the normal's Fisher information per LED of a GGX lobe (see module docstring)
    score[v <= tau] = 0
    score[rows[:, None], core] = 0
    total = np.maximum(score.sum(axis=1, dtype=np.float64), 1e-30)
    prio = tables.priority.astype(np.float32)
    p = [(int(k) / total).astype(np.float32) for k in k_spread]
    # the largest subset in one pass over (N, L); the smaller ones are its kept picks with lower priority
    pick = np.less(prio[None, :], score * p[-1][:, None])
    r, c = np.divmod(np.flatnonzero(pick), L)  # row-major, as np.nonzero but much faster
    out = [None] * len(k_spread)
    for i in range(len(k_spread) - 1, -1, -1):  # largest first: each smaller subset is taken from the kept picks
        keep = prio[c] < score[r, c] * p[i][r]
        r, c = r[keep], c[keep]
        spread, sval, kept = _slots(N, r, c, int(k_spread[i]), peak)
        r, c = r[kept], c[kept]
        out[i] = Selection(
            index=np.concatenate([core, spread], axis=1),
            valid=np.concatenate([np.ones((N, k_core), bool), sval], axis=1),
        )
    return out


def lit_leds(y: np.ndarray, tables: LedTables, tau: float, cap: int, sizes=(256, 512, 1024, 2048, 4096, 8192, 16384)):
    """All LEDs with ``v > tau`` per texel (at most ``cap``, a uniform subsample beyond), grouped by count.

    Returns
    -------
    list of ``(texels, Selection)``: the texel indices (into ``y``) of one bucket
    and their LEDs, padded to the bucket's size (the smallest of ``sizes`` that
    holds them, or ``cap``).
    """
    N, L = y.shape
    ymax = np.max(y, axis=1)
    lit = y > (tau * ymax)[:, None].astype(y.dtype)
    count = np.add.reduce(lit.view(np.uint8), axis=1, dtype=np.int64)
    over = count > cap
    if over.any():
        prio = tables.priority.astype(np.float32)
        p = (cap / np.maximum(count, 1)).astype(np.float32)
        thin = np.less(prio[None, :], p[:, None])
        lit[over] &= thin[over]
        count = np.add.reduce(lit.view(np.uint8), axis=1, dtype=np.int64)
    r, c = np.divmod(np.flatnonzero(lit), L)
    peak = np.argmax(y, axis=1)
    limits = np.array(sorted({int(min(s, cap)) for s in sizes} | {int(cap)}))
    bucket = np.minimum(np.searchsorted(limits, count), limits.size - 1)  # smallest size that holds the count
    rowpos = np.zeros(N, np.int64)
    out = []
    for b in np.unique(bucket):
        texels = np.nonzero(bucket == b)[0]
        rowpos[texels] = np.arange(texels.size)
        m = bucket[r] == b
        idx, valid, _ = _slots(texels.size, rowpos[r[m]], c[m], int(limits[b]), peak[texels])
        out.append((texels, Selection(index=idx, valid=valid)))
    return out
