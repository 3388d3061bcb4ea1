"""Valid scans: what load_scan accepts and what ingest returns, on tiny synthetic lightstage-mini scans."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest

from svbrdf_tool.capture import Measurements, Scan, from_device_units, ingest, load_scan, texel_sampler
from svbrdf_tool.errors import MismatchError
from svbrdf_tool.io.images import write_exr, write_tiff16

from ._synth import CAMERA_PX, edit_manifest, mini_device, radiance_image, write_scan

RES = 32
# 16-bit quantisation of frames at >= 0.04 of full scale: < 1/65535/0.04 = 4e-4 relative
RTOL_16BIT = 1e-3


def expected(k, device=None, resolution=RES):
    """Bilinear samples of the synthetic radiance of pattern k (camera units/s = device units, identity calibration)."""
    s = texel_sampler(device or mini_device(), resolution)
    return s, s.sample(radiance_image(k))


def test_load_scan_fields(scan_dir):
    scan = load_scan(scan_dir)
    assert isinstance(scan, Scan)
    assert scan.n_patterns == 2 and scan.n_frames == 4 and scan.device.name == "lightstage-mini"
    assert scan.patterns.shape == (2, 768) and scan.patterns.dtype == np.float32
    assert scan.captures[1].frames[1].exposure_s == 0.016 and scan.captures[1].frames[1].pixel_format == "uint16"
    assert scan.dark is None and scan.sensor.saturation == 0.98
    assert load_scan(scan_dir / "scan.json").patterns_sha256 == scan.patterns_sha256


def test_ingest_values_and_shapes(scan_dir, capsys):
    m = ingest(scan_dir, resolution=RES)
    assert isinstance(m, Measurements)
    assert m.rgb.shape == (RES * RES, 2, 3) and m.rgb.dtype == np.float32
    assert m.positions_mm.shape == (RES * RES, 3) and m.mask.shape == (RES, RES) and m.mask.all()
    for k in range(2):
        s, want = expected(k)
        np.testing.assert_allclose(m.rgb[s.seen, k], want, rtol=RTOL_16BIT)
    np.testing.assert_allclose(m.gray, m.rgb.mean(-1), rtol=1e-6)
    rgb, pos = m.masked()
    assert rgb.shape == (RES * RES, 2, 3) and pos.shape == (RES * RES, 3)
    assert set(m.timings) == {"load", "geometry", "read", "merge", "rectify", "total"}
    json.dumps(m.summary())
    assert "ingest" in capsys.readouterr().err  # the progress bar


def test_capture_order_does_not_matter(scan_dir):
    """Captures listed in any order land in the column of their pattern row."""
    edit_manifest(scan_dir, lambda d: d["captures"].reverse())
    m = ingest(scan_dir, resolution=RES, progress=False)
    for k in range(2):
        s, want = expected(k)
        np.testing.assert_allclose(m.rgb[s.seen, k], want, rtol=RTOL_16BIT)


def test_external_patterns_with_the_same_hash(scan_dir, tmp_path):
    other = tmp_path / "model" / "patterns.npy"
    other.parent.mkdir()
    other.write_bytes((scan_dir / "patterns.npy").read_bytes())
    scan = load_scan(scan_dir, patterns=other)
    assert scan.patterns_path == other
    m = ingest(scan, resolution=8, patterns=other, progress=False)
    assert m.patterns_sha256 == scan.patterns_sha256


def test_external_patterns_checked_for_a_loaded_scan(scan_dir, tmp_path):
    from svbrdf_tool.patterns import save_patterns

    other = tmp_path / "p.npy"
    save_patterns(other, np.ones((2, 768)))
    with pytest.raises(MismatchError, match="p.npy"):
        ingest(load_scan(scan_dir), resolution=8, patterns=other, progress=False)


def test_device_file_and_fingerprint(scan_dir):
    dev = dataclasses.replace(mini_device(), name="my-stage", radiometric_scale=4.0)
    dev.save(scan_dir / "calib" / "device.json")
    edit_manifest(scan_dir, lambda d: d.update(device="calib/device.json", device_fingerprint=dev.fingerprint))
    m = ingest(scan_dir, resolution=RES, progress=False)
    assert m.device.name == "my-stage"
    s, want = expected(0)
    np.testing.assert_allclose(m.rgb[s.seen, 0], 4.0 * want, rtol=RTOL_16BIT)  # scale applied


def test_device_override(scan_dir):
    dev = dataclasses.replace(mini_device(), radiometric_scale=0.5)
    m = ingest(scan_dir, resolution=RES, device=dev, progress=False)
    s, want = expected(1)
    np.testing.assert_allclose(m.rgb[s.seen, 1], 0.5 * want, rtol=RTOL_16BIT)


def test_full_calibration_round_trip(tmp_path):
    """Frames rendered from known device units through flat field, colour matrix and scale come back exactly."""
    h = w = CAMERA_PX
    v, u = np.mgrid[0:h, 0:w]
    flat = np.stack([0.8 + 0.4 * u / w, 0.9 + 0.2 * v / h, np.ones((h, w))], -1).astype(np.float32)
    dev = dataclasses.replace(mini_device(), radiometric_scale=3.0, flat_field=flat,
                              color_matrix=np.array([[1.1, 0.05, 0.0], [0.02, 0.95, 0.03], [0.0, 0.1, 1.2]]))
    d = tmp_path / "scan"
    device_units = {k: radiance_image(k) for k in range(2)}
    write_scan(d, radiance=lambda k: from_device_units(device_units[k], dev))
    dev.save(d / "device.json")
    edit_manifest(d, lambda doc: doc.update(device="device.json"))
    m = ingest(d, resolution=RES, progress=False)
    for k in range(2):
        s = texel_sampler(dev, RES)
        np.testing.assert_allclose(m.rgb[s.seen, k], s.sample(device_units[k]), rtol=2e-3)


def test_windows_separators_and_dot_segments(scan_dir):
    def fix(d):
        d["captures"][0]["frames"][0]["file"] = "frames\\p00_e0.tif"
        d["captures"][0]["frames"][1]["file"] = "./frames/./p00_e1.tif"
    edit_manifest(scan_dir, fix)
    scan = load_scan(scan_dir)
    assert scan.captures[0].frames[0].path.name == "p00_e0.tif"


def test_symlink_inside_the_folder_is_fine(scan_dir):
    os.rename(scan_dir / "frames" / "p00_e0.tif", scan_dir / "p00_e0_real.tif")
    os.symlink(scan_dir / "p00_e0_real.tif", scan_dir / "frames" / "p00_e0.tif")
    assert load_scan(scan_dir).captures[0].frames[0].path.name == "p00_e0_real.tif"


def test_scan_folder_through_a_symlink(scan_dir, tmp_path):
    os.symlink(scan_dir, tmp_path / "link")
    assert load_scan(tmp_path / "link").n_patterns == 2


def test_partial_saturation_is_masked_with_a_warning(scan_dir):
    for i in range(2):  # a blown-out spot in every frame of pattern 1
        p = scan_dir / f"frames/p01_e{i}.tif"
        img = radiance_image(1) * [0.004, 0.016][i]
        img[120:130, 100:110] = 1.0
        write_tiff16(p, img)
    m = ingest(scan_dir, resolution=RES, progress=False)
    s = texel_sampler(mini_device(), RES)
    pix = s.pixels
    inside = (pix[:, 0] > 99 - 1) & (pix[:, 0] < 110) & (pix[:, 1] > 119 - 1) & (pix[:, 1] < 130)
    assert inside.any()
    assert not m.mask.ravel()[inside].any() and m.saturated.ravel()[inside].all()
    far = (pix[:, 0] < 90) | (pix[:, 0] > 120) | (pix[:, 1] < 110) | (pix[:, 1] > 140)
    assert m.mask.ravel()[far].all()
    assert any("captures[1] (pattern 1): 100 of" in w and "saturated" in w for w in m.warnings), m.warnings


def test_long_exposure_clipped_everywhere_still_merges(scan_dir):
    """A bracket whose long frame is blown out everywhere but whose short frame is fine gives the right values."""
    write_tiff16(scan_dir / "frames/p00_e1.tif", np.ones((CAMERA_PX, CAMERA_PX, 3)))
    m = ingest(scan_dir, resolution=RES, progress=False)
    s, want = expected(0)
    np.testing.assert_allclose(m.rgb[s.seen, 0], want, rtol=2e-3)  # the 0.004 s frame alone: ~0.04..0.2 of full scale
    assert m.mask.all()


def test_dark_frame_is_subtracted(tmp_path):
    dark_rate = np.float32(2.0)  # camera units per second of dark signal
    d = tmp_path / "scan"
    write_scan(d, radiance=lambda k: radiance_image(k) + dark_rate)
    write_tiff16(d / "dark.tif", np.full((CAMERA_PX, CAMERA_PX, 3), dark_rate * 0.1))
    edit_manifest(d, lambda doc: doc.update(dark={"file": "dark.tif", "exposure_s": 0.1}))
    m = ingest(d, resolution=RES, progress=False)
    s, want = expected(1)
    np.testing.assert_allclose(m.rgb[s.seen, 1], want, rtol=2e-3)


def test_exr_and_rgba_frames(tmp_path):
    d = tmp_path / "scan"
    write_scan(d, fmt="exr")
    img = radiance_image(0) * 0.004
    write_exr(d / "frames/p00_e0.exr", np.concatenate([img, np.ones_like(img[..., :1])], -1))  # RGBA
    m = ingest(d, resolution=RES, progress=False)
    for k in range(2):
        s, want = expected(k)
        np.testing.assert_allclose(m.rgb[s.seen, k], want, rtol=1e-5)  # float frames: no quantisation


def test_sensor_block_is_used(scan_dir):
    """sensor.saturation below the frames' values marks them clipped: all-clipped is then an error."""
    edit_manifest(scan_dir, lambda d: d.update(sensor={"saturation": 0.01, "full_well_e": 5000, "read_noise_e": 1}))
    from svbrdf_tool.errors import InputError

    with pytest.raises(InputError, match="saturated"):
        ingest(scan_dir, resolution=RES, progress=False)


def test_unseen_texels_warned(scan_dir):
    """A camera that sees only part of the sample: the rest is out of the mask, with a warning."""
    dev = mini_device()
    K = dev.camera.K.copy()
    K[0, 0] *= 2
    K[1, 1] *= 2
    zoomed = dataclasses.replace(dev, camera=dataclasses.replace(dev.camera, K=K))
    m = ingest(scan_dir, resolution=RES, device=zoomed, progress=False)
    assert 0 < m.mask.sum() < RES * RES
    assert np.all(m.rgb[~m.mask.ravel()] == 0)
    assert any("not seen by the camera" in w for w in m.warnings)
