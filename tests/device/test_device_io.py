"""Device files: save/load round trips, the fingerprint, and validation errors that name the field.

The fingerprints of the built-in presets are goldens (``tests/references/device_fingerprints.json``,
rewritten only by ``pytest --regen-goldens``): models record the fingerprint of the device
they were trained for, so a silent change of a preset's geometry must fail here.
"""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest

from svbrdf_tool.device import DEVICE_PRESETS, device_from_json, load_device
from svbrdf_tool.errors import InputError

GOLDEN = "device_fingerprints.json"


@pytest.fixture(scope="module")
def mini():
    return load_device("builtin:lightstage-mini")


def _same_device(a, b):
    for name in ("led_positions_mm", "led_normals", "led_intensity", "led_groups", "led_panel_rc",
                 "sample_size_mm", "color_matrix"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("K", "R", "t", "dist"):
        np.testing.assert_array_equal(getattr(a.camera, name), getattr(b.camera, name), err_msg=f"camera.{name}")
    assert (a.camera.width, a.camera.height) == (b.camera.width, b.camera.height)
    assert a.radiometric_scale == b.radiometric_scale
    assert a.fingerprint == b.fingerprint


def _decorated(mini):
    """The mini preset with every optional part set: intensities, Psi table, distortion, radiometry, flat field."""
    rng = np.random.default_rng(40)
    cam = dataclasses.replace(mini.camera, dist=np.array([-0.1, 0.02, 0.001, -0.002, 0.0]))
    flat = rng.uniform(0.8, 1.2, (cam.height, cam.width, 3)).astype(np.float32)
    return dataclasses.replace(
        mini,
        name="decorated",
        led_intensity=rng.uniform(0.5, 2.0, (mini.n_leds, 3)),
        angular_cos=np.linspace(0.0, 1.0, 11),
        angular_value=np.linspace(0.3, 1.0, 11),
        camera=cam,
        radiometric_scale=0.0125,
        color_matrix=np.array([[1.1, -0.05, 0.0], [0.02, 0.95, 0.03], [0.0, -0.1, 1.2]]),
        flat_field=flat,
    )


def _write(tmp_path, doc, name="device.json"):
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


def _error(path) -> str:
    with pytest.raises(InputError) as e:
        load_device(path)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


# ---------------------------------------------------------------- round trips
@pytest.mark.parametrize("name", sorted(DEVICE_PRESETS))
def test_save_load_round_trip_keeps_fingerprint(tmp_path, name):
    d = load_device(name)
    path = d.save(tmp_path / "dev" / "device.json")
    assert path.exists() and path.with_suffix(".npz").exists()
    back = load_device(path)
    assert back.name == name
    _same_device(d, back)
    assert load_device(tmp_path / "dev").fingerprint == d.fingerprint  # a folder means its device.json


def test_round_trip_with_every_optional_part(tmp_path, mini):
    d = _decorated(mini)
    back = load_device(d.save(tmp_path / "device.json"))
    _same_device(d, back)
    np.testing.assert_array_equal(back.angular_cos, d.angular_cos)
    np.testing.assert_array_equal(back.angular_value, d.angular_value)
    np.testing.assert_array_equal(back.flat_field, d.flat_field)
    assert back.fingerprint != mini.fingerprint


def test_inline_json_round_trip(tmp_path, mini):
    path = _write(tmp_path, mini.to_json())
    _same_device(mini, load_device(path))
    _same_device(mini, device_from_json(json.loads(path.read_text()), path=path))


def test_relative_path_resolves_against_base_dir(tmp_path, mini):
    mini.save(tmp_path / "rig" / "calib.json")
    assert load_device("calib.json", base_dir=tmp_path / "rig").fingerprint == mini.fingerprint


# --------------------------------------------------------------- fingerprint
def test_fingerprint_is_sha256_hex(mini):
    assert len(mini.fingerprint) == 64 and int(mini.fingerprint, 16) >= 0


def test_fingerprint_changes_when_an_led_moves(mini):
    pos = mini.led_positions_mm.copy()
    pos[17, 2] += 0.01  # a hundredth of a millimetre
    assert dataclasses.replace(mini, led_positions_mm=pos).fingerprint != mini.fingerprint


@pytest.mark.parametrize(
    "change", ["intensity", "normal", "group", "K", "t", "dist", "size", "scale", "color", "sample"]
)
def test_fingerprint_covers_the_content(mini, change):
    if change == "intensity":
        v = mini.led_intensity.copy()
        v[3, 1] = 1.001
        d = dataclasses.replace(mini, led_intensity=v)
    elif change == "normal":
        v = mini.led_normals.copy()
        v[0] = [0.0, 0.01, -1.0]
        d = dataclasses.replace(mini, led_normals=v)
    elif change == "group":
        v = mini.led_groups.copy()
        v[[0, 767]] = v[[767, 0]]
        d = dataclasses.replace(mini, led_groups=v)
    elif change in ("K", "t", "dist", "size"):
        cam = mini.camera
        kw = {"K": dict(K=cam.K * [[1.001], [1], [1]]), "t": dict(t=cam.t + [0, 0, 0.1]),
              "dist": dict(dist=np.array([1e-4, 0, 0, 0, 0])), "size": dict(width=cam.width + 2)}[change]
        d = dataclasses.replace(mini, camera=dataclasses.replace(cam, **kw))
    elif change == "scale":
        d = dataclasses.replace(mini, radiometric_scale=2.0)
    elif change == "color":
        d = dataclasses.replace(mini, color_matrix=np.diag([1.0, 1.0, 1.01]))
    else:
        d = dataclasses.replace(mini, sample_size_mm=np.array([200.0, 150.0]))
    assert d.fingerprint != mini.fingerprint


def test_fingerprint_ignores_the_name(mini):
    assert dataclasses.replace(mini, name="renamed").fingerprint == mini.fingerprint


def test_preset_fingerprints_match_goldens(golden_dir, regen_goldens):
    got = {name: load_device(name).fingerprint for name in sorted(DEVICE_PRESETS)}
    path = golden_dir / GOLDEN
    if regen_goldens:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(path.read_text())
    assert got == want, f"preset fingerprints changed; if intended, rerun with --regen-goldens ({path})"


# ------------------------------------------------------------ validation errors
@pytest.fixture
def doc(mini):
    return copy.deepcopy(mini.to_json())


def test_bad_k_shape_names_camera_k(tmp_path, doc):
    doc["camera"]["K"] = [[1000.0, 0.0, 128.0], [0.0, 1000.0, 128.0]]
    msg = _error(_write(tmp_path, doc))
    assert "camera.K" in msg and "device.json" in msg
    doc["camera"]["K"] = [[1000.0, 0.0], [0.0, 1000.0], [0.0, 0.0]]
    assert "camera.K[0]" in _error(_write(tmp_path, doc))


def test_missing_camera_is_named(tmp_path, doc):
    del doc["camera"]
    assert "missing required field 'camera'" in _error(_write(tmp_path, doc))


def test_negative_intensity_is_named(tmp_path, doc):
    doc["leds"]["intensity"][5] = [1.0, -0.5, 1.0]
    assert "leds.intensity" in _error(_write(tmp_path, doc))


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(InputError) as e:
        load_device("builtin:lightstage-9000")
    msg = str(e.value)
    assert "lightstage-9000" in msg
    for name in DEVICE_PRESETS:
        assert name in msg


def test_missing_file_lists_the_presets(tmp_path):
    msg = _error(tmp_path / "nope.json")
    assert "nope.json" in msg and "lightstage-12288" in msg


def test_malformed_json_names_line_and_column(tmp_path):
    path = tmp_path / "device.json"
    path.write_text('{\n  "format": "svbrdf-tool/device",\n  "version" 1\n}\n')
    msg = _error(path)
    assert "line 3 column 13" in msg and "device.json" in msg


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d["leds"]["normals"].pop(), "leds.normals"),
        (lambda d: d["leds"]["positions_mm"][0].__setitem__(0, float("nan")), "leds.positions_mm[0][0]"),
        (lambda d: d["leds"]["normals"].__setitem__(2, [0.0, 0.0, 0.0]), "leds.normals"),
        (lambda d: d["leds"].__setitem__("count", 767), "leds.count"),
        (lambda d: d["leds"]["groups"].__setitem__(0, 1000), "leds.groups"),
        (lambda d: d["leds"]["groups"].__setitem__(0, -1), "leds.groups[0]"),
        (lambda d: d["camera"].__setitem__("R", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 2.0]]), "camera.R"),
        (lambda d: d["camera"]["K"].__setitem__(0, [-5.0, 0.0, 128.0]), "camera.K"),
        (lambda d: d["camera"].__setitem__("width", 0), "camera.width"),
        (lambda d: d["camera"].__setitem__("distortion", [0.1, 0.0]), "camera.distortion"),
        (lambda d: d["camera"].__setitem__("focal", 3.0), "camera.focal"),
        (lambda d: d["sample"].__setitem__("size_mm", [200.0, -1.0]), "sample.size_mm[1]"),
        (lambda d: d["radiometry"].__setitem__("scale", 0), "radiometry.scale"),
        (lambda d: d.__setitem__("format", "something-else"), "format"),
        (lambda d: d["leds"].__setitem__("angular_profile", {"cos": [0.0, 0.5, 0.4], "value": [1, 1, 1]}),
         "leds.angular_profile"),
    ],
    ids=lambda v: v if isinstance(v, str) else "",
)
def test_validation_errors_name_the_field(tmp_path, doc, mutate, field):
    mutate(doc)
    msg = _error(_write(tmp_path, doc))
    assert field in msg, msg


def test_missing_arrays_file_is_named(tmp_path, mini):
    path = mini.save(tmp_path / "device.json")
    path.with_suffix(".npz").unlink()
    assert "device.npz" in _error(path)


def test_arrays_file_of_the_wrong_length_is_named(tmp_path, mini):
    path = mini.save(tmp_path / "device.json")
    with np.load(path.with_suffix(".npz")) as z:
        arrays = dict(z)
    arrays["normals"] = arrays["normals"][:-1]
    np.savez(path.with_suffix(".npz"), **arrays)
    assert "leds.normals" in _error(path)


def test_flat_field_of_the_wrong_size_is_named(tmp_path, mini):
    d = dataclasses.replace(mini, flat_field=np.ones((10, 10, 3), np.float32))
    path = d.save(tmp_path / "device.json")
    assert "radiometry.flat_field" in _error(path)
