"""Property-based tests (hypothesis) of the scan manifest parser and the path check.

- ``resolve_inside``: for any path string, either an InputError or a path whose real
  path lies inside the scan folder, also with a symlink to the outside present.
- ``load_scan``: any JSON value put anywhere in a valid manifest gives a valid scan or an
  :class:`SvbrdfError` (one line) -- never another exception.
"""

from __future__ import annotations

import copy
import json
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from svbrdf_tool.capture import load_scan, resolve_inside
from svbrdf_tool.errors import InputError, SvbrdfError

from production._util import json_paths as _paths  # tests/ is on sys.path (pytest prepend import mode)

from ._synth import write_scan

SEGMENTS = st.sampled_from(["a", "b", "frames", "..", ".", "", "out", "in", "C:", "~", "x.tif", "\x00", " ", "..."])
PATHS = st.builds(lambda parts, seps: "".join(p + s for p, s in zip(parts, seps)),
                  st.lists(SEGMENTS, min_size=1, max_size=6), st.lists(st.sampled_from(["/", "\\"]), min_size=6, max_size=6))


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    base = tmp_path_factory.mktemp("paths")
    root = base / "scan"
    (root / "frames").mkdir(parents=True)
    (base / "secret").mkdir()
    os.symlink(base / "secret", root / "out")  # leaves the folder
    os.symlink(root / "frames", root / "in")  # stays inside
    return root


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rel=st.one_of(PATHS, st.text(max_size=30)))
def test_resolve_inside_never_escapes(tree, rel):
    manifest = tree / "scan.json"
    try:
        p = resolve_inside(tree, rel, "field", manifest)
    except InputError as e:
        assert "\n" not in str(e) and str(manifest) in str(e)
        return
    real_root = os.path.realpath(tree)
    assert os.path.commonpath([real_root, os.path.realpath(p)]) == real_root


JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 2**40) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=8), children, max_size=3),
    max_leaves=8,
)


@pytest.fixture(scope="module")
def valid_scan(tmp_path_factory):
    d = tmp_path_factory.mktemp("prop") / "scan"
    doc = write_scan(d)
    return d, doc


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_manifest_mutations_fail_cleanly(valid_scan, data):
    d, doc = valid_scan
    paths = list(_paths(doc))[1:]
    where = data.draw(st.sampled_from(paths))
    value = data.draw(JSON)
    mutated = copy.deepcopy(doc)
    target = mutated
    for key in where[:-1]:
        target = target[key]
    if data.draw(st.booleans()) and isinstance(target, dict):
        target.pop(where[-1])
    else:
        target[where[-1]] = value
    (d / "scan.json").write_text(json.dumps(mutated))
    try:
        load_scan(d)
    except SvbrdfError as e:
        assert "\n" not in str(e)
    finally:
        (d / "scan.json").write_text(json.dumps(doc))
