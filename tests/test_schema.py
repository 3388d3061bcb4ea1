"""Our JSON Schema subset validator (svbrdf_tool.schema) agrees with the ``jsonschema`` package.

The runtime carries no JSON Schema dependency; ``jsonschema`` (a dev dependency) is the
reference here.  Both judge the same documents: hand-written valid and invalid device and
scan documents, and hypothesis-generated mutations of valid ones (replace a node by any
JSON value, delete or add a field or item).  One deliberate difference: ours refuses NaN
and Inf numbers (which JSON cannot spell but Python's json module reads), jsonschema
accepts them.
"""

from __future__ import annotations

import copy
import functools
import json
import re
from pathlib import Path

import pytest

jsonschema = pytest.importorskip("jsonschema")
hypothesis = pytest.importorskip("hypothesis")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from svbrdf_tool.errors import InputError  # noqa: E402
from svbrdf_tool.schema import load_schema, read_json, validate, validation_errors  # noqa: E402

from production._util import json_paths as _paths  # noqa: E402  (tests/ is on sys.path)

SCHEMAS = ("device", "scan")
# every schema the package ships (others may add some): each must be valid and use only keywords we implement
_PACKAGED = Path(__file__).resolve().parents[1] / "svbrdf_tool" / "schemas"
ALL_SCHEMAS = sorted(p.name[: -len(".schema.json")] for p in _PACKAGED.glob("*.schema.json"))
# keywords schema.py implements, and the annotation-only ones it may ignore
SUPPORTED = {"type", "const", "enum", "required", "properties", "additionalProperties", "items", "minItems",
             "maxItems", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "minLength", "maxLength",
             "pattern", "oneOf", "anyOf", "$ref"}
ANNOTATIONS = {"$schema", "$id", "$defs", "title", "description"}
SHA = "0123456789abcdef" * 4
HYPOTHESIS = settings(max_examples=80, deadline=None, database=None, derandomize=True,
                      suppress_health_check=[HealthCheck.too_slow])

DEVICE_DOC = {
    "format": "svbrdf-tool/device",
    "version": 1,
    "name": "tiny",
    "leds": {
        "count": 3,
        "positions_mm": [[0.0, 0.0, 400.0], [10.0, 0.0, 400.0], [350.0, 0.0, 200.0]],
        "normals": [[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]],
        "intensity": [[1.0, 1.0, 1.0], [0.9, 1.0, 1.1], [1, 1, 1]],
        "groups": [0, 0, 1],
        "panel_rc": [[0, 0, 0], [0, 0, 1], [1, 0, 0]],
        "angular_profile": {"cos": [0.0, 0.5, 1.0], "value": [0.2, 0.8, 1.0]},
    },
    "camera": {
        "width": 64,
        "height": 48,
        "K": [[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]],
        "distortion": [-0.1, 0.01, 0.0, 0.0, 0.0],
        "R": [[1, 0, 0], [0, -1, 0], [0, 0, -1]],
        "t": [0.0, 0.0, 600.0],
    },
    "sample": {"size_mm": [200.0, 200.0]},
    "radiometry": {"scale": 0.5, "color_matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "flat_field": "ff.exr"},
}
DEVICE_ARRAYS_DOC = {
    "format": "svbrdf-tool/device", "version": 1, "name": "npz",
    "leds": {"count": 12288, "arrays": "device.npz"},
    "camera": {"width": 1024, "height": 1024, "K": DEVICE_DOC["camera"]["K"], "R": DEVICE_DOC["camera"]["R"],
               "t": [0, 0, 1]},
    "sample": {"size_mm": [150, 100.5]},
}
SCAN_DOC = {
    "format": "svbrdf-tool/scan",
    "version": 1,
    "device": "builtin:lightstage-12288",
    "device_fingerprint": SHA,
    "patterns": {"file": "patterns.npy", "sha256": SHA},
    "captures": [
        {"pattern": 0, "frames": [{"file": "frames/p00_e0.tif", "exposure_s": 0.004},
                                  {"file": "frames/p00_e1.tif", "exposure_s": 0.032}]},
        {"pattern": 1, "frames": [{"file": "frames/p01_e0.exr", "exposure_s": 1}]},
    ],
    "dark": {"file": "frames/dark.tif", "exposure_s": 0.032},
    "sensor": {"saturation": 0.98, "full_well_e": 20000, "read_noise_e": 0},
    "ground_truth": "gt",
    "meta": {"material": "brushed", "seed": 3, "anything": [1, {"x": None}]},
}
VALID = {"device": [DEVICE_DOC, DEVICE_ARRAYS_DOC], "scan": [SCAN_DOC]}


@functools.lru_cache(maxsize=None)
def _reference(name):
    return jsonschema.Draft202012Validator(load_schema(name))


def _agree(doc, name):
    ours = validation_errors(doc, name)
    if (not ours) != _reference(name).is_valid(doc):
        theirs = [e.message for e in _reference(name).iter_errors(doc)]
        pytest.fail(f"ours: {ours[:3]}\njsonschema: {theirs[:3]}\ndoc: {json.dumps(doc)[:400]}")
    return ours


# ----------------------------------------------------------------- the schemas
@pytest.mark.parametrize("name", ALL_SCHEMAS)
def test_schema_files_are_valid_2020_12(name):
    schema = load_schema(name)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)


