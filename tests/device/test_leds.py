"""The device's LED neighbour tables (svbrdf_tool.device.leds): nearest LEDs, the coarse subset, windows, the cache."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from svbrdf_tool.device import load_device
from svbrdf_tool.device.leds import CORE_NEIGHBOURS, LedTables, farthest_point_subset, led_tables


@pytest.fixture(scope="module")
def positions():
    return load_device("builtin:lightstage-12288").led_positions_mm.astype(np.float32)


def test_farthest_point_subset_is_deterministic_and_spread():
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (2000, 3))
    a, b = farthest_point_subset(p, 100), farthest_point_subset(p, 100)
    assert np.array_equal(a, b) and a.size == 100 and np.unique(a).size == 100
    nn = cKDTree(p[a]).query(p[a], k=2)[0][:, 1]
    rand = rng.choice(2000, 100, replace=False)
    nn_rand = cKDTree(p[rand]).query(p[rand], k=2)[0][:, 1]
    assert nn.min() > 2 * nn_rand.min()  # a farthest-point sample has no near-duplicates
    assert farthest_point_subset(p, 5000).size == 2000


@pytest.mark.slow
def test_neighbour_table_is_sorted_by_distance(positions):
    tables = LedTables.build(positions, 9)
    pos = np.asarray(positions, float)
    d = np.linalg.norm(pos[tables.neighbours] - pos[:, None], axis=-1)
    assert np.all(tables.neighbours[:, 0] == np.arange(pos.shape[0]))
    assert np.all(np.diff(d, axis=1) >= -1e-9)
    # on the 10 mm grid of a panel, the 8 nearest others are at 10 and 14.1 mm
    interior = d[:, 8] < 15
    assert interior.mean() > 0.9


@pytest.mark.slow
def test_candidates_are_the_coarse_subset_and_a_window_around_the_peak(positions):
    tables = LedTables.build(positions, 48)
    pos = np.asarray(positions, float)
    assert tables.coarse.size == 12288 // 16
    assert 30 < tables.coarse_spacing_mm < 45  # the 10 mm grid thinned 16x: ~4 pitches apart
    peak = np.array([660, 4096, 12287])
    cand = tables.candidates(peak)
    for row, led in enumerate(peak):
        d = np.linalg.norm(pos - pos[led], axis=1)
        near = d <= tables.window.radius_mm
        expect = near.copy()
        expect[tables.coarse] = True
        np.testing.assert_array_equal(cand[row], expect)
        assert np.isin(tables.neighbours[led], np.flatnonzero(near)).all()  # the core lies inside the window


def test_windows_list_every_led_within_the_radius():
    p = np.random.default_rng(1).uniform(0, 100, (300, 3))
    w = LedTables.build(p, 4).window
    row, led = w.gather(np.array([5, 17]))
    for r, centre in enumerate((5, 17)):
        want = np.flatnonzero(np.linalg.norm(p - p[centre], axis=1) <= w.radius_mm)
        assert list(led[row == r]) == list(want)  # ascending, itself included
    assert w.radius_mm > 0


@pytest.mark.slow
def test_tables_are_cached_per_layout_and_k(positions):
    a = led_tables(positions)
    assert a.neighbours.shape[1] == CORE_NEIGHBOURS
    assert led_tables(np.array(positions, np.float64)) is a  # the same layout, whatever the dtype
    assert led_tables(positions, 9) is not a and led_tables(positions, 9).neighbours.shape[1] == 9
    moved = positions.copy()
    moved[0, 0] += 1
    assert led_tables(moved) is not a
