"""USD writer: UsdValidation-clean .usda/.usdz, st orientation, the two material networks, and the
MaterialX document validated by MaterialX itself."""

from __future__ import annotations

import os
import zipfile

import numpy as np
import pytest
from outputs_samples import brushed_metal, isotropic_plastic, spun_metal
from outputs_util import read_codes, usd_validation_errors

from svbrdf_tool.errors import InputError, OutputError
from svbrdf_tool.outputs import write_usd
from svbrdf_tool.outputs.geometry import sample_quad
from svbrdf_tool.outputs.materialx import validate_mtlx
from svbrdf_tool.outputs.textures import encode_textures

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, UsdShade  # noqa: E402

MATERIALS = {
    "brushed": lambda: brushed_metal(32),
    "brushed_masked": lambda: brushed_metal(32, mask_border=3, size_mm=(120.0, 80.0)),
    "spun": lambda: spun_metal(32),
    "isotropic": lambda: isotropic_plastic(16),
}


@pytest.mark.parametrize("name", MATERIALS)
@pytest.mark.parametrize("suffix", [".usda", ".usdz"])
def test_usd_validation_clean(tmp_path, name, suffix):
    path = write_usd(MATERIALS[name](), tmp_path / f"{name}{suffix}")
    errors, excluded = usd_validation_errors(path)
    assert errors == []
    # the only excluded findings are the MaterialX ND_* ids, one per MaterialX shader prim
    assert excluded and all(e.startswith("ND_") for e in excluded)
    assert len(excluded) == len({e for e in excluded})


def test_usd_validation_catches_broken_files(tmp_path):
    path = write_usd(brushed_metal(16), tmp_path / "m.usda")
    stage = Usd.Stage.Open(str(path))
    mat = "/sample/Looks/material"
    stage.GetPrimAtPath(f"{mat}/normal_texture").GetAttribute("inputs:sourceColorSpace").Set("sRGB")
    stage.GetPrimAtPath(f"{mat}/diffuse_texture").GetAttribute("inputs:file").Set(Sdf.AssetPath("./missing.png"))
    stage.GetRootLayer().Save()
    errors, _ = usd_validation_errors(path)
    names = {e.split(":")[0] for e in errors}
    assert {"InvalidSourceColorSpace", "UnresolvableDependency"} <= names, errors