@pytest.mark.parametrize("name", ALL_SCHEMAS)
def test_schemas_use_only_keywords_we_implement(name):
    """A keyword schema.py does not know would be silently ignored at runtime."""
    used = set()

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                used.add(key)
                if key in ("properties", "$defs"):
                    for sub in value.values():
                        walk(sub)
                elif key in ("items", "additionalProperties") and isinstance(value, dict):
                    walk(value)
                elif key in ("oneOf", "anyOf"):
                    for sub in value:
                        walk(sub)

    walk(load_schema(name))
    assert used - SUPPORTED - ANNOTATIONS == set()


def test_repository_schemas_are_the_packaged_ones():
    assert set(SCHEMAS) <= set(ALL_SCHEMAS)
    repo = Path(__file__).resolve().parents[1] / "schemas"
    for name in ALL_SCHEMAS:
        assert json.loads((repo / f"{name}.schema.json").read_text()) == load_schema(name)


# ------------------------------------------------------------- hand-written cases
@pytest.mark.parametrize("name", SCHEMAS)
def test_valid_documents(name):
    for doc in VALID[name]:
        assert _agree(doc, name) == []


def _set(doc, path, value):
    doc = copy.deepcopy(doc)
    node = doc
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


_DELETE = object()
INVALID = [
    ("device", ("version",), True),  # a boolean is not the number 1 (JSON Schema equality)
    ("device", ("version",), 2),
    ("device", ("format",), "svbrdf-tool/scan"),
    ("device", ("camera",), _DELETE),
    ("device", ("camera", "K"), [[1, 0, 0], [0, 1, 0]]),
    ("device", ("camera", "K", 1), [0, 1, "0"]),
    ("device", ("camera", "width"), 64.5),
    ("device", ("camera", "width"), True),
    ("device", ("camera", "height"), 0),
    ("device", ("camera", "distortion"), [0, 0, 0, 0, 0, 0]),
    ("device", ("camera", "lens"), "50mm"),
    ("device", ("leds", "groups", 0), -1),
    ("device", ("leds", "count"), 0),
    ("device", ("leds", "panel_rc", 2), [1, 0]),
    ("device", ("leds", "angular_profile", "cos", 1), 1.5),
    ("device", ("leds", "angular_profile", "value"), [1.0]),
    ("device", ("sample", "size_mm"), [200, 0]),
    ("device", ("radiometry", "scale"), 0),
    ("device", ("radiometry", "flat_field"), ""),
    ("device", ("name",), ""),
    ("device", ("name",), None),
    ("device", ("extra",), {}),
    ("scan", ("patterns", "sha256"), SHA.upper()),
    ("scan", ("patterns", "sha256"), SHA[:-1]),
    ("scan", ("device_fingerprint",), "x" * 64),
    ("scan", ("captures",), []),
    ("scan", ("captures", 0, "pattern"), 1024),
    ("scan", ("captures", 0, "frames"), []),
    ("scan", ("captures", 0, "frames", 0, "exposure_s"), 0),
    ("scan", ("captures", 1, "frames", 0, "exposure_s"), 3600.5),
    ("scan", ("captures", 0, "frames", 0, "file"), 7),
    ("scan", ("dark",), {"file": "d.tif"}),
    ("scan", ("sensor", "saturation"), 1.5),
    ("scan", ("sensor", "read_noise_e"), -1),
    ("scan", ("meta",), []),
    ("scan", ("version",), "1"),
]


@pytest.mark.parametrize(
    "name, path, value", INVALID, ids=[".".join(map(str, p)) + f"={v!r}"[:30] for _, p, v in INVALID]
)
def test_invalid_documents_refused_by_both(name, path, value):
    doc = _set(VALID[name][0], path, value)
    errors = _agree(doc, name)
    assert errors, "both should refuse"
    field = ".".join(str(p) for p in path if not isinstance(p, int))
    if value is not _DELETE and path[-1] != "extra":
        assert field.split(".")[0] in errors[0]  # the message names the offending field


