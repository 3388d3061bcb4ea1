"""Ingest block by block and into a file: the same measurements, masks and warnings as the whole grid at once."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest

from svbrdf_tool.capture import ingest
from svbrdf_tool.capture.ingest import MeasurementFile, TexelPositions
from svbrdf_tool.errors import InputError
from svbrdf_tool.io.images import write_tiff16

from ._synth import CAMERA_PX, mini_device, radiance_image

INGEST = sys.modules["svbrdf_tool.capture.ingest"]  # the module (the package exports the function by its name)
RES = 40


def _saturated_spot(scan_dir):
    for i in range(2):  # a blown-out spot in every frame of pattern 1
        img = radiance_image(1) * [0.004, 0.016][i]
        img[120:130, 100:110] = 1.0
        write_tiff16(scan_dir / f"frames/p01_e{i}.tif", img)


def _zoomed():
    dev = mini_device()
    K = dev.camera.K.copy()
    K[0, 0] *= 2
    K[1, 1] *= 2
    return dataclasses.replace(dev, camera=dataclasses.replace(dev.camera, K=K))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["plain", "saturated spot", "part unseen"])
def test_blocks_and_the_file_give_the_whole_grids_measurements(scan_dir, tmp_path, monkeypatch, case):
    kw = {"resolution": RES, "progress": False}
    if case == "saturated spot":
        _saturated_spot(scan_dir)
    if case == "part unseen":
        kw["device"] = _zoomed()
    monkeypatch.setattr(INGEST, "BLOCK_TEXELS", RES * RES)  # one block: the whole grid at once
    whole = ingest(scan_dir, **kw)
    assert (case == "plain") == (whole.mask.all() and not whole.warnings)
    for block_rows, cache_blocks in ((3, 0), (7, 2), (1, 1000)):  # rows per block; blocks' tables kept
        monkeypatch.setattr(INGEST, "BLOCK_TEXELS", block_rows * RES)
        monkeypatch.setattr(INGEST, "SAMPLER_CACHE_BYTES", cache_blocks * block_rows * RES * 33)
        blocks = ingest(scan_dir, **kw)
        filed = ingest(scan_dir, out=tmp_path / f"m{block_rows}.f32", **kw)
        assert isinstance(filed.rgb, MeasurementFile) and isinstance(filed.positions_mm, TexelPositions)
        for m in (blocks, filed):
            assert np.array_equal(m.rgb[0:RES * RES], whole.rgb), (case, block_rows)
            assert np.array_equal(m.positions_mm[0:RES * RES], whole.positions_mm)
            assert np.array_equal(m.mask, whole.mask) and np.array_equal(m.saturated, whole.saturated)
            assert m.warnings == whole.warnings
        filed.rgb.remove()
        assert not (tmp_path / f"m{block_rows}.f32").exists()


def test_measurement_file_reads_like_the_array(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.random((50, 4, 3), dtype=np.float32)
    f = MeasurementFile(tmp_path / "m.f32", 50, 4, create=True)
    assert f.shape == a.shape and len(f) == 50 and f.nbytes == a.nbytes
    for k in range(4):
        f.write_column(k, 0, a[:20, k])
        f.write_column(k, 20, a[20:, k])
    rows = np.array([3, 4, 9, 30, 49])
    assert np.array_equal(f[rows], a[rows]) and np.array_equal(f[10:25], a[10:25]) and np.array_equal(f[:], a)
    mask = np.zeros(50, bool)
    mask[[1, 7, 8]] = True
    assert np.array_equal(f[mask], a[mask]) and f[np.array([], int)].shape == (0, 4, 3)
    with pytest.raises(IndexError):
        f[np.array([5, 2])]  # unsorted: not a span read
    with pytest.raises(IndexError):
        f[::2]
    g = MeasurementFile(tmp_path / "z.f32", 10, 2, create=True)
    assert np.array_equal(g[:], np.zeros((10, 2, 3), np.float32))  # never written: zeros, as unseen texels are
    f.remove()
    g.remove()


def test_texel_positions_equal_the_devices_grid():
    dev = mini_device()
    p = TexelPositions(dev, 37)
    full = dev.texel_positions_mm(37)
    rows = np.array([0, 36, 37, 500, 37 * 37 - 1])
    assert np.array_equal(p[rows], full[rows]) and np.array_equal(p[5:80], full[5:80]) and p.shape == full.shape
    assert np.array_equal(dev.texel_positions_mm(37, rows=(3, 9)), full[3 * 37:9 * 37])


def test_a_failed_ingest_leaves_no_file(scan_dir, tmp_path):
    for i in range(2):  # pattern 1 blown out in both frames: refused
        write_tiff16(scan_dir / f"frames/p01_e{i}.tif", np.ones((CAMERA_PX, CAMERA_PX, 3)))
    with pytest.raises(InputError, match="saturated"):
        ingest(scan_dir, resolution=RES, progress=False, out=tmp_path / "m.f32")
    assert not (tmp_path / "m.f32").exists()
