"""glTF 2.0 writer: document structure, geometry and frames, textures read back, atomic writes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from outputs_samples import brushed_metal, spun_metal
from outputs_util import read_codes

from svbrdf_tool.errors import InputError, OutputError
from svbrdf_tool.io.images import image_spec
from svbrdf_tool.outputs import MATERIAL_WRITERS, write_gltf, write_material
from svbrdf_tool.outputs.gltf import read_glb
from svbrdf_tool.outputs.textures import checked_maps, decode_textures, encode_textures

ATOL_GEOMETRY_M = 1e-7  # float32 positions of a 0.2 m quad


def _accessor(doc, data, index):
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = {5126: np.float32, 5123: np.uint16}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    raw = data[view["byteOffset"]:view["byteOffset"] + view["byteLength"]]
    return np.frombuffer(raw, dtype).reshape(acc["count"], width)


def _load(path):
    if path.suffix == ".glb":
        return read_glb(path)
    doc = json.loads(path.read_text())
    return doc, (path.parent / doc["buffers"][0]["uri"]).read_bytes()


@pytest.mark.parametrize("suffix", [".gltf", ".glb"])
def test_document_geometry_and_material(tmp_path, suffix):
    sv = brushed_metal(32, size_mm=(200.0, 150.0))
    out = write_gltf(sv, tmp_path / f"m{suffix}")
    assert out == tmp_path / f"m{suffix}"
    doc, data = _load(out)
    assert doc["asset"]["version"] == "2.0"
    assert set(doc["extensionsUsed"]) == {"KHR_materials_anisotropy", "KHR_materials_specular"}
    assert "extensionsRequired" not in doc
    prim = doc["meshes"][0]["primitives"][0]
    attr = {k: _accessor(doc, data, i) for k, i in prim["attributes"].items()}
    assert set(attr) == {"POSITION", "NORMAL", "TANGENT", "TEXCOORD_0"}
    pos, nrm, tan, uv = attr["POSITION"], attr["NORMAL"], attr["TANGENT"], attr["TEXCOORD_0"]
    idx = _accessor(doc, data, prim["indices"]).ravel()
    # physical size in metres, in the XZ plane (glTF +Y up), centred
    np.testing.assert_allclose(np.ptp(pos, axis=0), [0.2, 0.0, 0.15], atol=ATOL_GEOMETRY_M)
    np.testing.assert_allclose(pos.mean(0), 0, atol=ATOL_GEOMETRY_M)
    np.testing.assert_array_equal(nrm, np.tile([0, 1, 0], (4, 1)))
    np.testing.assert_array_equal(tan, np.tile([1, 0, 0, 1], (4, 1)))
    # uv (0, 0) = texel row 0 / column 0 = device (-x, +y) = glTF (-X, -Z)
    corner = pos[np.flatnonzero((uv == [0, 0]).all(1))[0]]
    np.testing.assert_allclose(corner, [-0.1, 0, -0.075], atol=ATOL_GEOMETRY_M)
    # u grows along TANGENT (+X), v along -bitangent; bitangent = cross(N, T) * w = -Z
    for a, b in [(0, 1), (0, 2), (1, 3)]:
        d_pos, d_uv = pos[b] - pos[a], uv[b] - uv[a]
        np.testing.assert_allclose(d_pos[0] / 0.2, d_uv[0], atol=1e-6)
        np.testing.assert_allclose(d_pos[2] / 0.15, d_uv[1], atol=1e-6)
    assert np.allclose(np.cross(nrm[0], tan[0, :3]) * tan[0, 3], [0, 0, -1])
    # triangles are counter-clockwise seen from +Y: geometric normal = NORMAL
    for tri in idx.reshape(-1, 3):
        gn = np.cross(pos[tri[1]] - pos[tri[0]], pos[tri[2]] - pos[tri[0]])
        assert gn[1] > 0 and abs(gn[0]) < 1e-12 and abs(gn[2]) < 1e-12
    acc = doc["accessors"][prim["attributes"]["POSITION"]]
    np.testing.assert_allclose(acc["min"], pos.min(0))
    np.testing.assert_allclose(acc["max"], pos.max(0))

    mat = doc["materials"][prim["material"]]
    pbr = mat["pbrMetallicRoughness"]
    assert pbr["metallicFactor"] == 0.0 and pbr["roughnessFactor"] == 1.0
    an = mat["extensions"]["KHR_materials_anisotropy"]
    assert an["anisotropyStrength"] == 1.0 and an["anisotropyRotation"] == 0.0
    spec = mat["extensions"]["KHR_materials_specular"]
    np.testing.assert_allclose(spec["specularColorFactor"], checked_maps(sv)["rho_s"].reshape(-1, 3).max(0))
    assert "alphaMode" not in mat  # fully valid mask: opaque


def test_gltf_textures_round_trip_from_files(tmp_path):
    """Read the PNGs back from disk as a viewer would and recover the parameters exactly as encoded."""
    sv = spun_metal(32)
    out = write_gltf(sv, tmp_path / "m.gltf")
    doc = json.loads(out.read_text())
    mat = doc["materials"][0]
    uri = lambda info: tmp_path / doc["images"][doc["textures"][info["index"]]["source"]]["uri"]
    files = {
        "base_color": uri(mat["pbrMetallicRoughness"]["baseColorTexture"]),
        "metallic_roughness": uri(mat["pbrMetallicRoughness"]["metallicRoughnessTexture"]),
        "normal": uri(mat["normalTexture"]),
        "anisotropy": uri(mat["extensions"]["KHR_materials_anisotropy"]["anisotropyTexture"]),
        "specular_color": uri(mat["extensions"]["KHR_materials_specular"]["specularColorTexture"]),
    }
    depth = {k: image_spec(p)[3] for k, p in files.items()}
    assert depth == {"base_color": "uint8", "specular_color": "uint8", "metallic_roughness": "uint16",
                     "normal": "uint16", "anisotropy": "uint16"}
    codes = {k: read_codes(p) for k, p in files.items()}
    tex = encode_textures(sv)
    for k in files:
        np.testing.assert_array_equal(codes[k], getattr(tex, k), err_msg=k)
    dec = decode_textures(**codes, specular_color_factor=mat["extensions"]["KHR_materials_specular"]["specularColorFactor"])
    m = checked_maps(sv)
    np.testing.assert_allclose(dec["a_max"], np.maximum(m["ax"], m["ay"]), atol=4 * 0.5 / 65535 + 1e-7)
    # spun metal: ax (radial) > ay, so the direction is the tangent: radial, pointing outwards
    assert np.all(np.sum(dec["direction"] * m["t"], -1) > 0.9999)


def test_isotropic_material_omits_the_anisotropy_extension(tmp_path):
    from outputs_samples import isotropic_plastic

    doc, _ = read_glb(write_gltf(isotropic_plastic(8), tmp_path / "m.glb"))
    assert doc["extensionsUsed"] == ["KHR_materials_specular"]
    assert "KHR_materials_anisotropy" not in doc["materials"][0]["extensions"]
    assert [t["name"] for t in doc["textures"]] == ["baseColor", "metallicRoughness", "normal", "specularColor"]
    # roughness = sqrt(alpha) as ever
    assert encode_textures(isotropic_plastic(8, alpha=0.25)).metallic_roughness[0, 0, 1] == 32768
    # one texel of anisotropy brings the extension back
    sv = isotropic_plastic(8)
    sv.roughness[3, 4, 0] *= 1.5
    doc, _ = read_glb(write_gltf(sv, tmp_path / "a.glb"))
    assert "KHR_materials_anisotropy" in doc["materials"][0]["extensions"]


def test_anisotropy_modes(tmp_path):
    from outputs_samples import isotropic_plastic

    from svbrdf_tool.outputs.textures import Q16, anisotropy_from_alphas

    sv = brushed_metal(8)
    never = encode_textures(sv, anisotropy="never")
    assert not never.anisotropic
    m = checked_maps(sv)
    expect = np.round(np.sqrt(np.sqrt(m["ax"] * m["ay"])) * Q16)
    np.testing.assert_array_equal(never.metallic_roughness[..., 1], expect)
    auto = encode_textures(sv)
    np.testing.assert_array_equal(auto.metallic_roughness[..., 1],
                                  np.round(anisotropy_from_alphas(m["ax"], m["ay"])[0] * Q16))
    doc, _ = read_glb(write_gltf(sv, tmp_path / "n.glb", anisotropy="never"))
    assert doc["extensionsUsed"] == ["KHR_materials_specular"]
    doc, _ = read_glb(write_gltf(isotropic_plastic(8), tmp_path / "a.glb", anisotropy="always"))
    assert "KHR_materials_anisotropy" in doc["extensionsUsed"]
    with pytest.raises(InputError, match="anisotropy must be one of auto, always, never"):
        write_gltf(sv, tmp_path / "x.glb", anisotropy="sometimes")


def test_masked_sample_uses_alpha_mask(tmp_path):
    out = write_gltf(brushed_metal(16, mask_border=2), tmp_path / "m.glb")
    doc, _ = read_glb(out)
    assert doc["materials"][0]["alphaMode"] == "MASK" and doc["materials"][0]["alphaCutoff"] == 0.5


def test_gltf_writes_only_its_files_and_replaces_atomically(tmp_path):
    sv = brushed_metal(16)
    write_gltf(sv, tmp_path / "a" / "m.gltf")  # creates the folder
    names = sorted(os.listdir(tmp_path / "a"))
    assert names == ["m.bin", "m.gltf", "m_anisotropy.png", "m_baseColor.png", "m_metallicRoughness.png",
                     "m_normal.png", "m_specularColor.png"]
    write_gltf(sv, tmp_path / "b" / "m.glb")
    assert os.listdir(tmp_path / "b") == ["m.glb"]
    before = {n: (tmp_path / "a" / n).read_bytes() for n in names}
    bad = brushed_metal(16)
    bad.roughness = bad.roughness * 0  # invalid: the old files must stay untouched
    with pytest.raises(InputError):
        write_gltf(bad, tmp_path / "a" / "m.gltf")
    assert {n: (tmp_path / "a" / n).read_bytes() for n in sorted(os.listdir(tmp_path / "a"))} == before


def test_failure_while_writing_leaves_nothing(tmp_path, monkeypatch):
    import svbrdf_tool.outputs.gltf as g

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(g, "glb_bytes", boom)
    with pytest.raises(OutputError, match="No space left on device"):
        write_gltf(brushed_metal(8), tmp_path / "m.glb")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("name, message", [("m.obj", "must end in .gltf or .glb"), ("dir.gltf", "is a directory")])
def test_bad_output_paths(tmp_path, name, message):
    (tmp_path / "dir.gltf").mkdir()
    with pytest.raises(OutputError, match=message):
        write_gltf(brushed_metal(8), tmp_path / name)


def test_write_material_dispatches_on_the_extension(tmp_path):
    assert set(MATERIAL_WRITERS) == {".gltf", ".glb", ".usda", ".usdz"}
    assert write_material(brushed_metal(8), tmp_path / "x.glb").is_file()
    with pytest.raises(OutputError, match="valid: .gltf, .glb, .usda, .usdz"):
        write_material(brushed_metal(8), tmp_path / "x.fbx")


def test_an_independent_reader_loads_the_files(tmp_path):
    """pygltflib (a dev dependency; the writer itself uses only the standard library)."""
    pygltflib = pytest.importorskip("pygltflib")
    for suffix in (".gltf", ".glb"):
        out = write_gltf(brushed_metal(8), tmp_path / f"m{suffix}")
        g = pygltflib.GLTF2().load(str(out))
        prim = g.meshes[0].primitives[0]
        assert prim.attributes.TANGENT is not None and prim.attributes.TEXCOORD_0 is not None
        assert set(g.materials[0].extensions) == {"KHR_materials_anisotropy", "KHR_materials_specular"}
        assert len(g.images) == 5
        if suffix == ".glb":
            assert len(g.binary_blob()) == g.buffers[0].byteLength
