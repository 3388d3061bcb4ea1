"""Output writers: glTF 2.0 and USD materials of an SVBRDF (docs/design.md section 4).

- :func:`write_gltf` -- ``.gltf`` (+ ``.bin`` + PNG textures) or ``.glb``;
- :func:`write_usd` -- ``.usda`` (+ PNG textures + an equivalent ``.mtlx``) or ``.usdz``;
- :func:`write_material` -- either, chosen by the file extension (``MATERIAL_WRITERS``).

Conventions (frames, texture encodings, what each format preserves of the GGX model)
are in :mod:`.geometry`, :mod:`.textures` and docs/materials.md.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import OutputError
from .gltf import write_gltf


def write_usd(svbrdf, path, **kwargs):
    """Write ``svbrdf`` as USD (``.usda`` or ``.usdz``); see :func:`svbrdf_tool.outputs.usd.write_usd`."""
    from .usd import write_usd as _write_usd  # pxr is imported only when USD is written

    return _write_usd(svbrdf, path, **kwargs)


MATERIAL_WRITERS = {
    ".gltf": write_gltf,
    ".glb": write_gltf,
    ".usda": write_usd,
    ".usdz": write_usd,
}


def write_material(svbrdf, path: str | os.PathLike, **kwargs) -> Path:
    """Write ``svbrdf`` in the format named by ``path``'s extension (one of ``MATERIAL_WRITERS``)."""
    suffix = Path(path).suffix.lower()
    if suffix not in MATERIAL_WRITERS:
        raise OutputError(f"unknown material format '{suffix}'; valid: {', '.join(MATERIAL_WRITERS)}", path)
    return MATERIAL_WRITERS[suffix](svbrdf, path, **kwargs)


__all__ = ["write_gltf", "write_usd", "write_material", "MATERIAL_WRITERS"]