def test_stage_geometry_st_and_binding(tmp_path):
    sv = brushed_metal(16, size_mm=(200.0, 150.0))
    stage = Usd.Stage.Open(str(write_usd(sv, tmp_path / "m.usda")))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/sample")
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/sample/quad"))
    points = np.array(mesh.GetPointsAttr().Get())
    idx = np.array(mesh.GetFaceVertexIndicesAttr().Get())
    st = np.array(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").Get())
    q = sample_quad(sv.sample_size_mm)
    np.testing.assert_allclose(points, q["positions_m"])  # same geometry as the glTF file
    # USD st: (0, 0) bottom-left of the image; texel row 0 (top, device +y, glTF -Z) has t = 1
    top = points[:, 2] < 0
    assert np.all(st[top, 1] == 1) and np.all(st[~top, 1] == 0)
    np.testing.assert_allclose(st[:, 0], (points[:, 0] + 0.1) / 0.2, atol=1e-6)
    np.testing.assert_allclose(st, np.stack([q["uv"][:, 0], 1 - q["uv"][:, 1]], -1))
    # one counter-clockwise face seen from +Y (rightHanded): its normal is the authored normal
    p = points[idx]
    face_normal = np.cross(p[1] - p[0], p[2] - p[0])
    assert face_normal[1] > 0 and mesh.GetOrientationAttr().Get() == "rightHanded"
    np.testing.assert_array_equal(np.array(mesh.GetNormalsAttr().Get()), np.tile([0, 1, 0], (4, 1)))
    mat, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    assert mat.GetPath() == Sdf.Path("/sample/Looks/material")


def _source(inp):
    (src,) = inp.GetConnectedSources()[0]
    return src.source.GetPrim(), str(src.sourceName)


def test_preview_surface_network(tmp_path):
    sv = brushed_metal(16, mask_border=2)
    path = write_usd(sv, tmp_path / "m.usda")
    stage = Usd.Stage.Open(str(path))
    mat = UsdShade.Material(stage.GetPrimAtPath("/sample/Looks/material"))
    surf = mat.ComputeSurfaceSource()[0]
    assert surf.GetIdAttr().Get() == "UsdPreviewSurface"
    assert surf.GetInput("useSpecularWorkflow").Get() == 1
    tex = encode_textures(sv)

    def reader(name):
        prim, out = _source(surf.GetInput(name))
        sh = UsdShade.Shader(prim)
        assert sh.GetIdAttr().Get() == "UsdUVTexture"
        st_prim, _ = _source(sh.GetInput("st"))
        assert UsdShade.Shader(st_prim).GetInput("varname").Get() == "st"
        return sh, out

    normal, out = reader("normal")
    assert out == "rgb" and normal.GetInput("sourceColorSpace").Get() == "raw"
    assert tuple(normal.GetInput("scale").Get()) == (2, 2, 2, 1)
    assert tuple(normal.GetInput("bias").Get()) == (-1, -1, -1, 0)
    diffuse, out = reader("diffuseColor")
    assert diffuse.GetInput("sourceColorSpace").Get() == "sRGB"
    opacity, out_a = reader("opacity")
    assert opacity.GetPath() == diffuse.GetPath() and out_a == "a"
    assert surf.GetInput("opacityThreshold").Get() == 0.5
    spec, _ = reader("specularColor")
    # F0 = 0.04 rho_s: the texture holds rho_s / max, scaled back by 0.04 max
    np.testing.assert_allclose(np.array(spec.GetInput("scale").Get())[:3], 0.04 * tex.specular_color_factor, rtol=1e-6)
    rough, out = reader("roughness")
    assert rough.GetInput("sourceColorSpace").Get() == "raw" and out == "r"
    # every texture file exists beside the layer and holds the shared encoding
    f = lambda sh: tmp_path / sh.GetInput("file").Get().path.lstrip("./")
    np.testing.assert_array_equal(read_codes(f(normal)), tex.normal)
    np.testing.assert_array_equal(read_codes(f(diffuse)), tex.base_color)
    np.testing.assert_array_equal(read_codes(f(rough))[..., 0], tex.preview_roughness)


def test_materialx_network_matches_mtlx_document_and_validates(tmp_path):
    import MaterialX as mx

    path = write_usd(spun_metal(16), tmp_path / "m.usda")
    mtlx_path = tmp_path / "m.mtlx"
    ok, msg = validate_mtlx(mtlx_path)
    assert ok, msg
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(mtlx_path))
    stage = Usd.Stage.Open(str(path))
    mat = UsdShade.Material(stage.GetPrimAtPath("/sample/Looks/material"))
    surf = mat.ComputeSurfaceSource("mtlx")[0]
    assert surf.GetIdAttr().Get() == "ND_gltf_pbr_surfaceshader"
    # walk the USD network and compare every node with the .mtlx document
    seen = set()

    def walk(shader):
        name = shader.GetPrim().GetName().removeprefix("mtlx_")
        if name in seen:
            return
        seen.add(name)
        node = doc.getNode(name)
        assert node is not None, name
        assert node.getNodeDefString() == shader.GetIdAttr().Get()
        for inp in shader.GetInputs():
            x = node.getInput(inp.GetBaseName())
            assert x is not None, (name, inp.GetBaseName())
            if inp.HasConnectedSource():
                src, out = _source(inp)
                assert x.getNodeName() == src.GetName().removeprefix("mtlx_")
                if x.getOutputString():
                    assert x.getOutputString() == out
                walk(UsdShade.Shader(src))
            else:
                v = inp.Get()
                if isinstance(v, Sdf.AssetPath):
                    assert v.path == x.getValueString()
                    assert (tmp_path / v.path).is_file()
                    cs = inp.GetAttr().GetColorSpace() or ""
                    assert cs == x.getColorSpace()
                elif isinstance(v, str):
                    assert v == x.getValueString()
                else:
                    np.testing.assert_allclose(np.atleast_1d(np.array(v, float)),
                                               np.atleast_1d(np.array(x.getValue(), float)), rtol=1e-6)
        assert len(shader.GetInputs()) == len(node.getInputs())

    walk(surf)
    assert len(seen) == len(doc.getNodes()) - 1  # every node but the surfacematerial
    names = {i.getName() for i in doc.getNode("gltf_pbr_surface").getInputs()}
    assert {"anisotropy_strength", "anisotropy_rotation", "roughness", "normal", "specular_color"} <= names


def test_isotropic_material_has_no_anisotropy_node(tmp_path):
    write_usd(isotropic_plastic(8), tmp_path / "m.usda")
    ok, msg = validate_mtlx(tmp_path / "m.mtlx")
    assert ok, msg
    text = (tmp_path / "m.mtlx").read_text()
    assert "anisotropy" not in text
    assert not (tmp_path / "m_usd_anisotropy.png").exists()
    errors, _ = usd_validation_errors(tmp_path / "m.usda")
    assert errors == []


