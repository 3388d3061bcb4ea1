"""glTF 2.0 writer: the sample as a textured quad with an anisotropic material.

``write_gltf(svbrdf, "material.gltf")`` writes ``material.gltf`` + ``material.bin`` +
five PNG textures beside it (``material_baseColor.png``, ...); ``write_gltf(svbrdf,
"material.glb")`` writes one self-contained GLB.  The JSON and binary chunks are
built here with the standard library (no runtime dependency).

Content (glTF 2.0 core + two ratified/complete Khronos extensions):

- one node, one mesh: a quad of the sample's physical size in metres, +Y up
  (:mod:`.geometry`), with POSITION, NORMAL, TANGENT (explicit, w = +1) and TEXCOORD_0;
- one material: ``pbrMetallicRoughness`` with metallicFactor 0, baseColorTexture =
  rho_d (8-bit sRGB; alpha = mask with ``alphaMode`` MASK where texels are invalid),
  metallicRoughnessTexture (16-bit linear, roughness r in G); ``normalTexture``
  (16-bit linear, +Y up, tangent space); ``KHR_materials_anisotropy``
  (anisotropyStrength 1, anisotropyTexture: RG direction, B strength, 16-bit linear);
  ``KHR_materials_specular`` (specularColorFactor = per-channel max of rho_s,
  specularColorTexture = rho_s / factor, 8-bit sRGB).

Both extensions are listed in ``extensionsUsed`` only (not required): a viewer
without them still shows the diffuse colour, normal map and the smaller roughness.
A material whose strength is 0 in every valid texel (isotropic to 16-bit precision) is
written without ``KHR_materials_anisotropy`` (``anisotropy="auto"``): viewers evaluate
that extension's lobe in the mesh's tangent plane, so with it the highlight ignores the
normal map.  ``anisotropy="never"`` drops it for any material (isotropic roughness
``(ax ay)^(1/4)``), for normal-map-dominated, weakly anisotropic samples.
See :mod:`.textures` for the parameter mapping and docs/materials.md for what the
glTF model preserves of the GGX of docs/design.md section 3.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from .._version import __version__
from ..io.images import write_png_codes
from ..safety import check_output
from ._atomic import check_suffix, staged
from .geometry import sample_quad
from .textures import MaterialTextures, encode_textures

SUFFIXES = (".gltf", ".glb")

# glTF enums
FLOAT, UNSIGNED_SHORT = 5126, 5123
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
LINEAR, LINEAR_MIPMAP_LINEAR, CLAMP_TO_EDGE = 9729, 9987, 33071
TRIANGLES = 4
GLB_MAGIC, GLB_JSON, GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942

# texture slots: (key, file-name part, writer)
TEXTURE_SLOTS = (
    ("base_color", "baseColor", "srgb8"),
    ("metallic_roughness", "metallicRoughness", "linear16"),
    ("normal", "normal", "linear16"),
    ("anisotropy", "anisotropy", "linear16"),
    ("specular_color", "specularColor", "srgb8"),
)


def texture_slots(tex: MaterialTextures) -> tuple:
    """The texture slots a material uses: all of ``TEXTURE_SLOTS``, less the anisotropy texture
    of an isotropic material."""
    return tuple(s for s in TEXTURE_SLOTS if s[0] != "anisotropy" or tex.anisotropic)


def write_texture_png(path: Path, image: np.ndarray, kind: str) -> Path:
    """Write an integer texture image exactly: ``linear16`` (uint16, Raw) or ``srgb8`` (uint8, sRGB-tagged)."""
    if kind not in ("linear16", "srgb8"):
        raise ValueError(f"unknown texture kind {kind!r}")
    return write_png_codes(path, image.astype(np.uint16 if kind == "linear16" else np.uint8, copy=False),
                           srgb=kind == "srgb8")


def _pad4(b: bytes, fill: bytes = b"\0") -> bytes:
    return b + fill * (-len(b) % 4)


class _Buffer:
    """Accumulates bufferViews (4-byte aligned) of one glTF buffer."""

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []

    def add(self, blob: bytes, target: int | None = None) -> int:
        self.data += b"\0" * (-len(self.data) % 4)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(blob)}
        if target is not None:
            view["target"] = target
        self.data += blob
        self.views.append(view)
        return len(self.views) - 1


def build_document(tex: MaterialTextures, sample_size_mm, name: str, images: list[dict],
                   buf: _Buffer, extras: dict | None = None) -> dict:
    """The glTF JSON document; geometry is appended to ``buf``; ``images`` are the image entries
    in the order of :func:`texture_slots`."""
    q = sample_quad(sample_size_mm)
    accessors = []

    def accessor(array: np.ndarray, type_: str, component: int, target: int, minmax: bool = False) -> int:
        view = buf.add(np.ascontiguousarray(array).tobytes(), target)
        acc = {"bufferView": view, "componentType": component, "count": int(array.shape[0]), "type": type_}
        if minmax:
            acc["min"] = [float(v) for v in array.min(axis=0)]
            acc["max"] = [float(v) for v in array.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    attributes = {
        "POSITION": accessor(q["positions_m"], "VEC3", FLOAT, ARRAY_BUFFER, minmax=True),
        "NORMAL": accessor(q["normals"], "VEC3", FLOAT, ARRAY_BUFFER),
        "TANGENT": accessor(q["tangents"], "VEC4", FLOAT, ARRAY_BUFFER),
        "TEXCOORD_0": accessor(q["uv"], "VEC2", FLOAT, ARRAY_BUFFER),
    }
    indices = accessor(q["indices"], "SCALAR", UNSIGNED_SHORT, ELEMENT_ARRAY_BUFFER)
    indices_acc = accessors[indices]
    indices_acc["min"], indices_acc["max"] = [int(q["indices"].min())], [int(q["indices"].max())]

    keys = [key for key, _, _ in texture_slots(tex)]
    slot = {key: i for i, key in enumerate(keys)}
    extensions = {}
    if tex.anisotropic:
        extensions["KHR_materials_anisotropy"] = {
            "anisotropyStrength": 1.0,
            "anisotropyRotation": 0.0,
            "anisotropyTexture": {"index": slot["anisotropy"]},
        }
    extensions["KHR_materials_specular"] = {
        "specularFactor": 1.0,
        "specularColorFactor": [float(v) for v in tex.specular_color_factor],
        "specularColorTexture": {"index": slot["specular_color"]},
    }
    material = {
        "name": name,
        "pbrMetallicRoughness": {
            "baseColorTexture": {"index": slot["base_color"]},
            "metallicFactor": 0.0,
            "roughnessFactor": 1.0,
            "metallicRoughnessTexture": {"index": slot["metallic_roughness"]},
        },
        "normalTexture": {"index": slot["normal"], "scale": 1.0},
        "extensions": extensions,
    }
    if tex.masked:
        material["alphaMode"] = "MASK"
        material["alphaCutoff"] = 0.5
    if extras:
        material["extras"] = extras

    doc = {
        "asset": {"version": "2.0", "generator": f"svbrdf-tool {__version__}"},
        "extensionsUsed": sorted(extensions),
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0}],
        "meshes": [{"name": f"{name}_quad", "primitives": [
            {"attributes": attributes, "indices": indices, "material": 0, "mode": TRIANGLES}]}],
        "materials": [material],
        "textures": [{"sampler": 0, "source": i, "name": part} for i, (_, part, _) in enumerate(texture_slots(tex))],
        "samplers": [{"magFilter": LINEAR, "minFilter": LINEAR_MIPMAP_LINEAR,
                      "wrapS": CLAMP_TO_EDGE, "wrapT": CLAMP_TO_EDGE}],
        "images": images,
        "accessors": accessors,
        "bufferViews": buf.views,
        "buffers": [],  # filled by the caller once the buffer is complete
    }
    return doc


def _extras(svbrdf, tex: MaterialTextures) -> dict:
    return {"svbrdf_tool": {
        "version": __version__,
        "sample_size_mm": [float(v) for v in np.asarray(svbrdf.sample_size_mm).ravel()[:2]],
        "model": "anisotropic GGX (docs/design.md section 3): rho_d/pi + rho_s D F G / (4 n.wi n.wo), F0 = 0.04",
        "mapping": "roughness = sqrt(a_min); anisotropy strength = sqrt((a_max - a_min)/(1 - a_min)); "
                   "direction = axis of a_max; specularColor = rho_s (glTF F0 = 0.04 * specularColor)",
        **tex.stats,
    }}


def write_gltf(svbrdf, path: str | os.PathLike, *, name: str | None = None, source=None,
               anisotropy: str = "auto") -> Path:
    """Write ``svbrdf`` as glTF 2.0: ``path`` ending in ``.gltf`` (JSON + .bin + PNGs) or ``.glb``.

    Parameters
    ----------
    svbrdf : SVBRDF  the maps (docs/design.md section 4); validated (:func:`.textures.checked_maps`).
    path : output file; its folder is created if missing; existing files are replaced.  Never one
        that is, contains or lies inside the maps folder ``svbrdf`` was read from (``svbrdf.sources``).
    name : material / node name (default: the file's stem).
    source : the maps folder, named in error messages.
    anisotropy : "auto" (default), "always" or "never": whether the anisotropy is carried
        (:func:`.textures.encode_textures`; "auto" drops it only for isotropic maps).

    Returns the path of the main file.  Written atomically: on failure nothing is left in
    place.  Raises :class:`~svbrdf_tool.errors.InputError` for invalid maps and
    :class:`~svbrdf_tool.errors.OutputError` for a bad or unwritable ``path``.
    """
    check_output(path, getattr(svbrdf, "sources", ()))  # never over the maps folder it was read from (svbrdf_tool.safety)
    path = check_suffix(path, SUFFIXES)
    glb = path.suffix.lower() == ".glb"
    tex = encode_textures(svbrdf, source, anisotropy)
    with staged(path, SUFFIXES) as st:
        name = name or path.stem
        buf = _Buffer()
        images = []
        for key, part, kind in texture_slots(tex):
            fname = f"{path.stem}_{part}.png"
            if glb:
                tmp = write_texture_png(st.dir / f"_img_{part}.png", getattr(tex, key), kind)
                images.append({"name": part, "mimeType": "image/png", "bufferView": buf.add(tmp.read_bytes())})
            else:
                write_texture_png(st.path(fname), getattr(tex, key), kind)
                images.append({"name": part, "uri": fname, "mimeType": "image/png"})
        doc = build_document(tex, svbrdf.sample_size_mm, name, images, buf, _extras(svbrdf, tex))
        data = bytes(buf.data)
        if glb:
            doc["buffers"] = [{"byteLength": len(data)}]
            st.path(path.name).write_bytes(glb_bytes(doc, data))
        else:
            bin_name = f"{path.stem}.bin"
            doc["buffers"] = [{"uri": bin_name, "byteLength": len(data)}]
            st.path(bin_name).write_bytes(data)
            st.path(path.name).write_text(json.dumps(doc, indent=1) + "\n")
    return path


def glb_bytes(doc: dict, data: bytes) -> bytes:
    """A GLB container: 12-byte header, JSON chunk (space-padded), BIN chunk (zero-padded)."""
    js = _pad4(json.dumps(doc, separators=(",", ":")).encode("utf-8"), b" ")
    bn = _pad4(data)
    total = 12 + 8 + len(js) + 8 + len(bn)
    return (struct.pack("<III", GLB_MAGIC, 2, total) + struct.pack("<II", len(js), GLB_JSON) + js
            + struct.pack("<II", len(bn), GLB_BIN) + bn)


def read_glb(path: str | os.PathLike) -> tuple[dict, bytes]:
    """``(json document, BIN chunk)`` of a GLB file (for tests and tools)."""
    b = Path(path).read_bytes()
    magic, version, total = struct.unpack_from("<III", b, 0)
    if magic != GLB_MAGIC or version != 2 or total != len(b):
        raise ValueError(f"{path}: not a GLB 2.0 file")
    jl, jt = struct.unpack_from("<II", b, 12)
    doc = json.loads(b[20:20 + jl])
    rest = 20 + jl
    data = b""
    if rest < len(b):
        bl, bt = struct.unpack_from("<II", b, rest)
        data = b[rest + 8:rest + 8 + bl]
    return doc, data