@pytest.mark.parametrize("name, path, value", [
    ("device", ("version",), 1.0),  # 1.0 == 1 in JSON Schema
    ("device", ("camera", "width"), 64.0),  # an integer-valued float is an integer
    ("device", ("leds", "intensity", 0), [0, 0, 0]),
    ("scan", ("captures", 0, "frames", 0, "exposure_s"), 3600),
    ("scan", ("sensor", "saturation"), 1),
])
def test_edge_values_accepted_by_both(name, path, value):
    assert _agree(_set(VALID[name][0], path, value), name) == []


def test_nan_and_inf_are_refused_by_us_only():
    for bad in (float("nan"), float("inf"), float("-inf")):
        doc = _set(DEVICE_DOC, ("camera", "t", 0), bad)
        assert any("camera.t[0]: must be a finite number" in e for e in validation_errors(doc, "device"))


# ------------------------------------------------------------- generated mutations
JSON_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 70000),
    st.sampled_from([0, 1, -1, 1023, 1024, 3600, 100000, 100001, 32768, 32769]),
    st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False),
    st.sampled_from([0.0, 0.5, 1.0, 1.5, -0.0, 1e-9, 3600.0]),
    st.text(max_size=6),
    st.sampled_from(["", SHA, SHA.upper(), "builtin:lightstage-12288", "svbrdf-tool/device", "svbrdf-tool/scan"]),
)
JSON_VALUES = st.recursive(
    JSON_SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=5), inner, max_size=4)),
    max_leaves=12,
)
FIELD_NAMES = st.one_of(
    st.text(min_size=1, max_size=8),
    st.sampled_from(["format", "version", "name", "leds", "camera", "sample", "radiometry", "count", "arrays",
                     "K", "R", "t", "distortion", "width", "scale", "file", "exposure_s", "sha256", "pattern",
                     "frames", "dark", "sensor", "meta", "cos", "value", "size_mm"]),
)


def _mutate(data, doc):
    doc = copy.deepcopy(doc)
    path = data.draw(st.sampled_from(list(_paths(doc))))
    parent = None
    node = doc
    for key in path:
        parent, node = node, node[key]
    op = data.draw(st.sampled_from(["replace", "confuse", "delete", "add", "duplicate"]))
    if op == "confuse" and path and isinstance(node, (bool, int, float)):
        # values Python finds equal (True == 1 == 1.0) but JSON Schema tells apart, or not
        options = [True, False, float(node), str(node)] + ([int(node)] if float(node).is_integer() else [])
        parent[path[-1]] = data.draw(st.sampled_from(options))
    elif op == "replace" and path:
        parent[path[-1]] = data.draw(JSON_VALUES)
    elif op == "delete" and path:
        del parent[path[-1]]
    elif op == "add" and isinstance(node, dict):
        node[data.draw(FIELD_NAMES)] = data.draw(JSON_VALUES)
    elif op == "add" and isinstance(node, list):
        node.append(data.draw(JSON_VALUES))
    elif op == "duplicate" and isinstance(node, list) and node:
        node.append(copy.deepcopy(node[0]))
    elif op == "duplicate" and isinstance(node, list):
        node.pop() if node else None
    return doc


@pytest.mark.slow
@pytest.mark.parametrize("name, base", [("device", 0), ("device", 1), ("scan", 0)])
def test_every_scalar_confused_judged_alike(name, base):
    """Exhaustive: each number or boolean of a valid document swapped for a value Python finds equal or close."""
    doc = VALID[name][base]
    n = 0
    seen = set()
    for path in _paths(doc):
        where = tuple(0 if isinstance(k, int) else k for k in path)  # one path per schema location
        if where in seen:
            continue
        seen.add(where)
        node = doc
        for key in path:
            node = node[key]
        if not path or not isinstance(node, (bool, int, float)):
            continue
        for value in [True, False, float(node), int(node), str(node), [node], None, -node, node + 0.5]:
            _agree(_set(doc, path, value), name)
            n += 1
    assert n > 20


@pytest.mark.slow
@pytest.mark.parametrize("name, base", [("device", 0), ("device", 1), ("scan", 0)])
@HYPOTHESIS
@given(data=st.data())
def test_mutations_judged_alike(name, base, data):
    doc = VALID[name][base]
    for _ in range(data.draw(st.integers(1, 3))):
        doc = _mutate(data, doc)
    _agree(doc, name)


@HYPOTHESIS
@given(doc=JSON_VALUES)
def test_arbitrary_json_judged_alike(doc):
    for name in SCHEMAS:
        _agree(doc, name)