@pytest.mark.parametrize("old, new", [
    ('name="roughness" type="float"', 'name="roughness" type="color3"'),  # type mismatch
    ('nodename="normal_map"', 'nodename="no_such_node"'),  # dangling connection
    ('"ND_gltf_anisotropy_image"', '"ND_gltf_anisotropy_image_9"'),  # unknown nodedef
])
def test_materialx_validation_catches_a_broken_document(tmp_path, old, new):
    write_usd(brushed_metal(8), tmp_path / "m.usda")
    text = (tmp_path / "m.mtlx").read_text()
    assert old in text
    (tmp_path / "bad.mtlx").write_text(text.replace(old, new))
    ok, msg = validate_mtlx(tmp_path / "bad.mtlx")
    assert not ok and msg


def test_materialx_generates_a_glsl_shader_with_anisotropy(tmp_path):
    """MaterialX's own GLSL generator turns the document into a shader (every node has an
    implementation), and the anisotropy reaches it."""
    import MaterialX as mx
    from MaterialX import PyMaterialXGenGlsl as mx_glsl
    from MaterialX import PyMaterialXGenShader as mx_gen

    from svbrdf_tool.outputs.materialx import load_standard_libraries

    write_usd(brushed_metal(8), tmp_path / "m.usda")
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(tmp_path / "m.mtlx"))
    doc.importLibrary(load_standard_libraries())
    gen = mx_glsl.GlslShaderGenerator.create()
    ctx = mx_gen.GenContext(gen)
    ctx.registerSourceCodeSearchPath(mx.getDefaultDataSearchPath())
    shader = gen.generate("M_m", doc.getNode("M_m"), ctx)
    pixel = shader.getSourceCode(mx_gen.PIXEL_STAGE)
    assert "anisotropy_image" in pixel and "gltf_pbr_surface" in pixel


def test_usdz_package_holds_layer_and_textures(tmp_path):
    path = write_usd(brushed_metal(16), tmp_path / "m.usdz")
    assert os.listdir(tmp_path) == ["m.usdz"]
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        assert names[0] == "m.usda"  # the root layer comes first
        assert all(i.compress_type == zipfile.ZIP_STORED for i in z.infolist())
    assert sorted(names[1:]) == sorted(f"m_usd_{p}.png" for p in (
        "baseColor", "metallicRoughness", "normal", "anisotropy", "specularColor", "roughnessPreview"))


def test_usda_files_and_atomic_failure(tmp_path, monkeypatch):
    write_usd(brushed_metal(8), tmp_path / "m.usda")
    assert sorted(os.listdir(tmp_path)) == sorted(["m.usda", "m.mtlx", "m_openpbr.mtlx", "m_openpbr_roughness.png",
                                                   "m_openpbr_tangent.png"] + [f"m_usd_{p}.png" for p in (
        "baseColor", "metallicRoughness", "normal", "anisotropy", "specularColor", "roughnessPreview")])
    import svbrdf_tool.outputs.materialx as mtlx

    def boom(*a, **k):
        raise OSError(13, "Permission denied")

    monkeypatch.setattr(mtlx, "write_mtlx", boom)
    with pytest.raises(OutputError, match="Permission denied"):
        write_usd(brushed_metal(8), tmp_path / "new" / "x.usda")
    assert os.listdir(tmp_path / "new") == []
    with pytest.raises(OutputError, match="must end in .usda or .usdz"):
        write_usd(brushed_metal(8), tmp_path / "x.usdc")
    bad = brushed_metal(8)
    bad.normal = bad.normal * 3
    with pytest.raises(InputError, match="not unit length"):
        write_usd(bad, tmp_path / "y.usda")


# ---------------------------------------------------------------- OpenPBR (m_openpbr.mtlx)
def _openpbr_doc(path):
    import MaterialX as mx

    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(path))
    return doc


def _generate_glsl(path) -> str:
    import MaterialX as mx
    from MaterialX import PyMaterialXGenGlsl as mx_glsl
    from MaterialX import PyMaterialXGenShader as mx_gen

    from svbrdf_tool.outputs.materialx import load_standard_libraries

    doc = _openpbr_doc(path)
    doc.importLibrary(load_standard_libraries())
    gen = mx_glsl.GlslShaderGenerator.create()
    ctx = mx_gen.GenContext(gen)
    ctx.registerSourceCodeSearchPath(mx.getDefaultDataSearchPath())
    name = next(m.getName() for m in doc.getMaterialNodes())
    return gen.generate(name, doc.getNode(name), ctx).getSourceCode(mx_gen.PIXEL_STAGE)


