"""USD writer: the sample quad bound to a material with two networks (usd-core).

``write_usd(svbrdf, "material.usda")`` writes ``material.usda``, its PNG textures
(``material_usd_*.png``), ``material.mtlx`` (the MaterialX network as a standalone
document) and ``material_openpbr.mtlx`` (the same material as MaterialX 1.39's
``open_pbr_surface``, reading the same textures plus ``material_openpbr_*.png`` where it is
anisotropic) beside it; ``write_usd(svbrdf, "material.usdz")`` writes one USDZ package
(UsdUtils.CreateNewUsdzPackage) holding the layer and its textures.

Stage: ``upAxis = "Y"``, ``metersPerUnit = 1``, the same geometry as the glTF file
(:mod:`.geometry`): ``/sample`` (Xform, kind component, the default prim) holds
``/sample/quad`` (Mesh: one quad, ``normals`` +Y, ``primvars:st`` with (0, 0) at the
image's bottom-left, i.e. ``st = (u, 1 - v)``) bound to ``/sample/Looks/material``.

The material carries

- a **UsdPreviewSurface** network (universal render context; the fallback every USD
  viewer reads): specular workflow; ``diffuseColor`` = rho_d (sRGB texture);
  ``specularColor`` = F0 = 0.04 rho_s (sRGB texture rho_s / max scaled by 0.04 max);
  ``roughness`` = an isotropic compromise ``(ax ay)^(1/4)`` (16-bit texture; the preview
  model has no anisotropy); ``normal`` from the tangent-space normal map read raw with
  scale (2, 2, 2, 1) and bias (-1, -1, -1, 0); ``opacity`` = mask with threshold 0.5
  where texels are invalid;
- a **MaterialX** network under the ``mtlx`` render context (:mod:`.materialx`):
  ``ND_gltf_pbr_surfaceshader`` with the anisotropy, reading the same textures.

Texture encodings are those of :mod:`.textures` (shared with the glTF writer).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._version import __version__
from ..errors import OutputError
from . import materialx as mtlx
from ..safety import check_output
from ._atomic import check_suffix, staged
from .geometry import sample_quad
from .gltf import write_texture_png
from ..physics.ggx import F0 as F0_DIELECTRIC
from .textures import MaterialTextures, encode_textures

SUFFIXES = (".usda", ".usdz")

# texture slots of the USD asset: (key in MaterialTextures, file-name part, writer)
TEXTURE_SLOTS = (
    ("base_color", "baseColor", "srgb8"),
    ("metallic_roughness", "metallicRoughness", "linear16"),
    ("normal", "normal", "linear16"),
    ("anisotropy", "anisotropy", "linear16"),
    ("specular_color", "specularColor", "srgb8"),
    ("preview_roughness", "roughnessPreview", "linear16"),
)

# MaterialX input types -> Sdf value type names (as usdMtlx maps them)
_MTLX_TO_SDF = {
    "float": "Float", "integer": "Int", "string": "String", "filename": "Asset",
    "color3": "Color3f", "vector3": "Float3", "vector2": "Float2", "surfaceshader": "Token",
}


def texture_slots(tex: MaterialTextures) -> tuple:
    """The USD asset's textures: all of ``TEXTURE_SLOTS`` less the anisotropy of an isotropic material."""
    return tuple(s for s in TEXTURE_SLOTS if s[0] != "anisotropy" or tex.anisotropic)


def _texture_names(stem: str, tex: MaterialTextures) -> dict:
    return {key: f"{stem}_usd_{part}.png" for key, part, _ in texture_slots(tex)}


