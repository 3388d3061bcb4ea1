"""The MaterialX networks of the material: glTF PBR (``gltf_pbr``) reading the glTF textures, and OpenPBR.

Why ``gltf_pbr`` (``ND_gltf_pbr_surfaceshader``) rather than ``standard_surface`` or
``open_pbr_surface``: it is MaterialX's definition of exactly the glTF 2.0 material
model with ``KHR_materials_anisotropy`` and ``KHR_materials_specular``.  Its
roughness/anisotropy parametrisation (``alpha_t = mix(r^2, 1, s^2)``, ``alpha_b =
r^2``) is the one :mod:`.textures` inverts exactly, and the library's
``gltf_anisotropy_image`` node reads the very anisotropy texture the glTF file uses
(RG direction, B strength) and turns it into ``anisotropy_strength`` /
``anisotropy_rotation``.  ``standard_surface`` would need a different, lossy mapping
(``specular_anisotropy`` is an aspect parameter with its own curve, and
``specular_rotation`` a scalar angle in [0, 1] whose wrap-around cannot be filtered);
OpenPBR has no rotation input (its direction is ``geometry_tangent``).  With gltf_pbr, USD
and glTF carry the same numbers.

:func:`openpbr_network` describes the same material as ``open_pbr_surface`` (MaterialX
1.39, OpenPBR 1.1.1) for the standalone ``*_openpbr.mtlx`` beside the ``.mtlx``: the same
textures, plus a roughness/anisotropy texture and a tangent texture of its own where the
material is anisotropic (the mapping: :func:`.textures.openpbr_from_alphas`,
docs/materials.md).

The network is described once (:func:`network`) and emitted both as UsdShade
``Shader`` prims (:mod:`.usd`, render context ``mtlx``) and as a standalone ``.mtlx``
document (:func:`write_mtlx`), validated by MaterialX's own ``Document.validate``.

Texture coordinates: MaterialX (like USD) puts (0, 0) at an image's bottom-left; the
USD mesh's ``st`` primvar is already flipped (``t = 1 - v``), and a standalone use of
the ``.mtlx`` expects the same convention of its geometry's UV0.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

MTLX_VERSION = "1.39"
SURFACE_NODEDEF = "ND_gltf_pbr_surfaceshader"
OPENPBR_NODEDEF = "ND_open_pbr_surface_surfaceshader"


@dataclass
class Node:
    """One MaterialX node: ``inputs`` maps name -> (mtlx type, value) or (mtlx type, Conn)."""

    name: str
    category: str
    nodedef: str
    type: str  # output type, or "multioutput"
    inputs: dict = field(default_factory=dict)
    colorspace: dict = field(default_factory=dict)  # input name -> colorspace of a filename input
    outputs: dict = field(default_factory=dict)  # output name -> mtlx type


@dataclass(frozen=True)
class Conn:
    """A connection to ``node``'s ``output``."""

    node: str
    output: str


_CLAMP = {"uaddressmode": ("string", "clamp"), "vaddressmode": ("string", "clamp")}


def _base_color_image(file: str) -> Node:
    return Node("base_color_image", "gltf_colorimage", "ND_gltf_colorimage", "multioutput",
                {"file": ("filename", file)}, {"file": "srgb_texture"}, {"outcolor": "color3", "outa": "float"})


def _vector_map(name: str, file: str) -> Node:
    """A tangent-space vector texture (``v * 0.5 + 0.5``) turned into a world-space unit vector."""
    return Node(name, "gltf_normalmap", "ND_gltf_normalmap_vector3_1_0", "vector3",
                {"file": ("filename", file), **_CLAMP}, outputs={"out": "vector3"})


def _raw_image(name: str, file: str, mtype: str = "vector3") -> Node:
    return Node(name, "gltf_image", f"ND_gltf_image_{mtype}_{mtype}_1_0", mtype,
                {"file": ("filename", file), **_CLAMP}, outputs={"out": mtype})


def _channels(name: str, source: str) -> Node:
    return Node(name, "separate3", "ND_separate3_vector3", "multioutput", {"in": ("vector3", Conn(source, "out"))},
                outputs={"outx": "float", "outy": "float", "outz": "float"})


def _specular_color_image(file: str, factor) -> Node:
    return Node("specular_color_image", "gltf_image", "ND_gltf_image_color3_color3_1_0", "color3",
                {"file": ("filename", file), "factor": ("color3", [float(v) for v in factor]), **_CLAMP},
                {"file": "srgb_texture"}, {"out": "color3"})


