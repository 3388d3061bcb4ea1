"""Accuracy of fit_lumitexels on lumitexels rendered from known parameters (docs/fitting.md, Accuracy).

Ground truth: :mod:`.synth` on lightstage-12288 (docs/design.md section 3 ranges, normals within
40 degrees of +z, positions over the sample).  Noise: 2 % multiplicative Gaussian
on every LED of the specular lumitexel and every group of the diffuse one.
Targets (docs/fitting.md): normal median <= 0.1 degree, alpha relative error median
<= 2 %, tangent median <= 1 degree where ax/ay >= 1.5 (or ay/ax).  Measured here
(N = 300, seed 51): normal 0.010 deg, alphas 0.17 %, tangent 0.024 deg, rho_s 0.21 %.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from svbrdf_tool.errors import InputError
from svbrdf_tool.fitting import (
    NO_DIFFUSE,
    NO_SIGNAL,
    NO_SPECULAR,
    FitConfig,
    fit_lumitexels,
)
from svbrdf_tool.physics import ALPHA_MAX, ALPHA_MIN
from svbrdf_tool.fitting.synthetic import angle_deg, canonical_truth, render, render_rgb
from svbrdf_tool.physics.sampling import random_materials

N = 300
NOISE = 0.02
TARGET_NORMAL_MEDIAN_DEG = 0.1
TARGET_ALPHA_MEDIAN = 0.02
TARGET_TANGENT_MEDIAN_DEG = 1.0
ANISO = 1.5
# noise-free: the fit is exact up to float32 lumitexels and the LM's stopping rule (measured ~1e-5 deg)
EXACT_NORMAL_DEG = 1e-3
EXACT_ALPHA = 1e-4


def errors(res, p):
    t_true, a_big, a_small = canonical_truth(p)
    aniso = a_big / a_small >= ANISO
    return dict(
        normal=angle_deg(res.normal, p["normal"]),
        alpha=np.r_[np.abs(res.ax / a_big - 1), np.abs(res.ay / a_small - 1)],
        tangent=angle_deg(res.tangent, t_true, axial=True)[aniso],
        rho_s=np.abs(res.rho_s_gray / p["rho_s"] - 1),
        rho_d=np.abs(res.rho_d_gray / p["rho_d"] - 1),
    )


@pytest.fixture(scope="module")
def truth():
    return random_materials(N, seed=51)


@pytest.fixture(scope="module")
def noisy_fit(rig32, rig64, truth):
    dg, sp = render(rig64, truth, noise=NOISE, seed=52)
    return fit_lumitexels(rig32, truth["pos"], dg, sp)


def test_accuracy_with_2_percent_noise(noisy_fit, truth, record_property):
    e = errors(noisy_fit, truth)
    med = {k: float(np.median(v)) for k, v in e.items()}
    for k, v in med.items():
        record_property(f"median_{k}", v)
    print("medians:", med)
    assert med["normal"] <= TARGET_NORMAL_MEDIAN_DEG
    assert med["alpha"] <= TARGET_ALPHA_MEDIAN
    assert med["tangent"] <= TARGET_TANGENT_MEDIAN_DEG
    # reported, with a loose bound (rho_s is not one of the accuracy targets)
    assert med["rho_s"] <= 0.02
    assert np.percentile(e["normal"], 90) <= 1.0


@pytest.mark.slow
def test_accuracy_with_restricted_spread_candidates(rig32, rig64, truth):
    """``candidates="coarse-window"`` (what --sparse-leds decodes) meets the same targets on synthetic lumitexels."""
    dg, sp = render(rig64, truth, noise=NOISE, seed=52)
    e = errors(fit_lumitexels(rig32, truth["pos"], dg, sp, config=FitConfig(candidates="coarse-window")), truth)
    med = {k: float(np.median(v)) for k, v in e.items()}
    print("medians:", med)
    assert med["normal"] <= TARGET_NORMAL_MEDIAN_DEG
    assert med["alpha"] <= TARGET_ALPHA_MEDIAN
    assert med["tangent"] <= TARGET_TANGENT_MEDIAN_DEG


def test_output_is_canonical(noisy_fit):
    r = noisy_fit
    assert r.normal.dtype == np.float32 and r.normal.shape == (N, 3)
    np.testing.assert_allclose(np.linalg.norm(r.normal, axis=1), 1, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(r.tangent, axis=1), 1, atol=1e-6)
    assert np.abs(np.sum(r.normal * r.tangent, 1)).max() < 1e-6
    assert np.all(r.ax >= r.ay)
    assert np.all((r.tangent[:, 0] > 0) | ((r.tangent[:, 0] == 0) & (r.tangent[:, 1] >= 0)))
    assert np.all((r.ax >= ALPHA_MIN * (1 - 1e-6)) & (r.ax <= ALPHA_MAX * (1 + 1e-6)))
    assert np.all(r.rho_s_gray >= 0) and np.all(r.rho_d_gray >= 0)
    np.testing.assert_array_equal(r.rho_d_rgb, np.repeat(r.rho_d_gray[:, None], 3, 1))
    assert np.all(r.iterations > 0) and np.all(np.isfinite(r.cost))
    # residuals are ~ the noise level in log space
    assert 0.01 < np.median(r.residual_rms) < 0.04


@pytest.mark.slow
def test_accurate_preset_is_more_accurate(rig32, rig64, truth, noisy_fit):
    """The polishing stage on every lit LED lowers the errors on independent per-LED noise."""
    sub = {k: v[:120] for k, v in truth.items()}
    dg, sp = render(rig64, truth, noise=NOISE, seed=52)
    acc = fit_lumitexels(rig32, sub["pos"], dg[:120], sp[:120], config=FitConfig.accurate())
    e_acc = errors(acc, sub)
    fields = ("normal", "tangent", "ax", "ay", "rho_s_gray", "rho_d_gray")
    e_def = errors(SimpleNamespace(**{f: getattr(noisy_fit, f)[:120] for f in fields}), sub)
    assert np.median(e_acc["normal"]) < 0.8 * np.median(e_def["normal"])
    assert np.median(e_acc["alpha"]) < 0.8 * np.median(e_def["alpha"])


def test_noise_free_fit_is_exact(rig32, rig64, truth):
    sub = {k: v[:100] for k, v in truth.items()}
    dg, sp = render(rig64, sub)
    r = fit_lumitexels(rig32, sub["pos"], dg, sp, config=FitConfig(coarse_iterations=15, fine_iterations=6))
    e = errors(r, sub)
    assert np.median(e["normal"]) < EXACT_NORMAL_DEG
    assert np.median(e["alpha"]) < EXACT_ALPHA
    assert np.median(e["rho_s"]) < EXACT_ALPHA
    assert np.median(e["rho_d"]) < EXACT_ALPHA


def test_rgb_albedo_recovered_exactly_without_noise(rig32, rig64, truth):
    sub = {k: v[:60] for k, v in truth.items()}
    rng = np.random.default_rng(53)
    rd, rs = rng.uniform(0, 1, (60, 3)), rng.uniform(0, 10, (60, 3))
    sub["rho_d"], sub["rho_s"] = rd.mean(1), rs.mean(1)  # the gray lumitexels are of the mean albedo
    dg, sp = render(rig64, sub)
    P = rng.integers(0, 256, (12, rig64.n_leds)) / 255.0
    meas = render_rgb(rig64, sub, rd, rs, P)
    r = fit_lumitexels(rig32, sub["pos"], dg, sp, meas, P, config=FitConfig(coarse_iterations=15, fine_iterations=6))
    assert np.median(r.rgb_residual) < 1e-4
    # albedos whose term carries a fair share of the measurements
    one, zero = np.ones((60, 3)), np.zeros((60, 3))
    share_d = (render_rgb(rig64, sub, rd, zero, P)).sum(1) / meas.sum(1)
    share_s = 1 - share_d
    np.testing.assert_allclose(r.rho_d_rgb[share_d > 0.1], rd[share_d > 0.1], rtol=2e-3)
    np.testing.assert_allclose(r.rho_s_rgb[share_s > 0.1], rs[share_s > 0.1], rtol=2e-3)
    assert np.median(np.abs(r.rho_d_rgb / rd - 1)[share_d > 0.1]) < 1e-4
    assert np.median(np.abs(r.rho_s_rgb / rs - 1)[share_s > 0.1]) < 1e-4


def _single(n, **over):
    p = random_materials(n, seed=61)
    p.update({k: np.broadcast_to(np.asarray(v, float), (n,) + np.shape(v)).copy() for k, v in over.items()})
    return p


def test_mirror_like_roughness(rig32, rig64):
    """ax = ay = 0.006 (the lower bound): the lobe covers a few LEDs; still a good fit, no failure."""
    p = _single(60, ax=0.006, ay=0.006)
    dg, sp = render(rig64, p, noise=NOISE, seed=62)
    r = fit_lumitexels(rig32, p["pos"], dg, sp)
    assert np.all(np.isfinite(r.normal)) and not np.any(r.status & NO_SIGNAL)
    assert np.median(angle_deg(r.normal, p["normal"])) < 0.05
    assert np.median(np.abs(r.ax / 0.006 - 1)) < 0.05 and np.median(np.abs(r.ay / 0.006 - 1)) < 0.05


def test_mirror_like_anisotropic(rig32, rig64):
    p = _single(60, ax=0.006, ay=0.2)
    dg, sp = render(rig64, p, noise=NOISE, seed=63)
    r = fit_lumitexels(rig32, p["pos"], dg, sp)
    e = errors(r, p)
    assert np.median(e["normal"]) < 0.1 and np.median(e["alpha"]) < 0.02 and np.median(e["tangent"]) < 1.0


def test_isotropic_texels_get_the_canonical_tangent(rig32, rig64):
    p = random_materials(40, seed=64)
    p["ay"] = p["ax"].copy()
    dg, sp = render(rig64, p)
    cfg = FitConfig(coarse_iterations=15, fine_iterations=6)
    r = fit_lumitexels(rig32, p["pos"], dg, sp, config=cfg)
    assert np.all(np.isfinite(r.tangent))
    assert np.median(np.abs(r.ax / p["ax"] - 1)) < 1e-5 and np.median(np.abs(r.ay / p["ax"] - 1)) < 1e-5
    # ay to 1 % on all but at most one of the 40 texels: one sharp lobe of a draw may stop short (seen on 7 of
    # 12 seeds, at 1-21 %, alphas 0.006-0.023: these LEDs sample a lobe that narrow too sparsely to pin its width)
    assert np.sum(np.abs(r.ay / p["ax"] - 1) >= 1e-2) <= 1
    # tangent undefined by the data: +x projected onto the tangent plane
    iso = r.ax < r.ay * (1 + cfg.iso_tolerance)
    assert iso.mean() > 0.9
    x = np.array([1.0, 0.0, 0.0]) - r.normal[:, :1] * r.normal
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    assert angle_deg(r.tangent[iso], x[iso]).max() < 1e-3


def test_diffuse_only_texels(rig32, rig64):
    """rho_s = 0: no lobe; the normal comes from the diffuse lumitexel alone."""
    p = _single(80, rho_s=0.0)
    dg, sp = render(rig64, p, noise=NOISE, seed=65)
    assert sp.max() == 0
    r = fit_lumitexels(rig32, p["pos"], dg, sp)
    assert np.all(r.status & NO_SPECULAR) and np.all(r.rho_s_gray == 0)
    assert np.all(r.ax == np.float32(ALPHA_MAX)) and np.all(r.ay == np.float32(ALPHA_MAX))
    assert np.median(angle_deg(r.normal, p["normal"])) < 0.15
    assert np.median(np.abs(r.rho_d_gray / p["rho_d"] - 1)) < 0.005


def test_tiny_specular_albedo_still_fits_the_lobe(rig32, rig64):
    """rho_s ~ 1e-4: multiplicative noise keeps the lobe's shape, so the fit is as good as usual."""
    p = _single(60, rho_s=1e-4)
    dg, sp = render(rig64, p, noise=NOISE, seed=66)
    r = fit_lumitexels(rig32, p["pos"], dg, sp)
    assert not np.any(r.status & NO_SPECULAR)
    assert np.median(np.abs(r.rho_s_gray / 1e-4 - 1)) < 0.02
    assert np.median(angle_deg(r.normal, p["normal"])) < 0.1


