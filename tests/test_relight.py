"""Relighting and photo validation: metrics, relit images, the validation figure, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from svbrdf_tool.cli import main
from svbrdf_tool.errors import InputError
from svbrdf_tool.io.images import read_image
from svbrdf_tool.relight import (
    ERROR_RANGE,
    psnr,
    relight,
    relight_to_file,
    resolve_pattern,
    ssim,
    tonemap,
    validate,
)
from svbrdf_tool.simulate import random_pattern, scaled_device, simulate
from svbrdf_tool.svbrdf import SVBRDF

CAMERA_SCALE = 0.25  # lightstage-mini's 256^2 camera -> 64^2


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """A noise-free and a noisy wood scan (same seed, same material) with 2 held-out captures, and leather."""
    root = tmp_path_factory.mktemp("relight")
    kw = dict(device="builtin:lightstage-mini", n_patterns=3, resolution=32, camera_scale=CAMERA_SCALE,
              holdout=2, holdout_kind="sparse", seed=1, workers=1, progress=False)
    simulate(root / "clean", material="wood", noise=False, **kw)
    simulate(root / "noisy", material="wood", noise=True, dark=True, **kw)
    simulate(root / "other", material="leather", noise=False, **kw)
    return root


def _run(capsys, *args):
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return (e.value.code, *capsys.readouterr())


# ------------------------------------------------------------------ metrics
def test_ssim_and_psnr_reference_values():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (40, 50))
    assert ssim(a, a)[0] == pytest.approx(1.0, abs=1e-12)
    s_ab, s_ba = ssim(a, a * 0.5)[0], ssim(a * 0.5, a)[0]
    assert s_ab == pytest.approx(s_ba, abs=1e-12) and s_ab < 0.99  # symmetric, and a contrast change costs
    noisy = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1)
    assert ssim(a, noisy)[0] < ssim(a, np.clip(a + rng.normal(0, 0.01, a.shape), 0, 1))[0]
    # constant images: SSIM = (2 m1 m2 + C1) / (m1^2 + m2^2 + C1) with C1 = (0.01)^2
    s_const = ssim(np.full((20, 20), 0.5), np.full((20, 20), 0.25))[0]
    assert s_const == pytest.approx((2 * 0.5 * 0.25 + 1e-4) / (0.25 + 0.0625 + 1e-4), rel=1e-9)
    assert psnr(np.zeros((5, 5)), np.full((5, 5), 0.1)) == pytest.approx(20.0)
    assert psnr(a, a) == float("inf")
    m = np.zeros((5, 5), bool)
    m[0] = True
    b = np.zeros((5, 5))
    b[1:] = 1.0  # differences outside the mask do not count
    assert psnr(np.zeros((5, 5)), b, m) == float("inf")


def test_tonemap():
    t = tonemap(np.array([0.0, 0.5, 1.0, 4.0]), 1.0)
    assert t[0] == 0 and t[2] == pytest.approx(1.0) and t[3] == pytest.approx(1.0)
    assert t[1] == pytest.approx(1.055 * 0.5 ** (1 / 2.4) - 0.055, rel=1e-6)


# ----------------------------------------------------------------- relight
def test_relight_single_led_is_the_lambertian_hand_value(mini_device):
    dev = scaled_device(mini_device, CAMERA_SCALE)
    R = 8
    ones = lambda v: np.broadcast_to(np.float32(v), (R, R, len(v))).copy()
    sv = SVBRDF(diffuse_albedo=ones((0.6, 0.4, 0.2)), specular_albedo=ones((0, 0, 0)), normal=ones((0, 0, 1)),
                tangent=ones((1, 0, 0)), roughness=ones((0.2, 0.2)), mask=np.ones((R, R), bool))
    p, src = resolve_pattern(dev, led=40)
    assert src == {"kind": "led", "led": 40}
    img = relight(sv, dev, p)
    v, u = np.argwhere(img.mask)[len(np.argwhere(img.mask)) // 2]
    cam = dev.camera
    d = (np.linalg.inv(cam.K) @ [u, v, 1.0]) @ cam.R
    x = cam.centre_mm + (-cam.centre_mm[2] / d[2]) * d
    wl = dev.led_positions_mm[40] - x
    r = np.linalg.norm(wl)
    hand = np.array([0.6, 0.4, 0.2]) / np.pi * (wl[2] / r) * max(-(wl / r) @ dev.led_normals[40], 0) / (r / 1000) ** 2
    np.testing.assert_allclose(img.image[v, u], hand, rtol=1e-4)
    cam_img = relight(sv, dev, p, units="camera", exposure_s=0.5)  # identity radiometry: x 0.5
    np.testing.assert_allclose(cam_img.image, img.image * 0.5, rtol=1e-6)


def test_pattern_choices(mini_device, tmp_path):
    P = np.random.default_rng(0).integers(0, 256, (3, mini_device.n_leds)) / 255.0
    np.save(tmp_path / "p.npy", P.astype(np.float32))
    p, src = resolve_pattern(mini_device, pattern=tmp_path / "p.npy", row=2)
    np.testing.assert_allclose(p, P[2], atol=1e-7)
    p, src = resolve_pattern(mini_device, pattern_seed=77)
    np.testing.assert_array_equal(p, random_pattern(77, mini_device.n_leds))
    for bad in (dict(), dict(led=1, pattern_seed=2), dict(led=10 ** 6), dict(pattern=tmp_path / "p.npy", row=3)):
        with pytest.raises(InputError):
            resolve_pattern(mini_device, **bad)


def test_relight_reproduces_a_simulated_holdout_frame(scans):
    """relight --pattern-seed of a held-out capture == that capture's noise-free photo, per frame."""
    doc = json.loads((scans / "clean" / "scan.json").read_text())
    cap = doc["meta"]["holdout"]["captures"][1]
    out = scans / "relit.exr"
    info = relight_to_file(scans / "clean" / "gt", out, device=scans / "clean" / "device.json",
                           pattern_seed=cap["pattern_seed"], pattern_kind=cap["pattern_kind"], units="camera", exposure_s=cap["frames"][0]["exposure_s"],
                           workers=1, progress=False)
    assert info["units"] == "camera"
    relit = read_image(out, channels=3)
    frame = read_image(scans / "clean" / cap["frames"][0]["file"], channels=3)  # shortest: nothing clipped
    np.testing.assert_allclose(relit, frame, atol=1.0 / 65535)  # one 16-bit code value


