"""SVBRDF maps folders (svbrdf_tool.svbrdf, docs/design.md section 4) and the image I/O under them.

float32 EXR is lossless, so a save/load round trip must be bit-exact; channels are named
R, G, B (checked in the files with OpenImageIO, not through our reader); mask, expert and
gate maps survive; bad folders are refused naming the file.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

OpenImageIO = pytest.importorskip("OpenImageIO")

from svbrdf_tool.errors import InputError  # noqa: E402
from svbrdf_tool.io.images import read_image, write_exr, write_png16  # noqa: E402
from svbrdf_tool.svbrdf import MAP_FILES, SVBRDF  # noqa: E402

RES = 12


def _random_svbrdf(seed=60, res=RES, network=True) -> SVBRDF:
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(res, res, 3)) * 0.3 + [0, 0, 1]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    t = np.cross(n, rng.normal(size=(res, res, 3)))
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    mask = rng.uniform(size=(res, res)) > 0.2
    return SVBRDF(
        diffuse_albedo=rng.uniform(0, 1, (res, res, 3)).astype(np.float32),
        specular_albedo=rng.uniform(0, 10, (res, res, 3)).astype(np.float32),
        normal=n.astype(np.float32),
        tangent=t.astype(np.float32),
        roughness=np.exp(rng.uniform(np.log(0.006), np.log(0.503), (res, res, 2))).astype(np.float32),
        mask=mask,
        expert=rng.integers(0, 32, (res, res)).astype(np.int32) if network else None,
        gate=rng.uniform(0, 1, (res, res)).astype(np.float32) if network else None,
        sample_size_mm=np.array([200.0, 180.0]),
        meta={"source": "test", "seed": seed},
    )


def _channel_names(path):
    inp = OpenImageIO.ImageInput.open(str(path))
    assert inp is not None, OpenImageIO.geterror()
    try:
        spec = inp.spec()
        return tuple(spec.channelnames), str(spec.format), spec.getattribute("compression")
    finally:
        inp.close()


def test_round_trip_is_exact(tmp_path):
    s = _random_svbrdf()
    s.save(tmp_path / "out")
    back = SVBRDF.load(tmp_path / "out")
    for name in ("diffuse_albedo", "specular_albedo", "normal", "tangent", "roughness", "mask", "expert", "gate"):
        a, b = getattr(s, name), getattr(back, name)
        assert b.shape == a.shape, name
        np.testing.assert_array_equal(b, a, err_msg=name)
    assert back.roughness.shape == (RES, RES, 2)
    assert back.expert.dtype == np.int32 and back.gate.dtype == np.float32 and back.mask.dtype == bool
    np.testing.assert_array_equal(back.sample_size_mm, [200.0, 180.0])
    assert back.meta["source"] == "test" and back.meta["seed"] == 60 and back.resolution == RES
    np.testing.assert_allclose(back.binormal, np.cross(s.normal, s.tangent))


def test_files_are_float32_exr_with_named_channels(tmp_path):
    _random_svbrdf().save(tmp_path)
    for name, file in MAP_FILES.items():
        channels, fmt, compression = _channel_names(tmp_path / "maps" / file)
        assert channels == ("R", "G", "B"), name
        assert fmt == "float", name
        assert compression == "zip", name  # lossless
    for file in ("expert.exr", "gate.exr"):
        channels, fmt, _ = _channel_names(tmp_path / "maps" / file)
        assert channels == ("Y",) and fmt == "float"
    # roughness: ax in R, ay in G, B = 0 (read through OIIO directly, by channel name)
    s = SVBRDF.load(tmp_path)
    inp = OpenImageIO.ImageInput.open(str(tmp_path / "maps" / "roughness.exr"))
    data = inp.read_image(0, 0, 0, 3, "float")
    names = list(inp.spec().channelnames)
    inp.close()
    np.testing.assert_array_equal(data[..., names.index("R")], s.roughness[..., 0])
    np.testing.assert_array_equal(data[..., names.index("G")], s.roughness[..., 1])
    assert np.all(data[..., names.index("B")] == 0)


def test_mask_is_an_8_bit_png_and_previews_exist(tmp_path):
    s = _random_svbrdf()
    s.save(tmp_path)
    channels, fmt, _ = _channel_names(tmp_path / "maps" / "mask.png")
    assert len(channels) == 1 and fmt == "uint8"
    raw = read_image(tmp_path / "maps" / "mask.png", dtype="uint16")[..., 0]
    np.testing.assert_array_equal(raw > 0, s.mask)
    assert set(np.unique(raw)) <= {0, 65535}
    for name in ("diffuse_albedo", "specular_albedo", "normal", "tangent", "roughness"):
        assert (tmp_path / "previews" / f"{name}.png").is_file()
    doc = json.loads((tmp_path / "svbrdf.json").read_text())
    assert doc["format"] == "svbrdf-tool/svbrdf" and doc["version"] == 1 and doc["resolution"] == RES


def test_without_network_maps_or_previews(tmp_path):
    s = _random_svbrdf(network=False)
    s.save(tmp_path, previews=False)
    assert not (tmp_path / "maps" / "expert.exr").exists() and not (tmp_path / "previews").exists()
    back = SVBRDF.load(tmp_path)
    assert back.expert is None and back.gate is None


def test_missing_mask_and_json_default_to_all_valid(tmp_path):
    _random_svbrdf().save(tmp_path)
    (tmp_path / "maps" / "mask.png").unlink()
    (tmp_path / "svbrdf.json").unlink()
    back = SVBRDF.load(tmp_path)
    assert back.mask.all() and back.mask.shape == (RES, RES)
    np.testing.assert_array_equal(back.sample_size_mm, [200.0, 200.0])


def test_texel_parameters_are_the_masked_texels_row_major(tmp_path):
    s = _random_svbrdf()
    idx, n, t, ax, ay, rd, rs = s.texel_parameters()
    np.testing.assert_array_equal(idx, np.flatnonzero(s.mask))
    i, j = divmod(int(idx[5]), RES)
    np.testing.assert_array_equal(n[5], s.normal[i, j])
    np.testing.assert_array_equal(t[5], s.tangent[i, j])
    assert (ax[5], ay[5]) == (s.roughness[i, j, 0], s.roughness[i, j, 1])
    np.testing.assert_array_equal(rd[5], s.diffuse_albedo[i, j])
    np.testing.assert_array_equal(rs[5], s.specular_albedo[i, j])


# ------------------------------------------------------------------ refused
def test_not_a_maps_folder(tmp_path):
    with pytest.raises(InputError, match="no maps/"):
        SVBRDF.load(tmp_path)


def test_maps_of_different_sizes(tmp_path):
    _random_svbrdf().save(tmp_path)
    write_exr(tmp_path / "maps" / "normal.exr", np.zeros((RES, RES + 1, 3)))
    with pytest.raises(InputError, match="one size"):
        SVBRDF.load(tmp_path)


def test_nan_in_a_valid_texel_is_named(tmp_path):
    s = _random_svbrdf()
    s.mask[:] = True
    s.normal[3, 4, 0] = np.nan
    s.save(tmp_path, previews=False)
    with pytest.raises(InputError, match="NaN") as e:
        SVBRDF.load(tmp_path)
    assert "normal.exr" in str(e.value)


def test_missing_map_is_named(tmp_path):
    _random_svbrdf().save(tmp_path, previews=False)
    (tmp_path / "maps" / "tangent.exr").unlink()
    with pytest.raises(InputError) as e:
        SVBRDF.load(tmp_path)
    assert "tangent.exr" in str(e.value)


def test_wrong_format_in_svbrdf_json(tmp_path):
    _random_svbrdf().save(tmp_path, previews=False)
    (tmp_path / "svbrdf.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(InputError, match="format") as e:
        SVBRDF.load(tmp_path)
    assert "svbrdf.json" in str(e.value)


# ------------------------------------------------------------------ image I/O
def test_exr_channels_are_looked_up_by_name(tmp_path):
    """EXR sorts channels by name: read_image must map them back to R, G, B, A."""
    rgba = np.random.default_rng(61).uniform(0, 4, (5, 6, 4)).astype(np.float32)
    write_exr(tmp_path / "a.exr", rgba[..., [3, 2, 1, 0]], channel_names=["A", "B", "G", "R"])
    np.testing.assert_array_equal(read_image(tmp_path / "a.exr", channels=4), rgba)
    np.testing.assert_array_equal(read_image(tmp_path / "a.exr", channels=3), rgba[..., :3])


def test_png16_is_linear_and_raw(tmp_path):
    a = np.linspace(0, 1, 3 * 4 * 3).reshape(3, 4, 3)
    write_png16(tmp_path / "d.png", a)
    back = read_image(tmp_path / "d.png", channels=3)
    np.testing.assert_allclose(back, np.round(a * 65535) / 65535, atol=1e-7)  # no sRGB curve applied


def test_unreadable_image_is_named(tmp_path):
    bad = tmp_path / "frame.exr"
    bad.write_bytes(b"not an image at all")
    with pytest.raises(InputError) as e:
        read_image(bad)
    assert "frame.exr" in str(e.value)
    with pytest.raises(InputError, match="not found"):
        read_image(tmp_path / "missing.exr")


def test_png_reads_from_several_threads_leave_stderr_where_it_was(tmp_path):
    """A PNG read points file descriptor 2 at a temporary file (libpng prints its own error line) and back; threads
    reading at once take turns, so fd 2 ends where it began (two swaps interleaved left it on a deleted file)."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    png = tmp_path / "a.png"
    write_png16(png, np.random.default_rng(0).random((32, 32, 3)).astype(np.float32))
    before = os.fstat(2)
    with ThreadPoolExecutor(4) as pool:
        assert all(a.shape == (32, 32, 3) for a in pool.map(lambda _: read_image(png), range(300)))
    after = os.fstat(2)
    assert (after.st_dev, after.st_ino) == (before.st_dev, before.st_ino)