# ------------------------------------------------------------- file reading
def test_validate_raises_naming_file_and_field(tmp_path):
    with pytest.raises(InputError) as e:
        validate(_set(SCAN_DOC, ("captures", 0, "pattern"), -1), "scan", tmp_path / "scan.json")
    assert "scan.json" in str(e.value) and "captures[0].pattern" in str(e.value)


def test_read_json_errors(tmp_path):
    big = tmp_path / "big.json"
    big.write_text("[" + "0," * 100 + "0]")
    with pytest.raises(InputError, match="byte limit"):
        read_json(big, max_bytes=100)
    latin = tmp_path / "latin.json"
    latin.write_bytes(b'{"name": "caf\xe9"}')
    with pytest.raises(InputError, match="UTF-8"):
        read_json(latin)
    bad = tmp_path / "scan.json"
    bad.write_text('{\n\n   "format": }')
    with pytest.raises(InputError, match="line 3 column 14"):
        read_json(bad)
    with pytest.raises(InputError, match="cannot read"):
        read_json(tmp_path / "missing.json")
    good = tmp_path / "ok.json"
    good.write_text(json.dumps(SCAN_DOC))
    assert read_json(good, "scan") == SCAN_DOC


@pytest.mark.parametrize("text, fragment", [
    ("[" * 100_000 + "]" * 100_000, "nested deeper than 64 levels"),
    ('{"a":' * 65 + "0" + "}" * 65, "nested deeper than 64 levels"),
    ('{"a": 1, "a": 2}', '(top level): duplicate key "a"'),
    ('{"c": [{"b": 2, "b": 3}]}', 'c[0]: duplicate key "b"'),
    ('{"e": NaN}', "e: NaN is not a JSON number"),
    ('[1, -Infinity]', "[1]: -Infinity is not a JSON number"),
    ('{"e": 1e400}', "e: number 1e400 is beyond the 64-bit float range"),
    ('{"n": 9223372036854775808}', "n: integer 9223372036854775808 is outside the 64-bit range"),
    ('{"n": ' + "9" * 5000 + "}", "is outside the 64-bit range"),
    ('{"s": "\\ud800"}', 's: string "\\ud800" holds a lone UTF-16 surrogate escape'),
    ('{"\\udfff": 1}', "key \"\\udfff\" holds a lone UTF-16 surrogate escape"),
])
def test_read_json_refusals(tmp_path, text, fragment):
    """Each refused by the one loader with an InputError naming the file and the place (never RecursionError,
    ValueError or a silently changed value)."""
    f = tmp_path / "x.json"
    f.write_text(text)
    with pytest.raises(InputError) as e:
        read_json(f)
    assert str(e.value).startswith(f"{f}: ") and fragment in str(e.value) and "\n" not in str(e.value), str(e.value)


@pytest.mark.parametrize("data, fragment", [
    ('{"a": 1}'.encode("utf-16"), "UTF-16 text (it starts with a UTF-16 byte-order mark)"),
    ("{}".encode("utf-32"), "UTF-32 text"),
    ('{"a": 1}'.encode("utf-16-le"), "holds a NUL byte at offset 1"),
    (b'{"a": "\xed\xa0\x80"}', "not UTF-8 text (byte 0xed at offset 7)"),
])
def test_read_json_encodings(tmp_path, data, fragment):
    f = tmp_path / "x.json"
    f.write_bytes(data)
    with pytest.raises(InputError, match=re.escape(fragment)):
        read_json(f)


def test_read_json_accepts(tmp_path):
    """A UTF-8 byte-order mark, 64 levels, brackets inside strings, surrogate pairs and int64 extremes are fine."""
    f = tmp_path / "x.json"
    f.write_bytes(b"\xef\xbb\xbf" + json.dumps({"a": 1}).encode())
    assert read_json(f) == {"a": 1}
    f.write_text("[" * 64 + "]" * 64)
    read_json(f)
    f.write_text('{"s": "' + "[" * 1000 + '\\"{", "t": "\\ud83d\\ude00", '
                 '"n": [9223372036854775807, -9223372036854775807, 1e308]}')
    assert read_json(f)["t"] == "\U0001f600"  # an escaped surrogate pair is one character


def test_read_json_refuses_what_is_not_a_regular_file(tmp_path):
    import os

    os.mkfifo(tmp_path / "fifo.json")  # opening it would wait for a writer forever
    for path, fragment in ((tmp_path / "fifo.json", "is not a regular file"), (tmp_path, "is a folder"),
                           ("/dev/zero", "is not a regular file")):
        with pytest.raises(InputError, match=fragment):
            read_json(path)