# ---------------------------------------------------------------- validate
def test_validate_ground_truth_against_its_own_scan(scans, tmp_path):
    fig = tmp_path / "fig.png"
    r = validate(scans / "clean" / "gt", scans / "clean", holdout=0, output=fig, workers=1, progress=False)
    assert r["capture"]["kind"] == "holdout" and r["capture"]["used_for_reconstruction"] is False
    assert r["capture"]["pattern_kind"] == "sparse"
    assert r["ssim"] > 0.999 and r["psnr_db"] > 45  # noise-free: only 16-bit quantisation differs
    noisy = validate(scans / "noisy" / "gt", scans / "noisy", holdout=0, workers=1, progress=False)
    assert 0.9 < noisy["ssim"] < r["ssim"] and noisy["psnr_db"] < r["psnr_db"]
    wrong = validate(scans / "other" / "gt", scans / "clean", holdout=0, workers=1, progress=False)
    assert wrong["ssim"] < noisy["ssim"] - 0.1 and wrong["psnr_db"] < noisy["psnr_db"] - 10
    img = read_image(fig, channels=3)
    w, h = r["size"]
    assert img.shape[1] == 3 * w + 2 * max(2, w // 64) and img.shape[0] > h
    doc = json.loads(fig.with_suffix(".json").read_text())
    assert doc["ssim"] == r["ssim"] and doc["figure_layout"] == ["photo", "ours", "error"]
    assert doc["error_panel"].endswith(str(ERROR_RANGE))


def test_validate_on_a_capture_and_downsampled(scans):
    r = validate(scans / "clean" / "gt", scans / "clean", capture=1, downsample=2, workers=1, progress=False)
    assert r["capture"]["used_for_reconstruction"] is True and r["size"] == [32, 32]
    assert r["ssim"] > 0.95  # box-averaged photo vs point-sampled render: wood rings (2.6 mm) vs 6 mm blocks


@pytest.mark.parametrize("kw, match", [
    (dict(), "exactly one"),
    (dict(capture=0, holdout=0), "exactly one"),
    (dict(capture=9), "outside"),
    (dict(holdout=5), "outside"),
    (dict(capture=0, downsample=3), "downsample"),
])
def test_validate_errors(scans, kw, match):
    with pytest.raises(InputError, match=match):
        validate(scans / "clean" / "gt", scans / "clean", workers=1, progress=False, **kw)


# --------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_relight_and_validate_cli(scans, tmp_path, capsys):
    code, out, err = _run(capsys, "relight", scans / "clean" / "gt", "--led", 3,
                          "--workers", 1, "-o", tmp_path / "led.png", "-q")
    assert code == 0, err
    info = json.loads(out)
    assert info["pattern"] == {"kind": "led", "led": 3} and (tmp_path / "led.png").exists()
    # the default device is the scan's (gt/svbrdf.json records ../device.json): mini with the 64^2 camera
    assert info["device"] == "lightstage-mini" and info["size"] == [64, 64]
    code, out, err = _run(capsys, "validate", scans / "clean" / "gt", scans / "clean", "--holdout", 1,
                          "--workers", 1, "-o", tmp_path / "v.png", "-q")
    assert code == 0, err
    assert out.startswith("SSIM ") and float(out.split()[1]) > 0.99 and "PSNR" in out and (tmp_path / "v.json").exists()
    code, out, err = _run(capsys, "validate", scans / "clean" / "gt", scans / "clean", "-q")
    assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1
    code, out, err = _run(capsys, "relight", scans / "clean" / "gt", "--pattern-seed", 1, "-o", tmp_path / "x.tif")
    assert code == 2 and ".exr" in err


@pytest.fixture(scope="module")
def mini_device():
    from svbrdf_tool.device import load_device

    return load_device("builtin:lightstage-mini")