def test_specular_only_texels(rig32, rig64):
    """rho_d = 0: the normal comes from the lobe alone (no prior), rho_d = 0."""
    p = _single(60, rho_d=0.0)
    dg, sp = render(rig64, p, noise=NOISE, seed=67)
    r = fit_lumitexels(rig32, p["pos"], dg, sp)
    assert np.all(r.status & NO_DIFFUSE) and np.all(r.rho_d_gray == 0)
    assert np.median(angle_deg(r.normal, p["normal"])) < 0.1


def test_no_signal(rig32):
    L, G = rig32.n_leds, rig32.n_groups
    r = fit_lumitexels(rig32, np.zeros((3, 3)), np.zeros((3, G)), np.zeros((3, L)))
    assert np.all(r.status & NO_SIGNAL)
    assert np.all(np.isfinite(r.normal)) and np.all(r.rho_d_gray == 0) and np.all(r.rho_s_gray == 0)


@pytest.mark.slow
def test_workers_give_the_same_result(rig32, rig64, truth):
    sub = {k: v[:96] for k, v in truth.items()}
    dg, sp = render(rig64, sub, noise=NOISE, seed=68)
    cfg = FitConfig(chunk=32)
    one = fit_lumitexels(rig32, sub["pos"], dg, sp, config=cfg)

    class Count:
        n = 0

        def update(self, k):
            self.n += k

    counter = Count()
    two = fit_lumitexels(rig32, sub["pos"], dg, sp, workers=2, progress=counter, config=cfg)
    assert counter.n == 96
    for f in ("normal", "tangent", "ax", "ay", "rho_s_gray", "rho_d_gray", "status"):
        np.testing.assert_array_equal(getattr(one, f), getattr(two, f))


