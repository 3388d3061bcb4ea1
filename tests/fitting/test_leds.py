"""LED selection: the core around the peak, nested spread subsets of the lobe, deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.device.leds import LedTables
from svbrdf_tool.fitting.leds import lit_leds, select_leds
from svbrdf_tool.fitting.synthetic import render
from svbrdf_tool.physics.sampling import random_materials


@pytest.mark.slow
@pytest.mark.parametrize("restrict", [False, True], ids=["all-leds", "coarse-window"])
def test_subsets_are_nested_cover_the_lobe_and_are_deterministic(rig32, rig64, restrict):
    p = random_materials(40, seed=21)
    _, spec = render(rig64, p)
    tables = LedTables.build(rig32.led_positions_mm, 48)
    tau = 1e-3
    coarse, fine = select_leds(spec, tables, 48, (64, 256), tau, restrict=restrict)
    again = select_leds(spec, tables, 48, (64, 256), tau, restrict=restrict)
    np.testing.assert_array_equal(fine.index, again[1].index)
    rows = np.arange(40)
    peak = np.argmax(spec, axis=1)
    # the core starts at the brightest LED and is its nearest neighbours
    assert np.all(coarse.index[:, 0] == peak)
    np.testing.assert_array_equal(coarse.index[:, :48], tables.neighbours[peak])
    assert coarse.valid[:, :48].all()
    for i in rows:
        c = set(coarse.index[i, 48:][coarse.valid[i, 48:]])
        f = set(fine.index[i, 48:][fine.valid[i, 48:]])
        assert c <= f  # nested
        assert not (f & set(coarse.index[i, :48]))  # the spread excludes the core
        allowed = tables.candidates(peak[i:i + 1])[0] if restrict else True
        cand = np.flatnonzero((spec[i] > tau * spec[i].max()) & allowed)
        assert f <= set(cand)  # spread LEDs carry the lobe, among the candidates
        n_cand = len(set(cand) - set(coarse.index[i, :48]))
        assert len(f) <= min(n_cand, 256)
        if restrict:  # the coarse LEDs outside the window stand for their neighbours (score x L / coarse size) and
            continue  # thin the window's picks by a draw-dependent factor: the exact picks are checked against the
            # dense definition (test_restricted_selection_matches_its_dense_definition)
        if n_cand <= 64:
            assert len(f) == n_cand  # a small lobe is taken whole
        else:  # a larger one is subsampled (LED l kept with probability min(1, k score_l / sum score))
            assert 0.5 * min(n_cand, 256) <= len(f)


def _dense_restricted_picks(y, tables, k_core, k, tau):
    """The restricted spread's definition on all LEDs at once (the reference): per-row picks as sets."""
    N, L = y.shape
    peak = np.argmax(y, axis=1)
    v = y / np.maximum(y[np.arange(N), peak], 1e-30)[:, None]
    score = (np.sqrt(v) - v).astype(np.float64)
    score[v <= tau] = 0
    window = tables.window_mask(peak)
    score[~tables.candidates(peak)] = 0
    tail = np.zeros_like(window)
    tail[:, tables.coarse] = ~window[:, tables.coarse]
    score[tail] *= L / tables.coarse.size
    score[np.arange(N)[:, None], tables.neighbours[peak, :k_core]] = 0
    p = k / np.maximum(score.sum(axis=1), 1e-30)
    pick = tables.priority[None, :] < score * p[:, None]
    return [set(np.flatnonzero(row)) for row in pick]


@pytest.mark.slow
def test_restricted_selection_matches_its_dense_definition(rig32, rig64):
    """select_leds(restrict=True) scores only each row's candidates; the picks are those of the definition."""
    p = random_materials(60, seed=23, max_tilt_deg=60.0)
    _, spec = render(rig64, p)
    spec = spec.astype(np.float32)
    spec[-1] = 0  # a texel without a lobe
    spec[-1, 5] = 1.0
    tables = LedTables.build(rig32.led_positions_mm, 48)
    k, tau = 512, 1e-3  # k larger than most candidate sets: most rows keep every pick, so the sets compare whole
    (fine,) = select_leds(spec, tables, 16, (k,), tau, restrict=True)
    want = _dense_restricted_picks(spec, tables, 16, k, tau)
    compared = 0
    for i in range(spec.shape[0]):
        got = set(fine.index[i, 16:][fine.valid[i, 16:]])
        if len(want[i]) <= k:
            assert got == want[i], i
            compared += 1
        else:
            assert got <= want[i] and len(got) == k
    assert compared > 30
    window = tables.window_mask(np.argmax(spec, axis=1))
    tail_picks = sum(len([c for c in w if not window[i, c]]) for i, w in enumerate(want))
    assert tail_picks > 0  # broad lobes: coarse LEDs outside the window are among the picks


@pytest.mark.slow
def test_lit_leds_takes_every_led_above_the_threshold(rig32, rig64):
    p = random_materials(30, seed=22)
    _, spec = render(rig64, p)
    tables = LedTables.build(rig32.led_positions_mm, 8)
    buckets = lit_leds(spec, tables, 1e-4, cap=2000, sizes=(64, 512))
    seen = np.concatenate([t for t, _ in buckets])
    assert sorted(seen) == list(range(30))
    for texels, sel in buckets:
        for j, i in enumerate(texels):
            lit = set(np.flatnonzero(spec[i] > 1e-4 * spec[i].max()))
            got = set(sel.index[j][sel.valid[j]])
            if len(lit) <= 2000:
                assert got == lit
            else:  # capped: a subsample of about the cap
                assert got <= lit and 1500 < len(got) <= 2000
