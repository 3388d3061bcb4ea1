"""Sparse specular inference (svbrdf_tool.inference.sparse, ChunkProcessor.infer_sparse; reconstruct decodes sparsely unless --all-leds).

Tolerances: values on the evaluated LEDs are the same network outputs, but the graph
gathers the last layer's columns, and a row alone in its expert's batch within a block
runs a one-row product: both round differently in the last float32 bits, 1e-5 relative
to the row's peak (measured 4.8e-6 absolute at peaks ~1 on lightstage-12288).
"""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.device import load_device
from svbrdf_tool.inference.sparse import BLOCK, PROBE_STRIDE, plan_for, sparse_supported
from svbrdf_tool.physics import Rig

pytestmark = pytest.mark.slow  # every test here shares a fixture of several seconds (README.md, 'Tests and benchmarks')

VALUE_RTOL = 1e-5


@pytest.fixture(scope="module")
def big_plan():
    return plan_for(Rig.from_device(load_device("builtin:lightstage-12288")))


def test_block_leds_hold_what_the_fit_reads_around_each_probe_peak(big_plan):
    plan = big_plan
    t = plan.tables
    assert plan.coarse.size == 768
    assert plan.probe_window.radius_mm == pytest.approx(t.window.radius_mm + t.coarse_spacing_mm)
    leds = plan.block_leds(np.array([660, 660, 4096]))
    assert np.all(np.diff(leds) > 0)
    member = np.zeros(12288, bool)
    member[leds] = True
    assert member[plan.coarse].all()
    for peak in (660, 4096):  # a texel peaking at a probe's coarse peak passes the check
        assert member[t.neighbours[peak]].all()
        assert member[t.window.idx[t.window.ptr[peak]:t.window.ptr[peak + 1]]].all()
    assert plan_for(Rig.from_device(load_device("builtin:lightstage-12288"))) is plan  # cached per layout


def test_misses_flag_peaks_whose_leds_leave_the_set(big_plan):
    plan = big_plan
    leds = plan.block_leds(np.array([660]))
    values = np.zeros((3, leds.size), np.float32)
    values[0, np.searchsorted(leds, 660)] = 1.0  # peak at the probe's peak: everything the fit reads is inside
    w = plan.probe_window
    far = plan.coarse[~np.isin(plan.coarse, w.idx[w.ptr[660]:w.ptr[661]])][0]
    values[1, np.searchsorted(leds, far)] = 1.0  # a coarse LED alone: its window was not evaluated
    values[2] = 0.5
    values[2, np.searchsorted(leds, 660)] = 0.9
    assert plan.misses(leds, values).tolist() == [1]


def test_sparse_applies_only_with_the_input_and_enough_leds():
    class Net:
        supports_specular_leds = True

    assert sparse_supported(Net(), 12288) and sparse_supported(Net(), 768)
    assert not sparse_supported(Net(), 100)
    Net.supports_specular_leds = False
    assert not sparse_supported(Net(), 12288)


@pytest.fixture(scope="module")
def mini_inputs(tiny_model_dir, mini_scan_dir):
    from svbrdf_tool.capture import ingest
    from svbrdf_tool.inference import load_model
    from svbrdf_tool.physics import Rig

    net = load_model(tiny_model_dir, threads=2)
    m = ingest(mini_scan_dir, resolution=40, progress=False)
    keep = np.flatnonzero(m.mask.ravel())
    gray, pos = m.rgb.mean(-1), m.positions_mm
    if gray.shape[0] == m.mask.size:
        gray, pos = gray[keep], pos[keep]
    return net, Rig.from_device(m.device), gray, pos