def test_bad_input_is_an_input_error(rig32):
    L, G = rig32.n_leds, rig32.n_groups
    with pytest.raises(InputError, match="specular"):
        fit_lumitexels(rig32, np.zeros((2, 3)), np.zeros((2, G)), np.zeros((2, L - 1)))
    with pytest.raises(InputError, match="diffuse"):
        fit_lumitexels(rig32, np.zeros((2, 3)), np.zeros((3, G)), np.zeros((2, L)))
    with pytest.raises(InputError, match="together"):
        fit_lumitexels(rig32, np.zeros((2, 3)), np.zeros((2, G)), np.zeros((2, L)), np.zeros((2, 4, 3)))
    with pytest.raises(InputError, match="NaN"):
        fit_lumitexels(rig32, np.zeros((2, 3)), np.full((2, G), np.nan), np.zeros((2, L)))
    with pytest.raises(InputError, match="measurements_rgb"):
        fit_lumitexels(rig32, np.zeros((2, 3)), np.zeros((2, G)), np.zeros((2, L)), np.zeros((2, 5, 3)), np.zeros((4, L)))


@pytest.mark.slow
def test_concurrent_calls_from_threads(rig32, rig64, truth):
    """One call per thread (the library API's promise): the same results as one after another."""
    import threading

    sub = {k: v[:64] for k, v in truth.items()}
    dg, sp = render(rig64, sub, noise=NOISE, seed=69)
    expect = fit_lumitexels(rig32, sub["pos"], dg, sp)
    out = [None] * 3

    def run(i):
        out[i] = fit_lumitexels(rig32, sub["pos"], dg, sp, workers=2 if i == 2 else 1)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in out:
        np.testing.assert_array_equal(r.normal, expect.normal)
        np.testing.assert_array_equal(r.ax, expect.ax)


