"""HDR merge of one bracket: exactness without noise, clipping, dark frame, inverse-variance weights."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.capture import Sensor, merge_bracket

# float32 arithmetic on values ~1e2: a few ulps
RTOL_EXACT = 1e-5


def bracket(x, exposures, clip=None):
    """Noise-free frames ``v_i = x e_i`` (clipped at ``clip`` if given), (H, W, 3) float32."""
    frames = [np.asarray(x * e, np.float32) for e in exposures]
    if clip is not None:
        frames = [np.minimum(f, clip) for f in frames]
    return frames


def test_noise_free_bracket_is_exact():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.5, 200.0, (8, 9, 3))
    exposures = [0.001, 0.004, 0.016]
    frames = bracket(x, exposures, clip=1.0)
    radiance, all_clipped = merge_bracket(frames, exposures, Sensor())
    assert not all_clipped.any()  # the shortest frame never clips (200 * 0.001 < 0.98)
    np.testing.assert_allclose(radiance, x, rtol=RTOL_EXACT)


def test_clipped_frames_get_zero_weight():
    """A clipped long exposure must not pull the estimate down: the result is the unclipped frames' value."""
    x = np.full((2, 2, 3), 100.0)
    exposures = [0.002, 0.05]  # 0.2 and 5.0 -> clipped to 1.0
    frames = bracket(x, exposures, clip=1.0)
    radiance, all_clipped = merge_bracket(frames, exposures, Sensor())
    np.testing.assert_allclose(radiance, 100.0, rtol=RTOL_EXACT)
    assert not all_clipped.any()


def test_saturation_threshold_is_inclusive():
    s = Sensor(saturation=0.9)
    frames = [np.full((1, 1, 3), 0.9, np.float32), np.full((1, 1, 3), 0.45, np.float32)]
    radiance, all_clipped = merge_bracket(frames, [0.02, 0.01], s)
    np.testing.assert_allclose(radiance, 45.0, rtol=RTOL_EXACT)  # only the 0.45 frame counts


def test_all_clipped_keeps_shortest_estimate_and_flags():
    x = np.array([[[1000.0, 10.0, 10.0]]])
    exposures = [0.004, 0.001, 0.016]
    frames = bracket(x, exposures, clip=1.0)
    radiance, all_clipped = merge_bracket(frames, exposures, Sensor())
    assert all_clipped[0, 0].tolist() == [True, False, False]
    assert radiance[0, 0, 0] == pytest.approx(1.0 / 0.001)  # shortest exposure's clipped value / e
    np.testing.assert_allclose(radiance[0, 0, 1:], 10.0, rtol=RTOL_EXACT)


def test_dark_frame_scaled_to_exposure():
    x = np.full((3, 3, 3), 20.0)
    dark_rate = 0.5  # camera units per second of dark signal
    exposures = [0.01, 0.04]
    frames = [f + np.float32(dark_rate * e) for f, e in zip(bracket(x, exposures), exposures)]
    dark_e = 0.2
    dark = np.full((3, 3, 3), dark_rate * dark_e, np.float32)
    radiance, _ = merge_bracket(frames, exposures, Sensor(), dark=dark, dark_exposure_s=dark_e)
    np.testing.assert_allclose(radiance, 20.0, rtol=RTOL_EXACT)
    no_dark, _ = merge_bracket(frames, exposures, Sensor())
    np.testing.assert_allclose(no_dark, 20.5, rtol=RTOL_EXACT)


def test_float_frames_unclipped_unless_float_saturation():
    x = np.full((1, 1, 3), 300.0)
    exposures = [0.01, 0.1]  # 3.0 and 30.0: float HDR values above 1
    frames = bracket(x, exposures)
    r, c = merge_bracket(frames, exposures, Sensor(), clip_levels=[None, None])
    np.testing.assert_allclose(r, 300.0, rtol=RTOL_EXACT)
    assert not c.any()
    frames[1] = np.minimum(frames[1], 10.0)  # a float sensor that clips at 10
    r, c = merge_bracket(frames, exposures, Sensor(float_saturation=10.0), clip_levels=[10.0, 10.0])
    np.testing.assert_allclose(r, 300.0, rtol=RTOL_EXACT)


def test_weights_are_inverse_variance():
    """With shot + read noise, the merge's spread matches the inverse-variance optimum 1/sqrt(sum 1/var_i).

    Two frames, e = 0.01 and 0.04 s, x = 20 /s: v = 0.2 and 0.8 of full scale, F = 20,000 e-,
    r = 3 e-.  The variance of y_i/e_i is (x e_i F + r^2) / (F e_i)^2; the merged estimate's
    variance is 1 / sum of the inverses.  Checked on 200,000 samples (relative standard error of
    a standard deviation ~ 1/sqrt(2 N) = 0.16 %), tolerance 2 %.
    """
    rng = np.random.default_rng(42)
    s = Sensor(full_well_e=20000.0, read_noise_e=3.0)
    x, exposures, n = 20.0, [0.01, 0.04], 200_000
    frames = []
    for e in exposures:
        electrons = rng.poisson(x * e * s.full_well_e, n) + rng.normal(0, s.read_noise_e, n)
        frames.append(np.repeat((electrons / s.full_well_e).astype(np.float32)[:, None, None], 3, axis=2))
    radiance, _ = merge_bracket(frames, exposures, s)
    var_i = [(x * e * s.full_well_e + s.read_noise_e**2) / (s.full_well_e * e) ** 2 for e in exposures]
    optimum = np.sqrt(1 / sum(1 / v for v in var_i))
    assert np.std(radiance[..., 0]) == pytest.approx(optimum, rel=0.02)
    assert np.mean(radiance[..., 0]) == pytest.approx(x, rel=1e-3)
    naive = np.mean([f[..., 0] / e for f, e in zip(frames, exposures)], axis=0)
    assert np.std(radiance[..., 0]) < 0.8 * np.std(naive)  # better than the plain average of the two


def test_read_noise_zero_and_black_pixels_stay_finite():
    frames = [np.zeros((2, 2, 3), np.float32), np.zeros((2, 2, 3), np.float32)]
    r, c = merge_bracket(frames, [0.01, 0.1], Sensor(read_noise_e=0.0), clip_levels=[None, None])
    assert np.all(np.isfinite(r)) and np.all(r == 0) and not c.any()


def test_single_frame_bracket():
    frames = bracket(np.full((2, 2, 3), 7.0), [0.05])
    r, _ = merge_bracket(frames, [0.05], Sensor())
    np.testing.assert_allclose(r, 7.0, rtol=RTOL_EXACT)
