"""Property-based tests (hypothesis) of the device parser (bad input, docs/production.md).

The scan manifest parser's properties live in tests/capture/test_properties.py;
this file adds the device file: any mutation of a valid device.json (a value
replaced by any JSON value anywhere, a key deleted or added, the text cut or a
byte changed, the .npz beside it damaged) either loads or raises
:class:`SvbrdfError` with a one-line message -- never another exception.
"""

from __future__ import annotations

import copy
import json
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from svbrdf_tool.device import load_device
from svbrdf_tool.device.model import Device
from svbrdf_tool.errors import SvbrdfError

from ._util import json_get as _get
from ._util import json_paths as _paths
from ._util import json_set as _set

N_LEDS = 8

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=3),
    max_leaves=10,
)
SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def small_device_doc() -> dict:
    """lightstage-mini's camera and sample with its first 8 LEDs inline (2 groups): small, valid."""
    doc = load_device("builtin:lightstage-mini").to_json()
    full = load_device("builtin:lightstage-mini")
    doc["leds"] = {
        "count": N_LEDS,
        "positions_mm": full.led_positions_mm[:N_LEDS].tolist(),
        "normals": full.led_normals[:N_LEDS].tolist(),
        "intensity": full.led_intensity[:N_LEDS].tolist(),
        "groups": [i // 4 for i in range(N_LEDS)],
        "panel_rc": full.led_panel_rc[:N_LEDS].tolist(),
        "angular_profile": {"cos": [0.0, 0.5, 1.0], "value": [0.2, 0.8, 1.0]},
    }
    return doc


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("device-props")
    doc = small_device_doc()
    (d / "device.json").write_text(json.dumps(doc))
    assert isinstance(load_device(d / "device.json"), Device)  # control: the unmutated file loads
    dev = load_device("builtin:lightstage-mini")
    dev.save(d / "arrays" / "device.json")  # the .npz form
    assert load_device(d / "arrays" / "device.json").n_leds == dev.n_leds
    return d, doc


def _loads_or_one_line_error(path: Path):
    try:
        dev = load_device(path)
    except SvbrdfError as e:
        assert "\n" not in str(e), str(e)
        return None
    assert dev.n_leds >= 1
    assert len(dev.fingerprint) == 64  # a loaded device is usable: its identity can be computed
    return dev


@pytest.mark.slow
@SETTINGS
@given(data=st.data())
def test_any_value_anywhere(base, tmp_path, data):
    d, doc = base
    paths = list(_paths(doc))
    path = data.draw(st.sampled_from(paths), label="path")
    mutated = _set(copy.deepcopy(doc), path, data.draw(JSON, label="value"))
    f = tmp_path / "device.json"
    f.write_text(json.dumps(mutated, allow_nan=True))
    _loads_or_one_line_error(f)


EDGE_NUMBERS = st.sampled_from([2**63, -2**63 - 1, 2**70, 2**1100, -(2**1100), -1, 0, 1e308, -1e308, 5e-324,
                                 float("nan"), float("inf"), float("-inf"), True, 0.5, "1"]) | st.integers() | st.floats()


@pytest.mark.slow
@pytest.mark.filterwarnings("error::RuntimeWarning")  # an absurd magnitude is refused before numpy can overflow
@SETTINGS
@given(data=st.data())
def test_any_number_replaced_by_an_edge_value(base, tmp_path, data):
    """Numbers are most of a device file: each numeric leaf gets huge, tiny, negative, non-finite or mistyped values."""
    d, doc = base
    leaves = [p for p in _paths(doc) if p and isinstance(_get(doc, p), (int, float)) and not isinstance(_get(doc, p), bool)]
    mutated = copy.deepcopy(doc)
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        _set(mutated, data.draw(st.sampled_from(leaves), label="leaf"), data.draw(EDGE_NUMBERS, label="value"))
    f = tmp_path / "device.json"
    f.write_text(json.dumps(mutated, allow_nan=True))
    _loads_or_one_line_error(f)


@pytest.mark.parametrize("where, value, named", [
    (("leds", "positions_mm", 0, 2), 1e308, "leds.positions_mm holds 1e+308 mm; magnitudes up to 100000 mm"),
    (("leds", "normals", 1, 0), -2e7, "leds.normals holds -2e+07"),
    (("camera", "t", 2), 3e5, "camera.t holds 300000 mm"),
    (("camera", "K", 0, 0), 1e300, "camera.K holds 1e+300"),
])
def test_absurd_magnitudes_are_refused_by_name(base, tmp_path, where, value, named):
    d, doc = base
    f = tmp_path / "device.json"
    f.write_text(json.dumps(_set(copy.deepcopy(doc), where, value)))
    with pytest.raises(SvbrdfError, match=re.escape(named)):
        load_device(f)


@pytest.mark.slow
@SETTINGS
@given(data=st.data())
def test_keys_deleted_or_added(base, tmp_path, data):
    d, doc = base
    mutated = copy.deepcopy(doc)
    dict_paths = [p for p in _paths(mutated) if isinstance(_get(mutated, p), dict)]
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        p = data.draw(st.sampled_from(dict_paths), label="dict")
        node = _get(mutated, p)
        if node and data.draw(st.booleans(), label="delete"):
            node.pop(data.draw(st.sampled_from(sorted(node)), label="key"))
        else:
            node[data.draw(st.sampled_from(["arrays", "flat_field", "extra", "count", "scale", "K"]), label="new")] = \
                data.draw(JSON, label="value")
        dict_paths = [q for q in _paths(mutated) if isinstance(_get(mutated, q), dict)]
    f = tmp_path / "device.json"
    f.write_text(json.dumps(mutated, allow_nan=True))
    _loads_or_one_line_error(f)


@pytest.mark.slow
@SETTINGS
@given(data=st.data())
def test_text_cut_or_changed(base, tmp_path, data):
    d, doc = base
    text = json.dumps(doc).encode()
    if data.draw(st.booleans(), label="cut"):
        text = text[: data.draw(st.integers(0, len(text) - 1), label="at")]
    else:
        i = data.draw(st.integers(0, len(text) - 1), label="at")
        text = text[:i] + bytes([data.draw(st.integers(0, 255), label="byte")]) + text[i + 1:]
    f = tmp_path / "device.json"
    f.write_bytes(text)
    _loads_or_one_line_error(f)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_npz_damaged(base, tmp_path, data):
    """The LED arrays' .npz cut short, a byte changed, or one array replaced by any shape and dtype."""
    d, _ = base
    src = d / "arrays"
    for name in ("device.json", "device.npz"):
        (tmp_path / name).write_bytes((src / name).read_bytes())
    npz = tmp_path / "device.npz"
    kind = data.draw(st.sampled_from(["cut", "byte", "array"]), label="kind")
    raw = npz.read_bytes()
    if kind == "cut":
        npz.write_bytes(raw[: data.draw(st.integers(0, len(raw) - 1), label="at")])
    elif kind == "byte":
        i = data.draw(st.integers(0, len(raw) - 1), label="at")
        npz.write_bytes(raw[:i] + bytes([(raw[i] + data.draw(st.integers(1, 255), label="delta")) % 256]) + raw[i + 1:])
    else:
        arrays = dict(np.load(src / "device.npz"))
        key = data.draw(st.sampled_from(sorted(arrays)), label="key")
        shape = tuple(data.draw(st.lists(st.integers(0, 5), max_size=3), label="shape"))
        dtype = data.draw(st.sampled_from(["<f8", "<f4", "<i8", "|u1", "|b1", "<c8", "<U3"]), label="dtype")
        arrays[key] = np.zeros(shape, dtype)
        np.savez(npz, **arrays)
    _loads_or_one_line_error(tmp_path / "device.json")


def _copy_arrays_device(base, tmp_path) -> Path:
    src = base[0] / "arrays"
    for name in ("device.json", "device.npz"):
        (tmp_path / name).write_bytes((src / name).read_bytes())
    return tmp_path / "device.npz"


def test_found_by_fuzzing_a_damaged_archive_leaves_no_file_open(base, tmp_path, monkeypatch):
    """np.load kept the file open when the archive's directory was damaged: a ResourceWarning on stderr later."""
    import gc

    npz = _copy_arrays_device(base, tmp_path)
    npz.write_bytes(npz.read_bytes()[:-30])  # the end of the central directory cut off
    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ResourceWarning)  # raised in the file's finalizer: unraisable
        try:
            load_device(tmp_path / "device.json")
        except SvbrdfError as e:  # not kept: its traceback would keep the leaked file alive
            assert "cannot read LED arrays" in str(e)
        else:
            pytest.fail("a cut archive loaded")
        gc.collect()
    assert not [u for u in unraisable if isinstance(u.exc_value, ResourceWarning)]


def test_found_by_fuzzing_an_array_of_strings_is_one_line(base, tmp_path):
    """A member of the right shape holding strings was internal error: ValueError (could not convert to float)."""
    npz = _copy_arrays_device(base, tmp_path)
    arrays = dict(np.load(base[0] / "arrays" / "device.npz"))
    arrays["intensity"] = np.zeros(arrays["intensity"].shape, "<U3")
    np.savez(npz, **arrays)
    with pytest.raises(SvbrdfError, match=r"leds.intensity holds <U3 values, not numbers"):
        load_device(tmp_path / "device.json")
