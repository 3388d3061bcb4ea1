"""pattern_basis (unit lumitexels on all LEDs times weights) equals the shared physics times the weights."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from svbrdf_tool.physics import frame_matrix, lumitexel_basis
from svbrdf_tool.physics.kernels import full_basis
from svbrdf_tool.physics.patterned import pattern_basis

# Tolerances against the float64 physics, relative to the row's largest value (sums of non-negative terms):
# diffuse: float32 per-pair products and float32 block sums over 12,288 LEDs (measured ~2e-7)
RTOL_DIFFUSE = 1e-6
# specular: float32 coordinates put ~6e-8 rad of error in wi, and a lobe of alpha 0.006 has a log-slope of ~2 / alpha,
# so ~1e-5 (measured up to 1.2e-5 here, and up to 1.6e-5 for full_basis, the other float32 implementation)
RTOL_SPECULAR = 3e-5
# against full_basis (float32 too): the two float32 errors add
RTOL_VS_FULL_BASIS = 2 * RTOL_SPECULAR


def _points(n, seed):
    """Random points over the sample: normals up to 80 deg off +z (grazing and below-horizon LEDs), some facing
    away from the camera (n.wo < 0), alphas at both ends of the range and in between."""
    rng = np.random.default_rng(seed)
    pos = np.c_[rng.uniform(-100, 100, (n, 2)), rng.uniform(-2, 2, n)]
    th = np.radians(rng.uniform(0, 80, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    ph[: n // 6] = np.pi / 2  # tilted towards +y, away from the camera at -y: camera below the surface when steep
    th[: n // 12] = np.radians(80)
    normal = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    tangent = rng.normal(size=(n, 3))
    ends = np.array([0.006, 0.503])
    ax = np.exp(rng.uniform(np.log(0.006), np.log(0.503), n))
    ay = np.exp(rng.uniform(np.log(0.006), np.log(0.503), n))
    ax[: n // 3], ay[: n // 3] = rng.choice(ends, n // 3), rng.choice(ends, n // 3)
    return pos, normal, tangent, ax, ay


def _coloured_weights(n_leds, k, seed):
    """Pattern values in [0, 1] (1/255 steps) times per-LED RGB intensities: (L, 3k), column 3j + c."""
    rng = np.random.default_rng(seed)
    P = rng.integers(0, 256, (k, n_leds)) / 255.0
    I = rng.uniform(0.5, 1.5, (n_leds, 3))
    return (P.T[:, :, None] * I[:, None, :]).reshape(n_leds, 3 * k)


def _assert_rows_close(got, ref, rtol):
    scale = np.abs(ref).max(axis=1, keepdims=True)
    err = np.abs(got - ref)
    assert np.all(err <= rtol * scale), float((err / np.where(scale > 0, scale, 1)).max())


@pytest.fixture(scope="module")
def case():
    return _points(61, seed=5)  # 61: not a multiple of any block


@pytest.fixture(scope="module")
def profiled(rig32, rig64):
    """The rigs with an angular profile table Psi over cos in [0, 1]."""
    cos = np.linspace(0.0, 1.0, 9)
    val = 0.2 + 0.8 * cos ** 1.5
    return (replace(rig32, angular_cos=cos.astype(np.float32), angular_value=val.astype(np.float32)),
            replace(rig64, angular_cos=cos, angular_value=val))


@pytest.mark.parametrize("with_profile", [False, True])
def test_matches_lumitexel_basis_times_weights(rig32, rig64, profiled, case, with_profile):
    r32, r64 = profiled if with_profile else (rig32, rig64)
    pos, normal, tangent, ax, ay = case
    W = _coloured_weights(r64.n_leds, 4, seed=1)
    frame = frame_matrix(normal, tangent)
    A, B = pattern_basis(r32, pos, frame, ax, ay, W, block_pairs=5000)
    d, s = lumitexel_basis(r64, pos, normal, tangent, ax, ay)
    facing_away = np.einsum("ni,ni->n", frame[:, :, 2], r64.camera_centre_mm - pos) <= 0
    assert facing_away.sum() >= 3 and np.all(A[facing_away] == 0) and np.all(B[facing_away] == 0)
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(B)) and A.dtype == np.float64
    _assert_rows_close(A, d @ W, RTOL_DIFFUSE)
    _assert_rows_close(B, s @ W, RTOL_SPECULAR)


def test_matches_full_basis_times_weights(rig32, case):
    pos, normal, tangent, ax, ay = case
    W = _coloured_weights(rig32.n_leds, 3, seed=2)
    frame = frame_matrix(normal, tangent)
    A, B = pattern_basis(rig32, pos, frame, ax, ay, W)
    d, s = full_basis(rig32, pos, frame, ax, ay)
    _assert_rows_close(A, d.astype(np.float64) @ W, RTOL_DIFFUSE)
    _assert_rows_close(B, s.astype(np.float64) @ W, RTOL_VS_FULL_BASIS)


def test_gray_duplicate_columns_and_led_intensity(rig32, rig64, case):
    """Duplicate weight columns are computed once and expanded; the rig's gray intensity I_l applies."""
    pos, normal, tangent, ax, ay = case
    rng = np.random.default_rng(3)
    P = rng.integers(0, 256, (rig64.n_leds, 5)) / 255.0
    W = np.repeat(P, 3, axis=1)  # three identical channels per pattern
    gray = rng.uniform(0.5, 2.0, rig64.n_leds)
    r32, r64 = replace(rig32, led_intensity=gray.astype(np.float32)), replace(rig64, led_intensity=gray)
    frame = frame_matrix(normal, tangent)
    A, B = pattern_basis(r32, pos, frame, ax, ay, W)
    A1, B1 = pattern_basis(r32, pos, frame, ax, ay, P)
    np.testing.assert_array_equal(A, np.repeat(A1, 3, axis=1))
    np.testing.assert_array_equal(B, np.repeat(B1, 3, axis=1))
    d, s = lumitexel_basis(r64, pos, normal, tangent, ax, ay)
    _assert_rows_close(A1, d @ P, RTOL_DIFFUSE)
    _assert_rows_close(B1, s @ P, RTOL_SPECULAR)


