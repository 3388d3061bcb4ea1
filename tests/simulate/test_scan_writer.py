"""Simulated scan folders: schema, brackets and their merge, noise, radiometry, determinism, atomicity."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from svbrdf_tool.capture import load_scan, merge_capture, read_frame, to_device_units
from svbrdf_tool.errors import InputError, OutputError
from svbrdf_tool.io.images import read_image
from svbrdf_tool.patterns import patterns_sha256
from svbrdf_tool.schema import validation_errors
from svbrdf_tool.simulate import (
    SensorModel,
    auto_bracket,
    random_pattern,
    render_camera,
    scaled_device,
    simulate,
)
from svbrdf_tool.simulate import scan_writer
from svbrdf_tool.svbrdf import SVBRDF

from .conftest import CAMERA_SCALE

#: A noise-free 16-bit bracket merges back to the rendered value within quantisation: one code value
#: (1/65535) of the longest unclipped frame, at >= 1/8 of full scale, is <= 1e-4 relative; median is far below.
MERGE_MEDIAN_RTOL = 1e-4
MERGE_MAX_RTOL = 2e-3  # darkest pixels: a code value of a dim pixel in the longest frame


def small(out, **kw):
    args = dict(material="leather", device="builtin:lightstage-mini", n_patterns=2, resolution=16, seed=0,
                camera_scale=CAMERA_SCALE / 2, workers=1, progress=False)  # 32 x 32 camera
    args.update(kw)
    return simulate(out, **args)


def frames_of(scan_dir):
    doc = json.loads((Path(scan_dir) / "scan.json").read_text())
    return doc, [read_image(Path(scan_dir) / f["file"], channels=3) for c in doc["captures"] for f in c["frames"]]


def test_scan_json_validates_and_loads(clean_scan):
    import jsonschema

    out, res = clean_scan
    doc = json.loads((out / "scan.json").read_text())
    assert validation_errors(doc, "scan") == []
    schema = json.loads((Path(__file__).parents[2] / "schemas" / "scan.schema.json").read_text())
    jsonschema.validate(doc, schema)
    scan = load_scan(out)  # the ingestion helper's loader accepts it
    assert scan.n_patterns == 4 and len(scan.captures) == 4
    assert doc["patterns"]["sha256"] == patterns_sha256(np.load(out / "patterns.npy"))
    assert doc["ground_truth"] == "gt" and doc["device_fingerprint"] == scan.device.fingerprint
    assert doc["device"] == "device.json"  # camera scaled: a copy of the device travels with the scan
    assert set(doc["sensor"]) == {"saturation", "full_well_e", "read_noise_e"}
    gt = SVBRDF.load(out / "gt")
    assert gt.resolution == 32 and gt.meta["material"] == "brushed"
    assert res.n_captures == 4 and res.n_holdout == 1


def test_brackets_capture_highlights_and_merge_back(clean_scan):
    out, _ = clean_scan
    scan = load_scan(out)
    gt = SVBRDF.load(out / "gt")
    view = render_camera(gt, scan.device, scan.patterns)
    for cap in scan.captures:
        exps = [f.exposure_s for f in cap.frames]
        assert len(exps) >= 3 and exps == sorted(exps)
        np.testing.assert_allclose(np.diff(np.log(exps)), np.log(8), atol=1e-3)  # factors of 8 (4 digits)
        frames = [read_frame(f) for f in cap.frames]
        assert frames[0].max() < 0.98  # the shortest frame holds the highlights unclipped
        assert frames[-1].max() >= 0.98 or len(exps) == 3
        merged = merge_capture(cap, scan.sensor)
        got = to_device_units(merged.radiance, scan.device)[view.mask]
        want = view.images[cap.pattern][view.mask]
        rel = np.abs(got - want) / want
        assert np.median(rel) < MERGE_MEDIAN_RTOL and rel.max() < MERGE_MAX_RTOL


def test_auto_bracket_rule():
    rate = np.full((100, 100, 3), 100.0, np.float32)
    rate[0, 0] = 100.0 * 8 ** 4  # one highlight pixel (0.01 %: above the 99th percentile), 4096x brighter
    mask = np.ones((100, 100), bool)
    exps, clipped = auto_bracket(rate, mask)
    assert exps[-1] == pytest.approx(scan_writer.AUTO_TARGET / 100.0, rel=1e-3)
    assert rate.max() * exps[0] < scan_writer.HIGHLIGHT_LEVEL and not clipped
    assert len(exps) == 5  # 3 or 4 frames would clip the highlight: 409600 * 0.008 / 8^3 = 6.4
    exps, _ = auto_bracket(np.full((4, 4, 3), 5.0, np.float32), np.ones((4, 4), bool))
    assert len(exps) == scan_writer.MIN_BRACKET


def test_noise_statistics_match_the_sensor_model():
    sensor = SensorModel(full_well_e=20000.0, read_noise_e=3.0)
    rate = np.full((200, 200, 3), 0.25, np.float32)
    v = scan_writer._frame_values(rate, 1.0, None, sensor, np.random.default_rng(0), noise=True, clip=True)
    e = (v - 0.25) * 20000
    want_sd = np.sqrt(0.25 * 20000 + 9)  # Poisson + read noise, electrons
    assert abs(e.std() / want_sd - 1) < 0.02  # 120k samples: the sd estimate is good to ~0.3 %
    assert abs(e.mean()) < 1.0
    dark = scan_writer._frame_values(np.zeros((200, 200, 3), np.float32), 1.0, None, sensor,
                                     np.random.default_rng(1), noise=True, clip=False)
    assert abs(dark.std() * 20000 / 3.0 - 1) < 0.02
    hot = scan_writer._frame_values(np.full((4, 4, 3), 5.0, np.float32), 1.0, None, sensor,
                                    np.random.default_rng(2), noise=True, clip=True)
    assert np.all(hot == 1.0)  # saturation clipping at full scale


def test_deterministic_with_seed(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    small(a, seed=4)
    small(b, seed=4)
    small(c, seed=5)
    da, fa = frames_of(a)
    db, fb = frames_of(b)
    dc, fc = frames_of(c)
    for x, y in zip(fa, fb):
        np.testing.assert_array_equal(x, y)
    strip = lambda d: {**d, "meta": {**d["meta"], "simulator": {k: v for k, v in d["meta"]["simulator"].items()
                                                                  if k not in ("timings_s",)}}}
    assert strip(da) == strip(db)
    assert any(not np.array_equal(x, y) for x, y in zip(fa, fc))
    assert np.array_equal(np.load(a / "patterns.npy"), np.load(b / "patterns.npy"))


def test_random_and_holdout_patterns_are_reproducible(clean_scan, mini):
    out, _ = clean_scan
    doc = json.loads((out / "scan.json").read_text())
    sim = doc["meta"]["simulator"]
    assert sim["patterns"] == "random"
    P = np.load(out / "patterns.npy")
    for row, s in enumerate(sim["pattern_seeds"]):
        np.testing.assert_array_equal(P[row], random_pattern(s, mini.n_leds))
    hold = doc["meta"]["holdout"]
    H = np.load(out / hold["patterns"]["file"])
    assert hold["patterns"]["sha256"] == patterns_sha256(H)
    cap = hold["captures"][0]
    np.testing.assert_array_equal(H[cap["pattern"]], random_pattern(cap["pattern_seed"], mini.n_leds))
    assert not any((H[0] == P[k]).all() for k in range(len(P)))
    assert len(doc["captures"]) == len(P)  # held-out captures are not in captures


def test_sparse_random_patterns():
    p = random_pattern(7, 12288, "sparse")
    on = p > 0
    assert 0.01 < on.mean() < 0.03 and p[on].min() >= 128 / 255 and p.max() <= 1
    np.testing.assert_array_equal(p, random_pattern(7, 12288, "sparse"))
    assert not np.array_equal(p, random_pattern(8, 12288, "sparse"))
    assert (random_pattern(3, 5, "sparse") > 0).any()  # at least one LED on
    with pytest.raises(InputError, match="valid kinds"):
        random_pattern(1, 10, "dense")


def test_colour_matrix_flat_field_and_dark_frame_invert_exactly(tmp_path, mini):
    dev = scaled_device(mini, CAMERA_SCALE)
    H, W = dev.camera.height, dev.camera.width
    yy, xx = np.mgrid[0:H, 0:W]
    flat = (0.8 + 0.4 * (xx / W))[..., None].repeat(3, -1).astype(np.float32)
    cm = np.array([[1.1, 0.05, 0.0], [0.02, 0.95, 0.03], [0.0, 0.04, 1.2]])
    dev = replace(dev, color_matrix=cm, flat_field=flat, radiometric_scale=2.5)
    out = tmp_path / "cal"
    simulate(out, material="paper", device=dev, n_patterns=2, resolution=32, noise=False, dark=True, workers=1,
             progress=False)
    scan = load_scan(out)
    assert scan.dark is not None and (out / "device.json").exists()
    np.testing.assert_allclose(scan.device.flat_field, flat, rtol=1e-6)
    dark = read_frame(scan.dark)
    assert dark.mean() > 0  # the dark current is there ...
    view = render_camera(SVBRDF.load(out / "gt"), scan.device, scan.patterns)
    for cap in scan.captures:
        got = to_device_units(merge_capture(cap, scan.sensor, dark, scan.dark.exposure_s).radiance, scan.device)
        want = view.images[cap.pattern]
        rel = np.abs(got - want)[view.mask] / np.abs(want)[view.mask].mean()
        assert np.median(rel) < MERGE_MEDIAN_RTOL * 10  # ... and subtracted: exact up to 16-bit quantisation


def test_exr_frames_are_float_unclipped(tmp_path):
    out = tmp_path / "exr"
    small(out, fmt="exr", noise=False)
    scan = load_scan(out)
    for cap in scan.captures:
        assert len(cap.frames) == 1 and cap.frames[0].is_float  # auto: one frame at the longest exposure
    over = tmp_path / "exr_over"
    small(over, fmt="exr", noise=False, exposures="1.0")  # far over full scale
    scan_over = load_scan(over)
    v = read_frame(scan_over.captures[0].frames[0])
    assert v.max() > 10.0  # float frames are not clipped
    np.testing.assert_allclose(v, read_frame(scan.captures[0].frames[0]) * (1.0 / scan.captures[0].frames[0].exposure_s),
                               rtol=1e-5, atol=1e-6)


def test_fixed_exposure_list(tmp_path):
    out = tmp_path / "fixed"
    small(out, exposures="0.0001, 0.001")
    doc = json.loads((out / "scan.json").read_text())
    assert all([f["exposure_s"] for f in c["frames"]] == [0.0001, 0.001] for c in doc["captures"])


def test_patterns_file_is_copied_and_checked(tmp_path, mini):
    from svbrdf_tool.patterns import save_patterns

    p = tmp_path / "p.npy"
    sha = save_patterns(p, np.random.default_rng(0).integers(0, 256, (2, mini.n_leds)) / 255)
    out = tmp_path / "withp"
    res = small(out, patterns=p)
    assert res.notes == [] and json.loads((out / "scan.json").read_text())["patterns"]["sha256"] == sha
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((2, 12288), np.float32))
    with pytest.raises(InputError, match="768 LEDs"):
        small(tmp_path / "never", patterns=bad)
    assert not (tmp_path / "never").exists()


def test_failure_leaves_no_half_written_folder(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = scan_writer.write_tiff16

    def failing(path, values):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError(28, "No space left on device", str(path))
        return real(path, values)

    monkeypatch.setattr(scan_writer, "write_tiff16", failing)
    out = tmp_path / "scan"
    with pytest.raises(OutputError):
        small(out)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temp folder left behind either

    monkeypatch.setattr(scan_writer, "write_tiff16", real)
    small(out)  # a complete scan ...
    before = (out / "scan.json").read_text()
    calls["n"] = 0
    monkeypatch.setattr(scan_writer, "write_tiff16", failing)
    with pytest.raises(OutputError):
        small(out, seed=9)
    assert (out / "scan.json").read_text() == before  # ... survives a failed rewrite untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan"]


def test_refuses_to_replace_a_foreign_folder(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(OutputError):
        small(out)
    assert (out / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("kw, match", [
    (dict(material=None), "exactly one"),
    (dict(maps="somewhere"), "exactly one"),
    (dict(material="wod"), "valid materials"),
    (dict(exposures="fast"), "exposures"),
    (dict(exposures="0,1"), "exposures"),
    (dict(fmt="png"), "format"),
    (dict(device="builtin:nope"), "unknown device preset"),
])
def test_bad_arguments(tmp_path, kw, match):
    with pytest.raises(InputError, match=match):
        small(tmp_path / "x", **kw)
    assert not (tmp_path / "x").exists()


def test_maps_folder_input(tmp_path, clean_scan):
    out_scan, _ = clean_scan
    out = tmp_path / "from_maps"
    simulate(out, maps=out_scan / "gt", device="builtin:lightstage-mini", n_patterns=2, camera_scale=CAMERA_SCALE,
             noise=False, workers=1, progress=False)
    doc = json.loads((out / "scan.json").read_text())
    assert doc["meta"]["simulator"]["source"] == "maps"
    gt = SVBRDF.load(out / "gt")
    np.testing.assert_array_equal(gt.roughness, SVBRDF.load(out_scan / "gt").roughness)