def network(files: dict, specular_color_factor, masked: bool, anisotropic: bool = True) -> list[Node]:
    """Nodes of the MaterialX network, upstream first; the last is the gltf_pbr surface shader.

    ``files`` maps ``base_color``, ``metallic_roughness``, ``normal``, ``anisotropy``,
    ``specular_color`` to texture file paths (as written into the document).  Without
    ``anisotropic`` (strength 0 everywhere) the anisotropy image is left out and
    ``anisotropy_strength`` keeps its default 0.
    """
    nodes = [
        _base_color_image(files["base_color"]),
        _raw_image("metallic_roughness_image", files["metallic_roughness"]),
        _channels("metallic_roughness_channels", "metallic_roughness_image"),
        _vector_map("normal_map", files["normal"]),
        _specular_color_image(files["specular_color"], specular_color_factor),
    ]
    if anisotropic:
        nodes.append(Node("anisotropy_image", "gltf_anisotropy_image", "ND_gltf_anisotropy_image", "multioutput",
                          {"file": ("filename", files["anisotropy"]), "anisotropy_strength": ("float", 1.0),
                           "anisotropy_rotation": ("float", 0.0)},
                          outputs={"anisotropy_strength_out": "float", "anisotropy_rotation_out": "float"}))
    surface = {
        "base_color": ("color3", Conn("base_color_image", "outcolor")),
        "metallic": ("float", 0.0),
        "roughness": ("float", Conn("metallic_roughness_channels", "outy")),
        "normal": ("vector3", Conn("normal_map", "out")),
        "specular": ("float", 1.0),
        "specular_color": ("color3", Conn("specular_color_image", "out")),
        "ior": ("float", 1.5),
    }
    if anisotropic:
        surface["anisotropy_strength"] = ("float", Conn("anisotropy_image", "anisotropy_strength_out"))
        surface["anisotropy_rotation"] = ("float", Conn("anisotropy_image", "anisotropy_rotation_out"))
    if masked:
        surface["alpha"] = ("float", Conn("base_color_image", "outa"))
        surface["alpha_mode"] = ("integer", 1)  # MASK
        surface["alpha_cutoff"] = ("float", 0.5)
    nodes.append(Node("gltf_pbr_surface", "gltf_pbr", SURFACE_NODEDEF, "surfaceshader", surface,
                      outputs={"out": "surfaceshader"}))
    return nodes


def openpbr_specular(specular_color_factor) -> tuple[float, list[float]]:
    """``(specular_weight, factor)`` of the OpenPBR document: rho_s = specular_weight x specular_color.

    OpenPBR's dielectric reflection is ``specular_color`` x the Fresnel factor of an IOR whose
    F0 is ``specular_weight`` x F0(1.5) = 0.04 ``specular_weight`` (F90 = 1), and ``specular_color``
    must lie in [0, 1].  With ``m = max(1, max rho_s)`` over texels and channels,
    ``specular_weight = m`` and ``specular_color = rho_s / m`` (the specular texture times
    ``factor = specular_color_factor / m``): F0 = 0.04 rho_s, ours exactly; at grazing
    incidence ``rho_s / m`` (ours: rho_s), equal wherever m = 1, i.e. for rho_s <= 1.
    """
    f = [float(v) for v in specular_color_factor]
    m = max([1.0] + f)
    return m, [v / m for v in f]


