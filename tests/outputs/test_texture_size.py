"""Material textures of large maps (docs/materials.md, "Texture size"): reduced for glTF/USD, maps untouched."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.outputs.textures import DEFAULT_TEXTURE_SIZE, material_factor, reduced
from svbrdf_tool.svbrdf import SVBRDF


def _maps(R: int, seed: int = 0) -> SVBRDF:
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(R, R, 3))
    n[..., 2] = np.abs(n[..., 2]) + 3
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    t = np.cross(n, [0.0, 1.0, 0.0])
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    t[::2] *= -1  # t and -t are the same frame: the reduction must not cancel them
    mask = np.ones((R, R), bool)
    mask[:3, :3] = False
    f32 = lambda a: np.asarray(a, np.float32)
    return SVBRDF(diffuse_albedo=f32(rng.random((R, R, 3))), specular_albedo=f32(rng.random((R, R, 3)) * 3),
                  normal=f32(n), tangent=f32(t), roughness=f32(rng.uniform(0.05, 0.4, (R, R, 2))), mask=mask,
                  expert=np.zeros((R, R), np.int32), gate=np.ones((R, R), np.float32))


def test_maps_no_larger_than_the_size_are_the_same_object():
    s = _maps(12)
    assert reduced(s, 12) is s and reduced(s, None) is s and reduced(s, 4096) is s
    assert material_factor(2048, DEFAULT_TEXTURE_SIZE) == 1 and material_factor(4096, DEFAULT_TEXTURE_SIZE) == 2


def test_blocks_become_the_mean_of_their_valid_texels():
    s = _maps(10)
    q = reduced(s, 4)  # factor 3: 4 x 4 blocks, the last row and column of blocks one texel wide
    assert q.resolution == 4 and q.expert is None and q.gate is None and q.residual is None
    assert q.mask.tolist() == [[False, True, True, True]] + [[True] * 4] * 3  # the masked 3 x 3 corner is one block
    np.testing.assert_allclose(q.diffuse_albedo[1, 2], s.diffuse_albedo[3:6, 6:9].reshape(-1, 3).mean(0), rtol=1e-6)
    np.testing.assert_allclose(q.specular_albedo[3, 3], s.specular_albedo[9, 9], rtol=1e-6)
    np.testing.assert_allclose(q.roughness[0, 1], s.roughness[0:3, 3:6].reshape(-1, 2).mean(0), rtol=1e-6)
    # the corner block straddling the mask: only its valid texels count
    part = s.diffuse_albedo[0:3, 3:6][s.mask[0:3, 3:6]]
    np.testing.assert_allclose(q.diffuse_albedo[0, 1], part.mean(0), rtol=1e-6)
    n, t = q.normal[q.mask], q.tangent[q.mask]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(t, axis=-1), 1, atol=1e-6)
    assert np.abs(np.sum(n * t, axis=-1)).max() < 1e-5
    # the tangents' signs alternate by row: turned to one side first, the block's mean keeps their direction
    ref = s.tangent[3:6, 3:6].reshape(-1, 3)
    aligned = ref * np.sign(ref @ ref[0])[:, None]
    mean = aligned.mean(0) / np.linalg.norm(aligned.mean(0))
    assert float(abs(q.tangent[1, 1] @ mean)) > 0.99


def test_write_materials_uses_the_reduced_size_and_leaves_the_maps(tmp_path):
    from svbrdf_tool.io.images import image_spec
    from svbrdf_tool.reconstruct import write_materials

    s = _maps(16)
    files = write_materials(s, tmp_path, texture_size=8)
    assert files == ["material.gltf", "material.usda"]
    pngs = sorted(tmp_path.glob("*.png"))
    assert pngs and all(image_spec(p)[:2] == (8, 8) for p in pngs)
    assert s.resolution == 16 and s.expert is not None  # the caller's maps are untouched
    write_materials(s, tmp_path / "full", texture_size=None)
    assert all(image_spec(p)[:2] == (16, 16) for p in (tmp_path / "full").glob("*.png"))


@pytest.mark.parametrize("size", [0, -1])
def test_the_cli_refuses_a_size_below_one(capfd, size):
    from svbrdf_tool.cli import main

    with pytest.raises(SystemExit) as e:
        main(["reconstruct", "scan", "-o", "out", "--texture-size", str(size)])
    assert e.value.code == 2 and "--texture-size" in capfd.readouterr().err


@pytest.mark.slow
def test_reconstruct_writes_reduced_materials_and_full_maps(capfd, tiny_model_dir, mini_scan_dir, tmp_path):
    """The CLI end to end: --texture-size below the resolution reduces the glTF/USD textures only."""
    import json

    from svbrdf_tool.cli import main
    from svbrdf_tool.io.images import image_spec

    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main(["reconstruct", str(mini_scan_dir), "-o", str(out), "--model", str(tiny_model_dir), "--resolution", "32",
              "--workers", "1", "--texture-size", "16", "-q"])
    assert e.value.code == 0, capfd.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["material_texture_size"] == 16
    assert image_spec(out / "maps" / "normal.exr")[:2] == (32, 32)
    pngs = sorted(out.glob("*.png"))
    assert pngs and all(image_spec(p)[:2] == (16, 16) for p in pngs)
