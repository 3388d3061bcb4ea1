"""The MaterialX network of the material: glTF PBR (``gltf_pbr``) reading the glTF textures.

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
OpenPBR takes the direction from the geometric tangent only.  With gltf_pbr, USD and
glTF carry the same numbers.

The network is described once (:func:`network`) and emitted both as UsdShade
``Shader`` prims (:mod:`.usd`, render context ``mtlx``) and as a standalone ``.mtlx``
document (:func:`write_mtlx`), validated by MaterialX's own ``Document.validate``.

Texture coordinates: MaterialX (like USD) puts (0, 0) at an image's bottom-left; the
USD mesh's ``st`` primvar is already flipped (``t = 1 - v``), and a standalone use of
the ``.mtlx`` expects the same convention of its geometry's UV0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

MTLX_VERSION = "1.39"
SURFACE_NODEDEF = "ND_gltf_pbr_surfaceshader"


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


def network(files: dict, specular_color_factor, masked: bool, anisotropic: bool = True) -> list[Node]:
    """Nodes of the MaterialX network, upstream first; the last is the gltf_pbr surface shader.

    ``files`` maps ``base_color``, ``metallic_roughness``, ``normal``, ``anisotropy``,
    ``specular_color`` to texture file paths (as written into the document).  Without
    ``anisotropic`` (strength 0 everywhere) the anisotropy image is left out and
    ``anisotropy_strength`` keeps its default 0.
    """
    clamp = {"uaddressmode": ("string", "clamp"), "vaddressmode": ("string", "clamp")}
    f = [float(v) for v in specular_color_factor]
    nodes = [
        Node("base_color_image", "gltf_colorimage", "ND_gltf_colorimage", "multioutput",
             {"file": ("filename", files["base_color"])}, {"file": "srgb_texture"},
             {"outcolor": "color3", "outa": "float"}),
        Node("metallic_roughness_image", "gltf_image", "ND_gltf_image_vector3_vector3_1_0", "vector3",
             {"file": ("filename", files["metallic_roughness"]), **clamp}, outputs={"out": "vector3"}),
        Node("metallic_roughness_channels", "separate3", "ND_separate3_vector3", "multioutput",
             {"in": ("vector3", Conn("metallic_roughness_image", "out"))},
             outputs={"outx": "float", "outy": "float", "outz": "float"}),
        Node("normal_map", "gltf_normalmap", "ND_gltf_normalmap_vector3_1_0", "vector3",
             {"file": ("filename", files["normal"]), **clamp}, outputs={"out": "vector3"}),
        Node("specular_color_image", "gltf_image", "ND_gltf_image_color3_color3_1_0", "color3",
             {"file": ("filename", files["specular_color"]), "factor": ("color3", f), **clamp},
             {"file": "srgb_texture"}, {"out": "color3"}),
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
    import xml.etree.ElementTree as ET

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
    import MaterialX as mx

    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    return lib


def validate_mtlx(path) -> tuple[bool, str]:
    """``(ok, message)`` of MaterialX's ``Document.validate`` on the file at ``path``, with the
    standard libraries imported so that every node resolves to its nodedef."""
    import MaterialX as mx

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