def openpbr_network(files: dict, specular_color_factor, masked: bool, anisotropic: bool = True) -> list[Node]:
    """Nodes of the OpenPBR network (``ND_open_pbr_surface_surfaceshader``), upstream first.

    ``files`` maps ``base_color``, ``normal``, ``specular_color`` (the textures :func:`network`
    reads) and, when ``anisotropic``, ``openpbr_roughness`` (R = specular_roughness, G =
    specular_roughness_anisotropy) and ``openpbr_tangent`` (the axis of the larger alpha,
    tangent space, as ``geometry_tangent``); else ``preview_roughness`` (``(ax ay)^(1/4)``) is
    the isotropic ``specular_roughness``.  See :func:`.textures.openpbr_from_alphas` and
    :func:`openpbr_specular` for the mapping, docs/materials.md for what it preserves.
    """
    weight, factor = openpbr_specular(specular_color_factor)
    nodes = [
        _base_color_image(files["base_color"]),
        _vector_map("normal_map", files["normal"]),
        _specular_color_image(files["specular_color"], factor),
    ]
    surface = {
        "base_weight": ("float", 1.0),
        "base_color": ("color3", Conn("base_color_image", "outcolor")),
        "base_metalness": ("float", 0.0),
        "specular_weight": ("float", weight),
        "specular_color": ("color3", Conn("specular_color_image", "out")),
        "specular_ior": ("float", 1.5),
        "geometry_normal": ("vector3", Conn("normal_map", "out")),
    }
    if anisotropic:
        nodes += [_raw_image("specular_roughness_image", files["openpbr_roughness"]),
                  _channels("specular_roughness_channels", "specular_roughness_image"),
                  _vector_map("tangent_map", files["openpbr_tangent"])]
        surface["specular_roughness"] = ("float", Conn("specular_roughness_channels", "outx"))
        surface["specular_roughness_anisotropy"] = ("float", Conn("specular_roughness_channels", "outy"))
        surface["geometry_tangent"] = ("vector3", Conn("tangent_map", "out"))
    else:
        nodes.append(_raw_image("specular_roughness_image", files["preview_roughness"], "float"))
        surface["specular_roughness"] = ("float", Conn("specular_roughness_image", "out"))
    if masked:
        surface["geometry_opacity"] = ("float", Conn("base_color_image", "outa"))
    nodes.append(Node("open_pbr_surface", "open_pbr_surface", OPENPBR_NODEDEF, "surfaceshader", surface,
                      outputs={"out": "surfaceshader"}))
    return nodes


def _value_string(mtype: str, value) -> str:
    if isinstance(value, (list, tuple)):
        return ", ".join(format(float(v), ".9g") for v in value)
    if mtype == "float":
        return format(float(value), ".9g")
    if mtype == "integer":
        return str(int(value))
    return str(value)


def document_xml(nodes: list[Node], material_name: str) -> str:
    """The MaterialX XML document (version 1.39) of ``nodes`` plus a ``surfacematerial`` named
    ``material_name`` bound to the last node.  Written with the standard library, so writing
    needs no MaterialX installation (validation does: :func:`validate_mtlx`)."""
    root = ET.Element("materialx", {"version": MTLX_VERSION, "colorspace": "lin_rec709"})
    by_name = {n.name: n for n in nodes}
    for n in nodes:
        el = ET.SubElement(root, n.category, {"name": n.name, "type": n.type, "nodedef": n.nodedef})
        for iname, (mtype, value) in n.inputs.items():
            attrs = {"name": iname, "type": mtype}
            if isinstance(value, Conn):
                attrs["nodename"] = value.node
                if by_name[value.node].type == "multioutput":
                    attrs["output"] = value.output
            else:
                attrs["value"] = _value_string(mtype, value)
            if iname in n.colorspace:
                attrs["colorspace"] = n.colorspace[iname]
            ET.SubElement(el, "input", attrs)
    mat = ET.SubElement(root, "surfacematerial", {"name": material_name, "type": "material",
                                                   "nodedef": "ND_surfacematerial"})
    ET.SubElement(mat, "input", {"name": "surfaceshader", "type": "surfaceshader", "nodename": nodes[-1].name})
    ET.indent(root, "  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def load_standard_libraries():
    """MaterialX's standard data libraries (stdlib, pbrlib, bxdf incl. gltf_pbr) as a Document."""
    import MaterialX as mx  # usd-core's MaterialX bindings, only when a document is validated

    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    return lib


def validate_mtlx(path) -> tuple[bool, str]:
    """``(ok, message)`` of MaterialX's ``Document.validate`` on the file at ``path``, with the
    standard libraries imported so that every node resolves to its nodedef."""
    import MaterialX as mx  # as in load_standard_libraries

    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(path))
    doc.importLibrary(load_standard_libraries())
    ok, msg = doc.validate()
    unresolved = [n.getName() for n in doc.getNodes() if n.getNodeDef() is None]
    if unresolved:
        ok = False
        msg += f"nodes without a nodedef: {', '.join(unresolved)}\n"
    return bool(ok), msg


def write_mtlx(nodes: list[Node], material_name: str, path) -> None:
    """Write the standalone ``.mtlx`` document of the network to ``path``."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(document_xml(nodes, material_name))
