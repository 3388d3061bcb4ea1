"""Which LEDs carry the specular lobe of a texel: the LED subsets the fit runs on.

Per texel, from the specular lumitexel ``y`` (N, L) and ``v = y / max(y)``:

- the *core*: the brightest LED and its nearest neighbours on the device (by
  3D distance between LEDs, the device's tables: :mod:`svbrdf_tool.device.leds`),
  ordered by distance: dense samples around the peak, whatever the lobe's width;
- the *spread*: a random subsample of the other *candidate* LEDs with ``v > tau``
  (the lobe's shoulder and tails), LED ``l`` drawn with probability proportional to
  ``sqrt(v_l) - v_l``, about ``k_spread`` of them.  For a GGX lobe
  ``v = (1 + x^2)^-2`` (``x`` the half-vector angle in units of alpha), and the
  Fisher information of one LED about the normal is ``~ x^2 / (1 + x^2)^2 =
  sqrt(v) - v``: largest on the shoulder (``v = 1/4``), falling off slowly in
  the tails.  Drawing by it keeps more information per LED than a uniform draw
  (measured: ~20 % lower normal error at 256 LEDs).
- :func:`lit_leds`: all LEDs with ``v > tau`` (up to a cap), for the optional
  polishing stage.

With ``restrict`` (``FitConfig(candidates="coarse-window")``, what the pipeline
uses with its sparse inference) the spread is drawn only from a fixed *coarse*
subset of the device (``L / 16`` LEDs, a farthest-point sample: one every ~37 mm
on lightstage-12288) and every LED within
:data:`~svbrdf_tool.device.leds.WINDOW_SPACINGS` coarse spacings of the peak (74 mm
there): dense where the lobe is, sparse in its tails.  A coarse
LED outside the window stands for the ``L / C`` LEDs around it, so its score is
multiplied by ``L / C``: the picks then spread over the lobe as they would over
all LEDs (without that factor the fit leaned on the window and the normals of
the shipped network's lumitexels were 1.2 degrees worse; with it, within the
run-to-run spread, docs/performance.md).  The LEDs one texel's fit reads are then
known from its peak alone, so a pipeline need not decode the others
(:mod:`svbrdf_tool.inference.sparse`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..device.leds import LedTables

SELECT_BLOCK_VALUES = 1 << 18
"""Values of ``y`` per block of rows in :func:`select_leds` (1 MB of float32 per temporary; measured fastest of 16 k - 8 M)."""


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


def _restricted_scores(yb, pk, tables: LedTables, coarse_pos, k_core: int, tau: float):
    """The spread scores of one block of rows on its candidates only (``restrict``).

    The candidates of a row are the window of its peak ``pk`` and the coarse LEDs (a
    window holds ~160 LEDs and the coarse subset L/16 on lightstage-12288: ~930 of
    12,288), so this reads ~8 % of the values the dense scores would.  Returns the
    window's scores as pairs ``(wr, wl, ws)`` (row-major, ascending LEDs per row) and the
    coarse LEDs' scores as an (n, C) array, zero where the coarse LED lies in the row's
    window (its score is among the pairs).  Every score is that of the dense definition
    (same float32 operations).
    """
    n, L = yb.shape
    rows = np.arange(n)
    inv = (1 / np.maximum(yb[rows, pk], 1e-30)).astype(yb.dtype)

    def scores(v):  # v relative to the peak, in [0, 1]
        sc = np.sqrt(v)
        sc -= v
        sc[v <= tau] = 0
        return sc

    wr, wl = tables.window.gather(pk)
    wkey = wr * L + wl
    ws = scores(np.take(yb, wkey) * inv[wr])
    cs = scores(yb[:, tables.coarse] * inv[:, None])
    cs *= np.float32(tables.n_leds / tables.coarse.size)  # a coarse LED outside the window stands for those around it
    cj = coarse_pos[wl]
    inside = cj >= 0
    cs[wr[inside], cj[inside]] = 0
    # no spread picks in the core
    nb = tables.neighbours[pk, :k_core]
    cn = coarse_pos[nb]
    cs[np.nonzero(cn >= 0)[0], cn[cn >= 0]] = 0
    core = (rows[:, None] * L + nb).ravel()
    at = np.minimum(np.searchsorted(wkey, core), wkey.size - 1)  # every window holds its own peak: never empty
    ws[at[wkey[at] == core]] = 0
    return wr, wl, ws, cs


def select_leds(y: np.ndarray, tables: LedTables, k_core: int, k_spread: tuple[int, ...], tau: float,
                restrict: bool = False):
    """Nested LED subsets per texel, one per entry of ``k_spread``.

    Parameters
    ----------
    y : (N, L) specular lumitexel, device units (non-negative)
    tables : :class:`LedTables` of the rig
    k_core : LEDs around the peak (at most ``tables.neighbours.shape[1]``)
    k_spread : target sizes of the spread subsets, ascending (coarse, ..., fine)
    tau : candidate threshold relative to the texel's maximum, e.g. 1e-3
    restrict : draw the spread only from the coarse subset and the window around the
        peak (:meth:`LedTables.candidates`), not from every LED

    Returns
    -------
    list of :class:`Selection`, one per ``k_spread`` entry; subset ``i`` has
    ``k_core + k_spread[i]`` slots, the core first (nearest the peak first).  A
    texel with fewer candidates than ``k_spread[i]`` gets them all and invalid
    padding.
    """
    N, L = y.shape
    k_core = min(int(k_core), tables.neighbours.shape[1])
    prio = tables.priority.astype(np.float32)
    peak = np.empty(N, np.int64)
    p = [np.empty(N, np.float32) for _ in k_spread]
    picks_r, picks_c, picks_s = [], [], []
    if restrict:
        coarse_pos = np.full(L, -1, np.int64)  # position of each LED in tables.coarse, -1 if not coarse
        coarse_pos[tables.coarse] = np.arange(tables.coarse.size)
        coarse_prio = prio[tables.coarse][None, :]
    # rows in blocks whose (rows, L) temporaries stay in the CPU cache (measured 2-3x faster than whole chunks)
    step = max(1, SELECT_BLOCK_VALUES // max(L, 1))
    for s0 in range(0, N, step):
        yb = y[s0:s0 + step]
        n = yb.shape[0]
        rows = np.arange(n)
        pk = np.argmax(yb, axis=1)
        peak[s0:s0 + n] = pk
        if restrict:  # scores on each row's candidates only (tests/fitting/test_leds.py: the dense definition's picks)
            wr, wl, ws, cs = _restricted_scores(yb, pk, tables, coarse_pos, k_core, tau)
            total = np.bincount(wr, weights=ws, minlength=n) + cs.sum(axis=1, dtype=np.float64)
            total = np.maximum(total, 1e-30)
            for pi, k in zip(p, k_spread):
                pi[s0:s0 + n] = (int(k) / total).astype(np.float32)
            pw = np.flatnonzero(np.less(prio[wl], ws * p[-1][s0:s0 + n][wr]))
            cr, cj = np.divmod(np.flatnonzero(np.less(coarse_prio, cs * p[-1][s0:s0 + n, None])), cs.shape[1])
            r = np.concatenate([wr[pw], cr])
            c = np.concatenate([wl[pw], tables.coarse[cj]])
            sc = np.concatenate([ws[pw], cs[cr, cj]])
            order = np.argsort(r * L + c, kind="stable")  # row-major, as the dense form
            picks_r.append(r[order] + s0)
            picks_c.append(c[order])
            picks_s.append(sc[order])
            continue
        v = yb * (1 / np.maximum(yb[rows, pk], 1e-30)).astype(y.dtype)[:, None]  # relative to the peak, in [0, 1]
        score = np.sqrt(v)
        score -= v  # sqrt(v) - v: the normal's Fisher information per LED of a GGX lobe (see module docstring)
        score[v <= tau] = 0
        score[rows[:, None], tables.neighbours[pk, :k_core]] = 0
        total = np.maximum(score.sum(axis=1, dtype=np.float64), 1e-30)
        for pi, k in zip(p, k_spread):
            pi[s0:s0 + n] = (int(k) / total).astype(np.float32)
        # the largest subset in one pass; the smaller ones are its kept picks with lower priority
        pick = np.less(prio[None, :], score * p[-1][s0:s0 + n, None])
        r, c = np.divmod(np.flatnonzero(pick), L)  # row-major, as np.nonzero but much faster
        picks_r.append(r + s0)
        picks_c.append(c)
        picks_s.append(score[r, c])
    core = tables.neighbours[peak, :k_core]  # (N, k_core)
    r, c, sc = np.concatenate(picks_r), np.concatenate(picks_c), np.concatenate(picks_s)
    out = [None] * len(k_spread)
    for i in range(len(k_spread) - 1, -1, -1):  # largest first: each smaller subset is taken from the kept picks
        keep = prio[c] < sc * p[i][r]
        r, c, sc = r[keep], c[keep], sc[keep]
        spread, sval, kept = _slots(N, r, c, int(k_spread[i]), peak)
        r, c, sc = r[kept], c[kept], sc[kept]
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