def test_small_device_and_empty_input():
    """lightstage-mini (768 LEDs, 48 groups): same code, coarser lobe sampling; N = 0 is fine."""
    from svbrdf_tool.device import load_device
    from svbrdf_tool.physics import Rig

    dev = load_device("builtin:lightstage-mini")
    rig, rig64 = Rig.from_device(dev), Rig.from_device(dev, dtype=np.float64)
    empty = fit_lumitexels(rig, np.zeros((0, 3)), np.zeros((0, rig.n_groups)), np.zeros((0, rig.n_leds)))
    assert len(empty) == 0
    p = random_materials(150, seed=72)
    dg, sp = render(rig64, p, noise=NOISE, seed=73)
    r = fit_lumitexels(rig, p["pos"], dg, sp)
    e = errors(r, p)
    assert np.median(e["normal"]) < 0.1 and np.median(e["alpha"]) < 0.02


@pytest.mark.slow
def test_a_dead_worker_is_an_error_not_a_hang():
    """A pool worker killed from outside (as by the OOM killer) ends the call with one SvbrdfError; the next call works."""
    import os
    import signal
    import threading
    import time

    from svbrdf_tool.device import load_device
    from svbrdf_tool.errors import SvbrdfError
    from svbrdf_tool.fitting import pool, shutdown_pool
    from svbrdf_tool.physics import Rig

    rig = Rig.from_device(load_device("builtin:lightstage-mini"))
    p = random_materials(2000, seed=5)
    dg, sp = render(rig, p)
    pos, dg, sp = np.tile(p["pos"], (40, 1)), np.tile(dg, (40, 1)), np.tile(sp, (40, 1))  # 80,000 texels: ~12 s here
    shutdown_pool()
    killed = []

    def kill_one():
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:
            shared = pool.shared_pool()
            procs = shared.processes if shared is not None else []
            if len(procs) == 2:
                time.sleep(0.5)  # both workers exist (the pool holds them until all have started): it is fitting
                os.kill(procs[0].pid, signal.SIGKILL)
                killed.append(procs[0].pid)
                return
            time.sleep(0.05)

    th = threading.Thread(target=kill_one)
    th.start()
    try:
        t0 = time.monotonic()
        with pytest.raises(SvbrdfError, match="worker process ended abruptly"):
            fit_lumitexels(rig, pos, dg, sp, workers=2)
        assert time.monotonic() - t0 < 120
    finally:
        th.join()
    assert killed and pool.shared_pool() is None  # the broken pool was let go
    try:
        r = fit_lumitexels(rig, p["pos"][:600], dg[:600], sp[:600], workers=2)  # a fresh pool
        assert np.all(np.isfinite(r.normal))
    finally:
        shutdown_pool()