def test_blocking_does_not_change_values_beyond_rounding(rig32, case):
    pos, normal, tangent, ax, ay = case
    W = _coloured_weights(rig32.n_leds, 2, seed=4)
    frame = frame_matrix(normal, tangent)
    A0, B0 = pattern_basis(rig32, pos, frame, ax, ay, W)
    A1, B1 = pattern_basis(rig32, pos, frame, ax, ay, W, block_pairs=3000)
    _assert_rows_close(A1, A0, 1e-6)  # only the float32 BLAS sums' grouping differs
    _assert_rows_close(B1, B0, 1e-6)


@pytest.mark.parametrize("n", [0, 1])
def test_empty_and_single_point(rig32, rig64, case, n):
    pos, normal, tangent, ax, ay = (a[:n] for a in case)
    W = _coloured_weights(rig32.n_leds, 2, seed=5)
    frame = frame_matrix(normal, tangent) if n else np.zeros((0, 3, 3))
    A, B = pattern_basis(rig32, pos, frame, ax, ay, W)
    assert A.shape == B.shape == (n, 6)
    if n:
        d, s = lumitexel_basis(rig64, pos, normal, tangent, ax, ay)
        _assert_rows_close(A, d @ W, RTOL_DIFFUSE)
        _assert_rows_close(B, s @ W, RTOL_SPECULAR)


def test_weights_of_the_wrong_length_are_refused(rig32, case):
    pos, normal, tangent, ax, ay = case
    with pytest.raises(ValueError, match="weights must be"):
        pattern_basis(rig32, pos, frame_matrix(normal, tangent), ax, ay, np.ones((10, 2)))
