"""The inference runtime (svbrdf_tool.inference): loading, refusing bad packages, checks, chunked runs."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from contract_reference import random_measurements, random_weights, reference_forward, relative_error  # noqa: E402
from svbrdf_tool.errors import InputError, MismatchError  # noqa: E402
from svbrdf_tool.export.package import write_package  # noqa: E402
from svbrdf_tool.inference import load_model  # noqa: E402
from svbrdf_tool.patterns import patterns_sha256, quantize  # noqa: E402

RTOL_LUMITEXEL = 1e-4  # float32 graph vs float64 reference
FINGERPRINT = "ab" * 32


def _patterns(rng, K, L):
    return quantize(rng.random((K, L)))


def _write(path, w, rng, **kw):
    return write_package(path, w, _patterns(rng, w["n_patterns"], w["n_leds"]), name=path.name,
                         device={"name": "test-device", "fingerprint": FINGERPRINT}, seed=3,
                         training={"command": "pytest", "steps": {"main": 1}}, **kw)


@pytest.fixture(scope="module")
def pkg(tmp_path_factory):
    rng = np.random.default_rng(0)
    w = random_weights(rng, n=4)
    path = tmp_path_factory.mktemp("models") / "rand4"
    _write(path, w, rng)
    return path, w


@pytest.fixture
def copy(pkg, tmp_path):
    """A writable copy of the package."""
    dst = tmp_path / "copy"
    shutil.copytree(pkg[0], dst)
    return dst


def _rewrite_card(path, **changes):
    card = json.loads((path / "card.json").read_text())
    for k, v in changes.items():
        section, _, key = k.partition("__")
        if key:
            card[section][key] = v
        else:
            card[section] = v
    (path / "card.json").write_text(json.dumps(card))


def test_load_and_run_matches_reference(pkg):
    path, w = pkg
    net = load_model(path, threads=1)
    assert (net.n_patterns, net.n_experts, net.n_groups, net.n_leds) == (6, 4, 12, 48)
    assert "CPUExecutionProvider" in net.providers and net.supports_specular_leds
    m = random_measurements(np.random.default_rng(1), 257, 6)
    out = net.run(m, chunk=64)
    d, s, e, g, _ = reference_forward(w, m)
    assert np.array_equal(out["expert"], e)
    assert relative_error(out["specular"], s) <= RTOL_LUMITEXEL
    assert relative_error(out["diffuse"], d) <= RTOL_LUMITEXEL


def test_chunks_stream_and_agree(pkg):
    net = load_model(pkg[0])
    m = random_measurements(np.random.default_rng(2), 100, 6)
    whole = net.run(m, chunk=1000)
    seen = []
    for rows, out in net.iter_chunks(m, chunk=30, outputs=("specular", "expert")):
        assert set(out) == {"specular", "expert"} and out["specular"].shape == (rows.stop - rows.start, 48)
        # another batch size may take other GEMM kernels: equal up to float32 rounding
        assert relative_error(out["specular"], whole["specular"][rows]) <= 1e-5
        seen.append((rows.start, rows.stop))
    assert seen == [(0, 30), (30, 60), (60, 90), (90, 100)]


def test_specular_leds_and_outputs(pkg):
    net = load_model(pkg[0])
    m = random_measurements(np.random.default_rng(3), 20, 6)
    full = net.run(m)
    sub = net.run(m, specular_leds=[5, 1, 40], outputs=["specular"])
    assert list(sub) == ["specular"]
    assert relative_error(sub["specular"], full["specular"][:, [5, 1, 40]]) <= 1e-5
    with pytest.raises(InputError, match=r"specular_leds must lie in \[0, 47\]"):
        net.run(m, specular_leds=[48])
    with pytest.raises(InputError, match="unknown outputs"):
        net.run(m, outputs=["lumitexel"])


def test_run_input_checks(pkg):
    net = load_model(pkg[0])
    out = net.run(np.zeros((0, 6), np.float32))
    assert out["specular"].shape == (0, 48) and out["expert"].dtype == np.int64
    with pytest.raises(InputError, match=r"measurements must be \(N, 6\)"):
        net.run(np.zeros((4, 5), np.float32))
    bad = np.ones((4, 6), np.float32)
    bad[2, 1] = np.nan
    with pytest.raises(InputError, match="NaN or Inf in 1 rows"):
        net.run(bad)
    with pytest.raises(InputError, match="chunk"):
        net.run(np.ones((4, 6)), chunk=0)
    out = net.run(np.ones((3, 6), np.float64), positions_mm=np.zeros((3, 3)))  # positions ignored: not used
    assert out["diffuse"].dtype == np.float32


def test_progress_object_is_updated(pkg):
    net = load_model(pkg[0])

    class Count:
        n = 0

        def update(self, k):
            self.n += k

    c = Count()
    net.run(np.ones((50, 6)), chunk=16, progress=c)
    assert c.n == 50


def test_check_refuses_other_device_and_patterns(pkg):
    from svbrdf_tool.device import load_device

    net = load_model(pkg[0])
    net.check(FINGERPRINT, net.patterns_sha256)
    net.check(FINGERPRINT, None)
    dev = load_device("lightstage-mini")
    with pytest.raises(MismatchError) as err:
        net.check(dev, net.patterns_sha256, source="scans/a")
    msg = str(err.value)
    assert dev.fingerprint[:16] in msg and FINGERPRINT[:16] in msg and "lightstage-mini" in msg
    assert msg.startswith("scans/a:") and "\n" not in msg
    other = "cd" * 32
    with pytest.raises(MismatchError, match=f"patterns sha256 {other[:16]}.*{net.patterns_sha256[:16]}"):
        net.check(FINGERPRINT, other)


def test_position_model(tmp_path):
    rng = np.random.default_rng(4)
    w = random_weights(rng, n=2, use_position=True)
    _write(tmp_path / "pos", w, rng)
    net = load_model(tmp_path / "pos")
    assert net.use_position
    m = random_measurements(rng, 9, 6)
    p = rng.uniform(-100, 100, (9, 3))
    out = net.run(m, positions_mm=p)
    d, s, e, _, _ = reference_forward(w, m, p)
    assert np.array_equal(out["expert"], e) and relative_error(out["specular"], s) <= RTOL_LUMITEXEL
    with pytest.raises(InputError, match="trained with texel positions"):
        net.run(m)
    with pytest.raises(InputError, match=r"positions_mm must be \(9, 3\)"):
        net.run(m, positions_mm=p[:3])


def test_threads_share_one_package(pkg):
    """One call per thread on a shared package (concurrent Run on one session) gives the serial results."""
    net = load_model(pkg[0], threads=1)
    rng = np.random.default_rng(5)
    inputs = [random_measurements(rng, 400, 6) for _ in range(4)]
    serial = [net.run(m, chunk=50)["specular"] for m in inputs]
    results = [None] * 4

    def work(i):
        results[i] = net.run(inputs[i], chunk=50)["specular"]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for a, b in zip(results, serial):
        np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------- refused packages


def test_missing_and_invalid_packages(copy, tmp_path):
    with pytest.raises(InputError, match="model folder not found"):
        load_model(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no card.json"):
        load_model(empty)
    _rewrite_card(copy, n_experts="four")
    with pytest.raises(InputError, match=r"card\.json: invalid card file: n_experts: expected integer"):
        load_model(copy)


def test_changed_onnx_file_is_refused(copy):
    (copy / "model.onnx").write_bytes((copy / "model.onnx").read_bytes() + b"\0")
    with pytest.raises(InputError, match="model.onnx: file sha256 differs from card.json"):
        load_model(copy)


def test_not_an_onnx_model(copy):
    junk = b"this is not a protobuf at all \xff\xfe" * 10
    (copy / "model.onnx").write_bytes(junk)
    _rewrite_card(copy, onnx__sha256=hashlib.sha256(junk).hexdigest())
    with pytest.raises(InputError) as err:
        load_model(copy)
    msg = str(err.value)
    assert "model.onnx: not a loadable ONNX model" in msg and "\n" not in msg


def test_onnx_with_wrong_inputs(copy):
    import onnx
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("Identity", ["x"], ["diffuse"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 6])],
                          [helper.make_tensor_value_info("diffuse", TensorProto.FLOAT, ["N", 6])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 9
    data = m.SerializeToString()
    (copy / "model.onnx").write_bytes(data)
    _rewrite_card(copy, onnx__sha256=hashlib.sha256(data).hexdigest())
    with pytest.raises(InputError, match="model.onnx: graph has no input 'measurements' \\(inputs: x\\)"):
        load_model(copy)
    onnx.checker.check_model(m)


def test_card_disagreeing_with_graph(copy):
    # the card claims 7 patterns: the graph takes 6 (patterns file is checked first)
    _rewrite_card(copy, n_patterns=7, patterns__count=7)
    with pytest.raises(InputError, match="has 6 patterns, card.json says 7"):
        load_model(copy)


def test_patterns_changed(copy):
    p = np.load(copy / "patterns.npy")
    p[0, 0] = 1.0 if p[0, 0] != 1.0 else 0.0
    np.save(copy / "patterns.npy", p)
    with pytest.raises(InputError, match="patterns.npy: patterns sha256 differs from card.json"):
        load_model(copy)
    _rewrite_card(copy, patterns__sha256=patterns_sha256(p))  # card edited to match: the graph's metadata disagrees
    with pytest.raises(InputError, match="model.onnx: metadata patterns_sha256 .* disagrees with card.json"):
        load_model(copy)


def test_runtime_imports_without_torch_and_onnx():
    code = ("import sys; sys.modules['torch'] = None; sys.modules['onnx'] = None\n"
            "import svbrdf_tool.inference as i; print(i.load_model.__name__)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "load_model"
