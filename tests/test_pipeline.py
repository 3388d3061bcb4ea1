"""The local executor's two-stage pipeline (ChunkProcessor.pipelined) and the fit's reused shared memory.

Both are speed measures (docs/performance.md); these tests hold them to giving exactly
what the plain chunk-by-chunk path gives.
"""

from __future__ import annotations

import time

import numpy as np
import pytest


@pytest.fixture(scope="module")
def chunks(tiny_model_dir, mini_scan_dir):
    from svbrdf_tool.capture import ingest
    from svbrdf_tool.inference import load_model
    from svbrdf_tool.physics import Rig

    net = load_model(tiny_model_dir, threads=1)
    m = ingest(mini_scan_dir, resolution=40, progress=False)
    keep = np.flatnonzero(m.mask.ravel())
    rgb, pos = m.rgb, m.positions_mm
    if rgb.shape[0] == m.mask.size:
        rgb, pos = rgb[keep], pos[keep]
    # unequal chunks, the largest first: a later, smaller chunk reuses a larger buffer that holds older values
    bounds = [0, 768, 1280, rgb.shape[0]]
    parts = [(rgb[a:b].mean(-1), pos[a:b], rgb[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
    return net, Rig.from_device(m.device), np.asarray(m.patterns, np.float32), m.device.led_intensity, parts


def _processor(chunks, workers):
    from svbrdf_tool.chunks import ChunkProcessor

    net, rig, patterns, led_rgb, _ = chunks
    return ChunkProcessor(net, rig, patterns, net.n_experts, workers=workers, led_intensity_rgb=led_rgb)


@pytest.mark.slow
def test_pipelined_results_equal_the_chunk_by_chunk_results(chunks):
    parts = chunks[-1]
    proc = _processor(chunks, workers=2)
    assert proc.plan is not None and len(parts) == 3 and parts[-1][0].shape[0] < parts[0][0].shape[0]
    plain = [proc(*c) for c in parts]
    piped = list(proc.pipelined(iter(parts)))
    assert len(piped) == len(plain)
    for a, b in zip(plain, piped):
        for k in ("normal", "tangent", "roughness", "rho_d", "rho_s", "expert", "gate", "cost", "counts",
                  "lum_sum", "lum_counts", "status_counts"):
            assert np.array_equal(getattr(a, k), getattr(b, k)), k
        assert a.sparse == b.sparse and a.sparse is not None


@pytest.mark.slow
def test_a_buffer_is_not_overwritten_while_its_fit_reads_it(chunks, monkeypatch):
    """Each fit sees its chunk's specular lumitexels unchanged until it ends (the next chunk goes to the other buffer)."""
    parts = chunks[-1]
    proc = _processor(chunks, workers=2)
    plain = proc.fit_stage
    changed = []

    def slow_fit(inferred, positions_mm, rgb):
        spec = inferred.outputs["specular"]
        before = spec.copy()
        time.sleep(0.3)  # the next chunk is decoded meanwhile
        res = plain(inferred, positions_mm, rgb)
        changed.append(not np.array_equal(spec, before))
        return res

    monkeypatch.setattr(proc, "fit_stage", slow_fit)
    list(proc.pipelined(iter(parts + parts)))
    assert len(changed) == 2 * len(parts) and not any(changed)


def test_pipelined_with_one_worker_runs_the_chunks_in_turn(chunks):
    proc = _processor(chunks, workers=1)
    parts = chunks[-1][:2]
    piped = list(proc.pipelined(parts))
    assert [len(r) for r in piped] == [c[0].shape[0] for c in parts]


@pytest.mark.slow
def test_an_error_in_a_fit_reaches_the_caller_and_stops_the_pipeline(chunks):
    parts = chunks[-1]
    proc = _processor(chunks, workers=2)
    bad = (parts[1][0], parts[1][1], parts[1][2][:, :-1])  # measurements of the wrong shape: the fit refuses them
    seen = []
    with pytest.raises(Exception, match="measurements_rgb"):
        for res in proc.pipelined(iter([parts[0], bad, parts[2]])):
            seen.append(res)
    assert len(seen) == 1


def test_specular_out_is_zeroed_and_filled_like_a_fresh_array(chunks):
    net, rig, patterns, led_rgb, parts = chunks
    proc = _processor(chunks, workers=1)
    gray, pos, _ = parts[1]
    fresh = proc.infer_sparse(gray, pos)[0]["specular"]
    dirty = np.full((gray.shape[0] + 7, net.n_leds), 3.0, np.float32)
    reused = proc.infer_sparse(gray, pos, specular_out=dirty)[0]["specular"]
    assert np.array_equal(reused, fresh) and np.shares_memory(reused, dirty)
    with pytest.raises(ValueError, match="specular_out"):
        proc.infer_sparse(gray, pos, specular_out=np.zeros((2, net.n_leds), np.float32))


@pytest.mark.slow
def test_the_fit_reuses_its_shared_memory_and_shutdown_frees_it():
    from svbrdf_tool.device import load_device
    from svbrdf_tool.fitting import FitConfig, fit_lumitexels, pool, shutdown_pool
    from svbrdf_tool.fitting.synthetic import render
    from svbrdf_tool.physics.sampling import random_materials
    from svbrdf_tool.physics import Rig

    rig = Rig.from_device(load_device("builtin:lightstage-mini"))
    p = random_materials(600, seed=3)
    dg, sp = render(Rig.from_device(load_device("builtin:lightstage-mini"), dtype=np.float64), p, noise=0.02, seed=4)
    cfg = FitConfig(chunk=200)
    one = fit_lumitexels(rig, p["pos"], dg, sp, workers=1, config=cfg)
    try:
        first = fit_lumitexels(rig, p["pos"], dg, sp, workers=2, config=cfg)
        kept = pool.kept_blocks()
        assert len(kept) == 1
        second = fit_lumitexels(rig, p["pos"][:400], dg[:400], sp[:400], workers=2, config=cfg)  # smaller: same block
        assert pool.kept_blocks() == kept
        for k in ("normal", "tangent", "ax", "ay", "rho_s_gray"):
            assert np.array_equal(getattr(first, k), getattr(one, k)), k
            assert np.array_equal(getattr(second, k), getattr(one, k)[:400]), k
    finally:
        shutdown_pool()
    assert pool.kept_blocks() == []