def build_stage(stage, tex: MaterialTextures, files: dict, sample_size_mm, name: str, extras: dict | None = None):
    """Author the sample, its mesh and its material on ``stage`` (a new, empty stage)."""
    from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdShade, Vt  # usd-core loads in ~0.5 s: only when USD is written

    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/sample")
    stage.SetDefaultPrim(root.GetPrim())
    Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)
    root.GetPrim().SetDocumentation(f"SVBRDF sample '{name}' written by svbrdf-tool {__version__}")
    if extras:
        root.GetPrim().SetCustomDataByKey("svbrdf_tool", extras)

    q = sample_quad(sample_size_mm)
    mesh = UsdGeom.Mesh.Define(stage, "/sample/quad")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(q["positions_m"]))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in q["face"]]))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(q["normals"]))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateDoubleSidedAttr(False)
    lo, hi = q["positions_m"].min(0), q["positions_m"].max(0)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    st.Set(Vt.Vec2fArray.FromNumpy(q["st"]))

    UsdGeom.Scope.Define(stage, "/sample/Looks")
    mat = UsdShade.Material.Define(stage, "/sample/Looks/material")
    mpath = mat.GetPath()

    # ---------------- UsdPreviewSurface network
    reader = UsdShade.Shader.Define(stage, mpath.AppendChild("st_reader"))
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    st_out = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)

    def texture(prim_name, key, color_space, scale=None, bias=None):
        sh = UsdShade.Shader.Define(stage, mpath.AppendChild(prim_name))
        sh.CreateIdAttr("UsdUVTexture")
        sh.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"./{files[key]}"))
        sh.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_out)
        sh.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
        sh.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
        sh.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(color_space)
        if scale is not None:
            sh.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*scale))
        if bias is not None:
            sh.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*bias))
        return sh

    diffuse = texture("diffuse_texture", "base_color", "sRGB")
    f0 = [F0_DIELECTRIC * float(v) for v in tex.specular_color_factor]
    specular = texture("specular_texture", "specular_color", "sRGB", scale=(*f0, 1.0))
    rough = texture("roughness_texture", "preview_roughness", "raw")
    normal = texture("normal_texture", "normal", "raw", scale=(2.0, 2.0, 2.0, 1.0), bias=(-1.0, -1.0, -1.0, 0.0))

    ps = UsdShade.Shader.Define(stage, mpath.AppendChild("preview_surface"))
    ps.CreateIdAttr("UsdPreviewSurface")
    ps.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(1)
    ps.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        diffuse.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
    ps.CreateInput("specularColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        specular.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
    ps.CreateInput("roughness", Sdf.ValueTypeNames.Float).ConnectToSource(
        rough.CreateOutput("r", Sdf.ValueTypeNames.Float))
    ps.CreateInput("normal", Sdf.ValueTypeNames.Normal3f).ConnectToSource(
        normal.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
    ps.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    if tex.masked:
        ps.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(
            diffuse.CreateOutput("a", Sdf.ValueTypeNames.Float))
        ps.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(0.5)
    mat.CreateSurfaceOutput().ConnectToSource(ps.CreateOutput("surface", Sdf.ValueTypeNames.Token))

    # ---------------- MaterialX network (render context "mtlx")
    nodes = mtlx.network({k: f"./{v}" for k, v in files.items()}, tex.specular_color_factor, tex.masked,
                         tex.anisotropic)
    shaders = {}
    for n in nodes:
        sh = UsdShade.Shader.Define(stage, mpath.AppendChild(f"mtlx_{n.name}"))
        sh.CreateIdAttr(n.nodedef)
        shaders[n.name] = sh
        for oname, otype in n.outputs.items():
            sh.CreateOutput(oname, getattr(Sdf.ValueTypeNames, _MTLX_TO_SDF[otype]))
    for n in nodes:
        sh = shaders[n.name]
        for iname, (mtype, value) in n.inputs.items():
            inp = sh.CreateInput(iname, getattr(Sdf.ValueTypeNames, _MTLX_TO_SDF[mtype]))
            if isinstance(value, mtlx.Conn):
                inp.ConnectToSource(shaders[value.node].GetOutput(value.output))
            elif mtype == "filename":
                inp.Set(Sdf.AssetPath(value))
            elif mtype == "color3":
                inp.Set(Gf.Vec3f(*map(float, value)))
            else:
                inp.Set(value)
            if iname in n.colorspace:
                inp.GetAttr().SetColorSpace(n.colorspace[iname])
    mat.CreateSurfaceOutput("mtlx").ConnectToSource(shaders[nodes[-1].name].GetOutput("out"))

    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(mat)
    return nodes


def _extras(svbrdf, tex: MaterialTextures) -> dict:
    return {
        "version": __version__,
        "sample_size_mm": [float(v) for v in np.asarray(svbrdf.sample_size_mm).ravel()[:2]],
        "specular_albedo_max": [float(v) for v in tex.specular_color_factor],
        "resolution": int(tex.stats["resolution"]),
    }


def write_usd(svbrdf, path: str | os.PathLike, *, name: str | None = None, source=None,
              anisotropy: str = "auto") -> Path:
    """Write ``svbrdf`` as USD: ``path`` ending in ``.usda`` (+ PNGs + ``.mtlx``) or ``.usdz``.

    Parameters
    ----------
    svbrdf : SVBRDF  the maps (docs/design.md section 4); validated (:func:`.textures.checked_maps`).
    path : output file; its folder is created if missing; existing files are replaced.  Never one
        that is, contains or lies inside the maps folder ``svbrdf`` was read from (``svbrdf.sources``).
    name : material name (default: the file's stem), recorded in the layer's documentation.
    source : the maps folder, named in error messages.
    anisotropy : "auto" (default), "always" or "never": whether the anisotropy is carried
        (:func:`.textures.encode_textures`; "auto" drops it only for isotropic maps).

    Returns the path of the main file.  Written atomically (nothing is left in place on
    failure).  Raises :class:`~svbrdf_tool.errors.InputError` for invalid maps and
    :class:`~svbrdf_tool.errors.OutputError` for a bad or unwritable ``path``.
    """
    from pxr import Sdf, Usd, UsdUtils  # as in write_usd

    check_output(path, getattr(svbrdf, "sources", ()))  # never over the maps folder it was read from (svbrdf_tool.safety)
    path = check_suffix(path, SUFFIXES)
    usdz = path.suffix.lower() == ".usdz"
    tex = encode_textures(svbrdf, source, anisotropy)
    name = name or path.stem
    files = _texture_names(path.stem, tex)
    with staged(path, SUFFIXES) as st:
        # textures and the layer live in the staging folder under their final names; for a
        # .usdz they are packaged from there and only the package is committed
        place = (lambda n: st.dir / n) if usdz else st.path
        for key, _, kind in texture_slots(tex):
            write_texture_png(place(files[key]), getattr(tex, key), kind)
        layer_path = place(f"{path.stem}.usda")
        stage = Usd.Stage.CreateNew(str(layer_path))
        nodes = build_stage(stage, tex, files, svbrdf.sample_size_mm, name, _extras(svbrdf, tex))
        stage.GetRootLayer().Save()
        if usdz:
            if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(layer_path)), str(st.path(path.name))):
                raise OutputError("USDZ packaging failed", path)
        else:
            mtlx.write_mtlx(nodes, f"M_{_identifier(name)}", st.path(f"{path.stem}.mtlx"))
            _write_openpbr(st, path.stem, tex, files, name)
    return path