def test_openpbr_mapping_round_trip_over_the_alpha_range():
    """open_pbr_anisotropy(openpbr_from_alphas(ax, ay)) = (a_max, a_min): exact up to rounding, and within
    1.4e-5 (docs/materials.md) after 16-bit storage of specular_roughness and its anisotropy."""
    from svbrdf_tool.outputs.textures import Q16, alphas_from_openpbr, openpbr_from_alphas

    g = np.linspace(0.006, 0.503, 401)
    ax, ay = np.meshgrid(g, g)
    r, a = openpbr_from_alphas(ax, ay)
    assert 0 < r.min() and r.max() <= 1 and 0 <= a.min() and a.max() < 1  # the spec's [0, 1] ranges
    a_min, a_max = alphas_from_openpbr(r, a)
    np.testing.assert_allclose(a_max, np.maximum(ax, ay), rtol=1e-14)
    np.testing.assert_allclose(a_min, np.minimum(ax, ay), rtol=1e-14)
    q = lambda v: np.round(v * Q16) / Q16
    a_min, a_max = alphas_from_openpbr(q(r), q(a))
    assert np.abs(a_max - np.maximum(ax, ay)).max() < 1.4e-5 and np.abs(a_min - np.minimum(ax, ay)).max() < 1.4e-5


def test_openpbr_document_reads_the_alphas_and_the_tangent(tmp_path):
    """The textures the OpenPBR document reads give back the maps' alphas, the axis of the larger one
    (tangent space, 3-D) and rho_s = specular_weight x specular_color."""
    from svbrdf_tool.outputs.materialx import openpbr_specular
    from svbrdf_tool.outputs.textures import Q16, alphas_from_openpbr, checked_maps

    sv = brushed_metal(16)
    write_usd(sv, tmp_path / "m.usda")
    ok, msg = validate_mtlx(tmp_path / "m_openpbr.mtlx")
    assert ok, msg
    doc = _openpbr_doc(tmp_path / "m_openpbr.mtlx")
    surf = doc.getNode("open_pbr_surface")
    assert surf.getNodeDefString() == "ND_open_pbr_surface_surfaceshader"
    assert surf.getInput("specular_roughness").getNodeName() == "specular_roughness_channels"
    assert surf.getInput("specular_roughness").getOutputString() == "outx"
    assert surf.getInput("specular_roughness_anisotropy").getOutputString() == "outy"
    assert surf.getInput("geometry_tangent").getNodeName() == "tangent_map"
    m = checked_maps(sv)
    codes = read_codes(tmp_path / "m_openpbr_roughness.png") / Q16
    a_min, a_max = alphas_from_openpbr(codes[..., 0], codes[..., 1])
    assert np.abs(a_max - np.maximum(m["ax"], m["ay"])).max() < 1.4e-5
    assert np.abs(a_min - np.minimum(m["ax"], m["ay"])).max() < 1.4e-5
    d = read_codes(tmp_path / "m_openpbr_tangent.png") / Q16 * 2 - 1
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    axis = np.where((m["ax"] >= m["ay"])[..., None], m["t"], np.cross(m["n"], m["t"]))
    assert np.abs(np.sum(d * axis, -1)).min() > 1 - 1e-8  # the same axis, to 16-bit precision
    assert np.abs(np.sum(d * m["n"], -1)).max() < 1e-4  # in the shading plane
    weight = float(surf.getInput("specular_weight").getValueString())
    factor = np.array(doc.getNode("specular_color_image").getInput("factor").getValue().asTuple())
    tex = encode_textures(sv)
    w, f = openpbr_specular(tex.specular_color_factor)
    assert weight == pytest.approx(w) and list(factor) == pytest.approx(f, rel=1e-6)
    np.testing.assert_allclose(weight * factor, tex.specular_color_factor, rtol=1e-6)
    assert weight > 1 and weight == pytest.approx(float(m["rho_s"].max())) and factor.max() == pytest.approx(1.0)
    assert "tangent_map" in _generate_glsl(tmp_path / "m_openpbr.mtlx")


def test_openpbr_document_of_an_isotropic_material(tmp_path):
    write_usd(isotropic_plastic(8), tmp_path / "m.usda")
    ok, msg = validate_mtlx(tmp_path / "m_openpbr.mtlx")
    assert ok, msg
    text = (tmp_path / "m_openpbr.mtlx").read_text()
    assert "anisotropy" not in text and "geometry_tangent" not in text and "./m_usd_roughnessPreview.png" in text
    assert not list(tmp_path.glob("m_openpbr_*.png"))
    assert "open_pbr_surface" in _generate_glsl(tmp_path / "m_openpbr.mtlx")


def test_openpbr_document_of_a_masked_material_carries_the_opacity(tmp_path):
    write_usd(brushed_metal(16, mask_border=3), tmp_path / "m.usda")
    ok, msg = validate_mtlx(tmp_path / "m_openpbr.mtlx")
    assert ok, msg
    opacity = _openpbr_doc(tmp_path / "m_openpbr.mtlx").getNode("open_pbr_surface").getInput("geometry_opacity")
    assert opacity.getNodeName() == "base_color_image" and opacity.getOutputString() == "outa"
