"""The sample quad shared by the glTF and USD writers.

The sample is the rectangle ``[-W/2, W/2] x [-H/2, H/2]`` of the plane z = 0 in the
device frame (millimetres, +z up, texture row 0 at +y, column 0 at -x; docs/design.md
section 2).  glTF and USD files are written in metres with +Y up, by the rotation

    (X, Y, Z)_gltf = (x, z, -y)_device / 1000        (-90 degrees about x, det +1)

so the sample lies in the XZ plane facing +Y, device +x is +X and device +y (the top
of every texture) is -Z.  Tangent-frame vectors map alike: NORMAL = +Y (device +z),
TANGENT = +X (device +x, w = +1), bitangent = cross(NORMAL, TANGENT) * w = -Z (device
+y).  The tangent-space vectors in the textures are therefore the device-frame
components of the maps, unchanged.

Texture coordinates: glTF uv (0, 0) is the image's top-left (texel row 0, column 0)
at device (-W/2, +H/2); u runs along +x, v along -y.  USD st has (0, 0) at the
bottom-left: ``st = (u, 1 - v)``.
"""

from __future__ import annotations

import numpy as np

DEVICE_TO_GLTF = np.array([[1.0, 0.0, 0.0],
                           [0.0, 0.0, 1.0],
                           [0.0, -1.0, 0.0]])  # rows: glTF X, Y, Z in device coordinates
MM_PER_M = 1000.0


def sample_quad(sample_size_mm) -> dict:
    """Four-vertex quad of the sample in glTF/USD coordinates (metres, +Y up).

    Returns float32 arrays ``positions_m`` (4, 3), ``normals`` (4, 3), ``tangents`` (4, 4)
    (xyz + w = +1), ``uv`` (4, 2) in glTF's top-left convention, ``st`` (4, 2) in USD's
    bottom-left convention, and uint16 ``indices`` (6,): two counter-clockwise triangles
    seen from +Y (front faces), and ``face`` (4,): the same quad as one CCW polygon.

    >>> q = sample_quad([200.0, 100.0])
    >>> q["positions_m"][0].tolist(), q["uv"][0].tolist()
    ([-0.10000000149011612, 0.0, -0.05000000074505806], [0.0, 0.0])
    """
    w, h = (float(v) / MM_PER_M for v in np.asarray(sample_size_mm, np.float64).ravel()[:2])
    # corners A, B, C, D at uv (0,0), (1,0), (1,1), (0,1): device (-x,+y), (+x,+y), (+x,-y), (-x,-y)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)
    device = np.stack([(uv[:, 0] - 0.5) * w, (0.5 - uv[:, 1]) * h, np.zeros(4)], -1)
    positions = device @ DEVICE_TO_GLTF.T
    normal = DEVICE_TO_GLTF @ np.array([0.0, 0.0, 1.0])
    tangent = DEVICE_TO_GLTF @ np.array([1.0, 0.0, 0.0])
    return {
        "positions_m": positions.astype(np.float32),
        "normals": np.tile(normal, (4, 1)).astype(np.float32),
        "tangents": np.tile(np.append(tangent, 1.0), (4, 1)).astype(np.float32),
        "uv": uv.astype(np.float32),
        "st": np.stack([uv[:, 0], 1.0 - uv[:, 1]], -1).astype(np.float32),
        "indices": np.array([0, 3, 2, 0, 2, 1], np.uint16),
        "face": np.array([0, 3, 2, 1], np.int32),
    }