OPENPBR_SLOTS = (("openpbr_roughness", "roughness"), ("openpbr_tangent", "tangent"))
"""Textures only the OpenPBR document reads (anisotropic materials): (key in MaterialTextures, file-name part)."""


def _write_openpbr(st, stem: str, tex: MaterialTextures, files: dict, name: str) -> None:
    """``STEM_openpbr.mtlx`` (:func:`.materialx.openpbr_network`) and its own textures, staged in ``st``."""
    own = {key: f"{stem}_openpbr_{part}.png" for key, part in OPENPBR_SLOTS} if tex.anisotropic else {}
    for key, file in own.items():
        write_texture_png(st.path(file), getattr(tex, key), "linear16")
    nodes = mtlx.openpbr_network({k: f"./{v}" for k, v in {**files, **own}.items()}, tex.specular_color_factor,
                                 tex.masked, tex.anisotropic)
    mtlx.write_mtlx(nodes, f"M_{_identifier(name)}_openpbr", st.path(f"{stem}_openpbr.mtlx"))


def _identifier(name: str) -> str:
    """``name`` as a MaterialX/USD identifier (letters, digits, underscores; not starting with a digit)."""
    s = "".join(c if c.isalnum() or c == "_" else "_" for c in name) or "material"
    return s if not s[0].isdigit() else f"_{s}"