@pytest.mark.slow
def test_pool_workers_all_start_single_threaded(monkeypatch):
    """Every worker starts inside single_threaded_children (one BLAS thread): read from their environments (Linux).

    The parent asks for 4 threads, so a worker started outside the block would show it; 2 texels for 3 workers
    (fewer tasks than workers) must still start all three, so that no later call starts one beside other threads.
    """
    from pathlib import Path

    from svbrdf_tool.device import load_device
    from svbrdf_tool.fitting import pool, shutdown_pool
    from svbrdf_tool.physics import Rig

    if not Path("/proc/self/environ").exists():
        pytest.skip("needs /proc")
    rig = Rig.from_device(load_device("builtin:lightstage-mini"))
    p = random_materials(1200, seed=6)
    dg, sp = render(rig, p)
    shutdown_pool()
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "4")
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    try:
        fit_lumitexels(rig, p["pos"][:600], dg[:600], sp[:600], workers=3, config=FitConfig(chunk=300))
        for _ in range(2):  # later calls start nothing
            fit_lumitexels(rig, p["pos"], dg, sp, workers=3)
        procs = pool.shared_pool().processes
        assert len(procs) == 3
        for proc in procs:
            env = Path(f"/proc/{proc.pid}/environ").read_bytes().split(b"\0")
            assert b"OPENBLAS_NUM_THREADS=1" in env and b"OMP_NUM_THREADS=1" in env
    finally:
        shutdown_pool()
    import os

    assert os.environ["OPENBLAS_NUM_THREADS"] == "4"  # the parent's own settings are restored


