"""Lighting patterns files (svbrdf_tool.patterns, docs/design.md sections 3-4).

float32 (#, L) in [0, 1] on the 8-bit grid; anything else is refused with the file
named; the sha256 identifies the content whatever the .npy header looks like.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from svbrdf_tool.errors import InputError
from svbrdf_tool.patterns import LEVELS, MAX_PATTERNS, load_patterns, patterns_sha256, quantize, save_patterns

N_LEDS = 48


def _grid(rng, k=4, n=N_LEDS):
    return (rng.integers(0, 256, (k, n)) / 255.0).astype(np.float32)


def _refused(path, n_leds=N_LEDS) -> str:
    with pytest.raises(InputError) as e:
        load_patterns(path, n_leds)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg  # names the file, one line
    return msg


# ------------------------------------------------------------------ accepted
def test_round_trip_and_hash(tmp_path):
    p = _grid(np.random.default_rng(50))
    sha = save_patterns(tmp_path / "p.npy", p)
    back = load_patterns(tmp_path / "p.npy", N_LEDS)
    assert back.dtype == np.float32 and back.shape == (4, N_LEDS)
    np.testing.assert_array_equal(back, p)
    assert sha == patterns_sha256(back) == patterns_sha256(p)


def test_sha256_is_of_the_float32_little_endian_content():
    p = np.array([[0.0, 1.0]], np.float32)
    # float32 0.0 = 00 00 00 00, 1.0 = 00 00 80 3f (little endian)
    assert patterns_sha256(p) == hashlib.sha256(b"\x00\x00\x00\x00\x00\x00\x80\x3f").hexdigest()
    assert patterns_sha256(p) == "22b6f43bd8d27738d3213f29e96b62d01d9d6c0ab4f9732aaae803186f51eab7"


def test_sha256_independent_of_header_and_layout(tmp_path):
    p = _grid(np.random.default_rng(51))
    want = patterns_sha256(p)
    np.save(tmp_path / "big_endian.npy", p.astype(">f4"))
    np.save(tmp_path / "fortran.npy", np.asfortranarray(p))
    np.save(tmp_path / "f64.npy", p.astype(np.float64))
    with open(tmp_path / "v2.npy", "wb") as f:
        np.lib.format.write_array(f, p, version=(2, 0))
    for name in ("big_endian", "fortran", "f64", "v2"):
        assert patterns_sha256(load_patterns(tmp_path / f"{name}.npy", N_LEDS)) == want, name
    # a content change of one level in one LED changes the hash
    q = p.copy()
    q[2, 7] = (round(q[2, 7] * 255) + 1) % 256 / 255.0
    assert patterns_sha256(q) != want


def test_sha256_stable_across_calls_and_copies():
    p = _grid(np.random.default_rng(52))
    assert patterns_sha256(p) == patterns_sha256(p.copy()) == patterns_sha256(p.tolist())


def test_float64_on_grid_values_are_accepted(tmp_path):
    p = np.random.default_rng(53).integers(0, 256, (3, N_LEDS)) / 255.0
    np.save(tmp_path / "p.npy", p)
    np.testing.assert_array_equal(load_patterns(tmp_path / "p.npy", N_LEDS), p.astype(np.float32))
    assert load_patterns(tmp_path / "p.npy").shape == (3, N_LEDS)  # width unchecked without n_leds


def test_quantize_clips_and_rounds_to_8_bits():
    q = quantize(np.array([[-0.2, 0.0, 0.3, 0.5, 1.0, 1.7]]))
    assert q.dtype == np.float32
    np.testing.assert_array_equal(q * LEVELS, np.float32([[0, 0, 76.5, 127.5, 255, 255]]).round())
    np.testing.assert_array_equal(np.round(q * 255), [[0, 0, 76, 128, 255, 255]])


# ------------------------------------------------------------------ refused
@pytest.mark.parametrize(
    "values, words",
    [
        (np.full((2, N_LEDS), 0.5), "8-bit grid"),  # 127.5 / 255: off the grid
        (np.full((2, N_LEDS), 1.2), "[0, 1]"),
        (np.full((2, N_LEDS), -1 / 255), "[0, 1]"),
        (np.full((2, N_LEDS), np.nan), "NaN"),
        (np.full((2, N_LEDS), np.inf), "NaN or Inf"),
        (np.zeros((2, N_LEDS + 1)), f"{N_LEDS + 1} columns"),  # wrong width for the device
        (np.zeros(N_LEDS), "2-D"),
        (np.zeros((2, 3, N_LEDS)), "2-D"),
        (np.zeros((0, N_LEDS)), "outside"),
        (np.zeros((2, N_LEDS), np.int64), "floating point"),
        (np.zeros((2, N_LEDS), bool), "floating point"),
    ],
    ids=["off-grid", "above-1", "below-0", "nan", "inf", "width", "1d", "3d", "empty", "int", "bool"],
)
def test_bad_values_refused_with_file_named(tmp_path, values, words):
    path = tmp_path / "bad.npy"
    np.save(path, values)
    assert words in _refused(path)


def test_off_grid_in_one_entry_is_enough(tmp_path):
    p = _grid(np.random.default_rng(54))
    p[1, 3] += 0.3 / 255
    np.save(tmp_path / "p.npy", p)
    assert "8-bit grid" in _refused(tmp_path / "p.npy")


def test_not_a_npy_file(tmp_path):
    text = tmp_path / "patterns.npy"
    text.write_text("0 1 0 1\n")
    assert "not a .npy" in _refused(text)
    empty = tmp_path / "empty.npy"
    empty.write_bytes(b"")
    assert "not a .npy" in _refused(empty)
    npz = tmp_path / "p.npz"
    np.savez(npz, p=np.zeros((2, N_LEDS), np.float32))
    assert "not a .npy" in _refused(npz)
    assert "not found" in _refused(tmp_path / "missing.npy")
    assert "not found" in _refused(tmp_path)  # a folder


def test_object_array_is_refused_without_unpickling(tmp_path):
    path = tmp_path / "obj.npy"
    np.save(path, np.array([[object()] * N_LEDS] * 2, dtype=object), allow_pickle=True)
    assert "floating point" in _refused(path)


def test_truncated_file_is_refused(tmp_path):
    path = tmp_path / "cut.npy"
    np.save(path, np.zeros((4, N_LEDS), np.float32))
    path.write_bytes(path.read_bytes()[:-10])
    assert "cannot read patterns" in _refused(path)


def test_huge_shape_in_header_is_refused_before_reading(tmp_path):
    path = tmp_path / "huge.npy"
    with open(path, "wb") as f:  # a header that claims 10^6 rows, and no data at all
        np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (10**6, N_LEDS)})
    assert f"1..{MAX_PATTERNS}" in _refused(path)
