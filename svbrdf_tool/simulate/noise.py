"""Procedural noise in physical coordinates (mm), for the built-in materials.

Every function here is a deterministic function of the *position* in mm and of
an integer key, never of the texture resolution or of an extent: the value at
an integer lattice node is a hash (splitmix64) of the node's coordinates and the
key, so a material generated at 64 x 64 and at 1024 x 1024 is the same surface
sampled at different texel centres, and no lattice is stored.

- :func:`noise_key`: the key of noise layer ``layer`` of material ``name`` at ``seed``;
- :class:`ValueNoise`: lattice value noise with a quintic fade, anisotropic
  cells allowed, values in [-1, 1];
- :func:`fbm`: a sum of octaves of it (fractal Brownian motion), about [-1, 1];
- :class:`Worley`: cellular (jittered grid) noise, distances to the nearest
  and second-nearest feature point, mm.
"""

from __future__ import annotations

import zlib

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_PX = np.uint64(0xD6E8FEB86659FD93)
_PY = np.uint64(0xA0761D6478BD642F)


def _mix(z):
    """splitmix64 finaliser of a uint64 array (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        z = z + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def noise_key(seed: int, name: str, layer: int = 0) -> int:
    """A 64-bit key for noise layer ``layer`` of material ``name`` at ``seed`` (independent per triple)."""
    z = np.uint64(int(seed) & 0xFFFFFFFFFFFFFFFF)
    z = _mix(z ^ np.uint64(zlib.crc32(name.encode())))
    return int(_mix(z ^ np.uint64(int(layer) & 0xFFFFFFFF)))


def sub_key(key: int, index: int) -> int:
    """A derived key (octave ``index`` of an fbm, say)."""
    return int(_mix(np.uint64(key) ^ _mix(np.uint64(int(index) + 1))))


def hash_uniform(key: int, i, j, out_dim: int = 0):
    """Uniform [0, 1) values at integer lattice nodes ``(i, j)`` (int arrays), float32.

    ``out_dim`` selects an independent stream at the same nodes (e.g. the x and y jitter).
    """
    with np.errstate(over="ignore"):
        z = (np.asarray(i, np.int64).astype(np.uint64) * _PX) ^ (np.asarray(j, np.int64).astype(np.uint64) * _PY)
        z = _mix(z ^ np.uint64(key) ^ np.uint64(out_dim * 0x632BE59BD9B4E019 & 0xFFFFFFFFFFFFFFFF))
    return ((z >> np.uint64(40)).astype(np.float32)) * np.float32(1.0 / (1 << 24))


class _Nodes:
    """Hashed uniform values at the integer nodes spanned by index arrays ``i``, ``j`` (plus ``extra``).

    When the nodes' bounding box is small against the number of points (cells larger
    than texels) the box is hashed once and looked up; otherwise each node is hashed
    directly.  Both give the very same values.
    """

    def __init__(self, key: int, i, j, dim: int = 0, extra: int = 1):
        self.key, self.dim = key, dim
        self.table = None
        if np.size(i):
            self.i0, self.j0 = int(i.min()), int(j.min())
            ni, nj = int(i.max()) - self.i0 + 1 + extra, int(j.max()) - self.j0 + 1 + extra
            if ni * nj * 4 <= np.size(i):
                ii, jj = np.meshgrid(np.arange(self.i0, self.i0 + ni), np.arange(self.j0, self.j0 + nj))
                self.table = hash_uniform(key, ii, jj, dim)
                self._flat = self.table.ravel()
        self._base = None

    def __call__(self, i, j, di: int = 0, dj: int = 0):
        """Values at nodes ``(i + di, j + dj)``."""
        if self.table is None:
            return hash_uniform(self.key, i + di, j + dj, self.dim)
        if self._base is None or self._base[0] is not i or self._base[1] is not j:
            self._base = (i, j, (j - self.j0) * self.table.shape[1] + (i - self.i0))
        return np.take(self._flat, self._base[2] + (dj * self.table.shape[1] + di))


def fade(f):
    """Quintic smoothstep ``6f^5 - 15f^4 + 10f^3`` (C2 at the lattice nodes)."""
    return f * f * f * (f * (f * 6.0 - 15.0) + 10.0)


def smoothstep(e0, e1, x):
    """Hermite step from 0 at ``e0`` to 1 at ``e1``."""
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


class ValueNoise:
    """Lattice value noise, values in [-1, 1], C2 between nodes.

    Parameters
    ----------
    key : int
        Noise key (:func:`noise_key`).
    cell_mm : float or (float, float)
        Lattice spacing along u and v, mm.
    """

    def __init__(self, key: int, cell_mm):
        cu, cv = (cell_mm, cell_mm) if np.isscalar(cell_mm) else cell_mm
        self.key = int(key)
        self.cell = (float(cu), float(cv))

    def __call__(self, u_mm, v_mm):
        """Noise at points ``(u_mm, v_mm)`` (arrays of one shape), float32."""
        gu = np.asarray(u_mm, np.float64) / self.cell[0]
        gv = np.asarray(v_mm, np.float64) / self.cell[1]
        iu, iv = np.floor(gu), np.floor(gv)
        fu, fv = fade(gu - iu).astype(np.float32), fade(gv - iv).astype(np.float32)
        iu, iv = iu.astype(np.int64), iv.astype(np.int64)
        nodes = _Nodes(self.key, iu, iv)
        h = lambda du, dv: nodes(iu, iv, du, dv) * np.float32(2.0) - np.float32(1.0)
        a = h(0, 0)
        a = a + fu * (h(1, 0) - a)
        b = h(0, 1)
        b = b + fu * (h(1, 1) - b)
        return a + fv * (b - a)


def fbm(key: int, u_mm, v_mm, cell_mm, octaves: int = 4, gain: float = 0.5, lacunarity: float = 2.0):
    """Fractal sum of ``octaves`` value noises, the first of cell ``cell_mm``; normalised to about [-1, 1]."""
    cu, cv = (cell_mm, cell_mm) if np.isscalar(cell_mm) else cell_mm
    total = np.zeros(np.shape(u_mm), np.float32)
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        total += np.float32(amp) * ValueNoise(sub_key(key, o), (cu, cv))(u_mm, v_mm)
        norm += amp
        amp *= gain
        cu /= lacunarity
        cv /= lacunarity
    return total / np.float32(norm)


class Worley:
    """Cellular noise: one jittered feature point per square cell of ``cell_mm``.

    ``__call__`` returns ``(f1, f2)``: distances (mm) from each point to the nearest
    and second-nearest feature point (searched in the 3 x 3 neighbouring cells).
    """

    def __init__(self, key: int, cell_mm: float):
        self.key = int(key)
        self.cell = float(cell_mm)

    def __call__(self, x_mm, y_mm):
        gx = np.asarray(x_mm, np.float64) / self.cell
        gy = np.asarray(y_mm, np.float64) / self.cell
        ix, iy = np.floor(gx), np.floor(gy)
        fx, fy = (gx - ix).astype(np.float32), (gy - iy).astype(np.float32)
        ix, iy = ix.astype(np.int64), iy.astype(np.int64)
        f1 = np.full(np.shape(gx), np.inf, np.float32)
        f2 = np.full(np.shape(gx), np.inf, np.float32)
        nx, ny = _Nodes(self.key, ix - 1, iy - 1, 0, extra=2), _Nodes(self.key, ix - 1, iy - 1, 1, extra=2)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                jx = nx(ix, iy, dx, dy)
                jy = ny(ix, iy, dx, dy)
                d = np.hypot(dx + jx - fx, dy + jy - fy)
                f2 = np.where(d < f1, f1, np.minimum(f2, d))
                f1 = np.minimum(f1, d)
        return f1 * np.float32(self.cell), f2 * np.float32(self.cell)