def test_infer_sparse_matches_the_full_network(mini_inputs):
    from svbrdf_tool.chunks import ChunkProcessor

    net, rig, gray, pos = mini_inputs
    proc = ChunkProcessor(net, rig, np.zeros((net.n_patterns, net.n_leds)), net.n_experts, sparse=True)
    assert proc.plan is not None
    full = proc.infer(gray, pos)
    out, sample, stats = proc.infer_sparse(gray, pos)
    for k in ("expert", "gate"):  # the gating runs on every row of each call: the same values
        assert np.array_equal(out[k], full[k]), k
    # a row alone in its expert's batch within a block runs the decoder as a one-row product (another kernel)
    d_scale = full["diffuse"].max(axis=1, keepdims=True)
    assert np.all(np.abs(out["diffuse"] - full["diffuse"]) <= VALUE_RTOL * d_scale)
    y, ref = out["specular"], full["specular"]
    peak = ref.max(axis=1, keepdims=True)
    on = y != 0
    assert np.all(np.abs(y - ref)[on] <= VALUE_RTOL * np.broadcast_to(peak, y.shape)[on])
    # every texel: what the restricted fit reads around its brightest LED was evaluated
    t = proc.plan.tables
    top = np.argmax(y, axis=1)
    assert np.all(on[np.arange(len(y))[:, None], t.neighbours[top]])
    row, led = t.window.gather(top)
    assert np.all(on[row, led])
    # the sample (one texel per expert per block) was evaluated on all LEDs
    assert np.all(on[sample] | (ref[sample] == 0))
    n_blocks = -(-len(gray) // BLOCK)
    assert stats["blocks"] == n_blocks and stats["full_rows"] >= sample.size
    assert len(np.unique(out["expert"][sample])) == len(np.unique(full["expert"]))
    assert 0 < stats["leds"] / n_blocks <= net.n_leds


def test_infer_sparse_rows_do_not_depend_on_the_chunk(mini_inputs):
    """Blocks are the chunk's 256-texel runs: a chunk starting at a block boundary gives the same values."""
    from svbrdf_tool.chunks import ChunkProcessor

    net, rig, gray, pos = mini_inputs
    proc = ChunkProcessor(net, rig, np.zeros((net.n_patterns, net.n_leds)), net.n_experts, sparse=True)
    whole = proc.infer_sparse(gray, pos)[0]
    start = BLOCK
    part = proc.infer_sparse(gray[start:], pos[start:])[0]
    for k in whole:
        assert np.array_equal(part[k], whole[k][start:]), k
    assert PROBE_STRIDE > 1 and BLOCK % PROBE_STRIDE == 0


def test_all_leds_switch(mini_inputs):
    from svbrdf_tool.chunks import ChunkProcessor

    net, rig, gray, pos = mini_inputs
    proc = ChunkProcessor(net, rig, np.zeros((net.n_patterns, net.n_leds)), net.n_experts, sparse=False)
    assert proc.plan is None


def test_the_restricted_fit_sees_the_same_lumitexels(mini_inputs):
    """Fit on the sparse outputs = fit on the full outputs with the same restricted candidates (last-bit differences
    of the gathered columns aside: the fit can amplify them on ill-conditioned texels, hence percentiles)."""
    from svbrdf_tool.fitting import FitConfig, fit_lumitexels
    from svbrdf_tool.chunks import ChunkProcessor

    net, rig, gray, pos = mini_inputs
    proc = ChunkProcessor(net, rig, np.zeros((net.n_patterns, net.n_leds)), net.n_experts, sparse=True)
    sparse, _, _ = proc.infer_sparse(gray, pos)
    full = proc.infer(gray, pos)
    cfg = FitConfig(candidates="coarse-window")
    a = fit_lumitexels(rig, pos, sparse["diffuse"], sparse["specular"], config=cfg)
    b = fit_lumitexels(rig, pos, full["diffuse"], full["specular"], config=cfg)
    ang = np.degrees(np.arccos(np.clip(np.sum(a.normal * b.normal, -1), -1, 1)))
    assert np.median(ang) < 1e-3 and np.percentile(ang, 90) < 0.1
    with pytest.raises(Exception, match="candidates"):
        fit_lumitexels(rig, pos[:2], full["diffuse"][:2], full["specular"][:2], config=FitConfig(candidates="some"))