@pytest.mark.slow
def test_a_failed_call_does_not_hang_another_thread_sharing_the_pool():
    """Thread A's bad input ends the shared pool; thread B, fitting on it meanwhile, ends too (result or one error)."""
    import threading
    import time

    from svbrdf_tool.device import load_device
    from svbrdf_tool.errors import SvbrdfError
    from svbrdf_tool.fitting import shutdown_pool
    from svbrdf_tool.physics import Rig

    rig = Rig.from_device(load_device("builtin:lightstage-mini"))
    p = random_materials(2000, seed=5)
    dg, sp = render(rig, p)
    big = [np.tile(a, (10, 1)) for a in (p["pos"], dg, sp)]
    bad = big[1].copy()
    bad[15000] = np.nan  # found by the worker that gets that task, after a few seconds of fitting
    fit_lumitexels(rig, p["pos"][:600], dg[:600], sp[:600], workers=2)  # the shared pool is up
    seen = {}

    def other():
        time.sleep(0.5)
        try:
            seen["B"] = fit_lumitexels(rig, p["pos"], dg, sp, workers=2).normal.shape[0]
        except SvbrdfError as e:
            seen["B"] = str(e)

    th = threading.Thread(target=other, daemon=True)
    th.start()
    try:
        with pytest.raises(InputError, match="NaN"):
            fit_lumitexels(rig, big[0], bad, big[2], workers=2)
        th.join(timeout=120)
        assert not th.is_alive(), "the other thread's call hangs"
        assert seen["B"] == 2000 or "pool" in seen["B"]
    finally:
        shutdown_pool()


@pytest.mark.slow
def test_ctrl_c_while_the_pool_starts_leaves_no_worker(monkeypatch):
    """A KeyboardInterrupt between two worker starts ends the worker already started (it would wait at the barrier).

    Found by CI: a Ctrl-C 1.5 s into a 2-worker reconstruct left one worker blocked in the barrier for its
    120 s timeout, holding the terminal's pipes open after the parent had exited.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing.connection import wait as wait_any

    from svbrdf_tool.device import load_device
    from svbrdf_tool.fitting import shutdown_pool
    from svbrdf_tool.fitting.fit import FitContext
    from svbrdf_tool.fitting.pool import WorkerPool
    from svbrdf_tool.physics import Rig

    rig = Rig.from_device(load_device("builtin:lightstage-mini"))
    shutdown_pool()
    before = set(multiprocessing.active_children())
    seen, procs = [], []
    submit = ProcessPoolExecutor.submit

    def interrupted_second_submit(self, *args, **kwargs):
        seen.append(self)
        if len(seen) == 2:
            procs.extend(set(multiprocessing.active_children()) - before)
            raise KeyboardInterrupt
        return submit(self, *args, **kwargs)

    monkeypatch.setattr(ProcessPoolExecutor, "submit", interrupted_second_submit)
    with pytest.raises(KeyboardInterrupt):
        WorkerPool(2, FitContext.build(rig, FitConfig(), np.zeros((0, 3))))
    assert len(procs) == 1  # the first submit started one worker, which then waited for the second
    # ended: its sentinel is readable (is_alive() could still say True here: the executor's manager thread may have
    # reaped the process and not yet stored its exit code, so waitpid from this thread finds no child)
    for proc in procs:
        assert wait_any([proc.sentinel], timeout=10), "the started worker still runs"
