"""Rectification of camera images onto the texel grid (docs/design.md section 2).

Texel ``(i, j)`` of an ``R x R`` grid has its centre on the sample plane z = 0
(``Device.texel_positions_mm``, row-major: row 0 at +y, column 0 at -x).  Each
centre is projected with the device camera (OpenCV model, distortion included),
giving ``(u, v)`` = (column, row) with pixel centres at integers, and the image
is sampled bilinearly there::

    I(u, v) = sum over the 4 neighbours (u0 + a, v0 + b), a, b in {0, 1}, of
              (1 - |u - u0 - a|) (1 - |v - v0 - b|) I[v0 + b, u0 + a],   u0 = floor(u), v0 = floor(v)

A texel is *seen* when it lies in front of the camera (depth > 0) and its
projection is inside the image with a 1-pixel border (1 <= u <= W - 2,
1 <= v <= H - 2).  The sampling weights are computed once per grid and reused
for every pattern.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..device import Device
from ..errors import InputError

#: Largest texture resolution accepted (R x R texels).
MAX_RESOLUTION = 8192
#: Pixels between a seen texel's projection and the image edge.
BORDER_PX = 1


@dataclass(frozen=True, eq=False)
class TexelSampler:
    """Bilinear sampling of camera images at the projected texel centres of an R x R grid.

    Attributes
    ----------
    resolution : int
        R.
    positions_mm : (T, 3) float64
        Texel centres, world frame, mm (row-major); T = R*R, or (r1 - r0) * R for the rows
        ``(r0, r1)`` of :func:`texel_sampler`.
    pixels : (T, 2) float64
        Projected ``(u, v)`` of each centre (meaningless where not ``seen``).
    seen : (T,) bool
        In front of the camera and inside the image with a 1-pixel border.
    index : (S, 4) int32
        Flat pixel indices (``v * W + u``) of the 4 neighbours of each seen texel.
    weights : (S, 4) float32
        Their bilinear weights (sum 1).
    image_shape : (H, W)
    """

    resolution: int
    positions_mm: np.ndarray
    pixels: np.ndarray
    seen: np.ndarray
    index: np.ndarray
    weights: np.ndarray
    image_shape: tuple

    @property
    def n_seen(self) -> int:
        return int(self.index.shape[0])

    @property
    def nbytes(self) -> int:
        """Memory of the tables."""
        return sum(a.nbytes for a in (self.positions_mm, self.pixels, self.seen, self.index, self.weights))

    def sample(self, image: np.ndarray) -> np.ndarray:
        """Bilinear samples (S, C) float32 of ``image`` (H, W, C) at the seen texels."""
        h, w = self.image_shape
        img = np.asarray(image, np.float32).reshape(h * w, -1)
        out = np.empty((self.n_seen, img.shape[1]), np.float32)
        for c in range(img.shape[1]):  # one contiguous plane per channel: faster gathers
            plane = np.ascontiguousarray(img[:, c])
            acc = plane[self.index[:, 0]] * self.weights[:, 0]
            for k in range(1, 4):
                acc += plane[self.index[:, k]] * self.weights[:, k]
            out[:, c] = acc
        return out

    def touches(self, flags: np.ndarray) -> np.ndarray:
        """(S,) bool: seen texels whose bilinear footprint includes a flagged pixel of ``flags`` (H, W)."""
        f = np.asarray(flags, bool).ravel()
        # a neighbour with zero weight does not contribute, so it does not taint the texel
        return np.any(f[self.index] & (self.weights > 0), axis=1)

    def footprint(self) -> np.ndarray:
        """(H, W) bool: camera pixels that some seen texel samples with a non-zero weight."""
        h, w = self.image_shape
        fp = np.zeros(h * w, bool)
        fp[self.index[self.weights > 0]] = True
        return fp.reshape(h, w)


def sample_footprint(device: Device) -> np.ndarray:
    """(H, W) bool: camera pixels whose ray (through the pixel centre) meets the sample region on z = 0.

    Independent of the texture resolution; used to count saturated pixels of the
    sample and to tell a blown-out bracket from a partly saturated one.
    """
    cam = device.camera
    h, w = int(cam.height), int(cam.width)
    W, H = (float(v) for v in device.sample_size_mm)
    c = cam.centre_mm
    out = np.zeros((h, w), bool)
    u = np.arange(w, dtype=np.float64)
    step = max(1, (1 << 17) // max(w, 1))  # rows per block: ~131k rays (a few MB per temporary)
    for r0 in range(0, h, step):
        v = np.arange(r0, min(r0 + step, h), dtype=np.float64)
        uu, vv = np.meshgrid(u, v)
        d = cam.unproject_rays(np.stack([uu, vv], -1))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -c[2] / d[..., 2]
            x = c[0] + t * d[..., 0]
            y = c[1] + t * d[..., 1]
            out[r0:r0 + v.size] = (t > 0) & (np.abs(x) <= W / 2) & (np.abs(y) <= H / 2)
    return out


def check_resolution(resolution) -> int:
    """``resolution`` as an int, or :class:`InputError` unless it is an integer in 1..MAX_RESOLUTION."""
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not 1 <= resolution <= MAX_RESOLUTION:
        raise InputError(f"texture resolution must be an integer in 1..{MAX_RESOLUTION}, got {resolution!r}")
    return int(resolution)


def texel_sampler(device: Device, resolution: int, rows: tuple[int, int] | None = None) -> TexelSampler:
    """Project the texel centres of an R x R grid into the device camera and precompute bilinear weights.

    ``rows=(r0, r1)``: only the grid rows ``r0 <= i < r1`` (what ingest does block by block: the
    same values as the whole grid's sampler gives those texels).
    """
    resolution = check_resolution(resolution)
    cam = device.camera
    h, w = int(cam.height), int(cam.width)
    pos = device.texel_positions_mm(resolution, rows)
    pix, depth = cam.project(pos)
    u, v = pix[:, 0], pix[:, 1]
    with np.errstate(invalid="ignore"):
        seen = (
            (depth > 0)
            & np.isfinite(u) & np.isfinite(v)
            & (u >= BORDER_PX) & (u <= w - 1 - BORDER_PX)
            & (v >= BORDER_PX) & (v <= h - 1 - BORDER_PX)
        )
    us, vs = u[seen], v[seen]
    u0 = np.floor(us).astype(np.int64)
    v0 = np.floor(vs).astype(np.int64)
    # u == W - 1 - border exactly would put u0 + 1 on the border column: still inside the image
    fu = (us - u0).astype(np.float32)
    fv = (vs - v0).astype(np.float32)
    u1 = np.minimum(u0 + 1, w - 1)
    v1 = np.minimum(v0 + 1, h - 1)
    # int32 is enough: frames are limited to 2^28 values (io.images.MAX_PIXELS), and it halves the memory
    index = np.stack([v0 * w + u0, v0 * w + u1, v1 * w + u0, v1 * w + u1], axis=1).astype(np.int32)
    weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=1).astype(np.float32)
    return TexelSampler(
        resolution=resolution,
        positions_mm=pos,
        pixels=pix,
        seen=seen,
        index=index,
        weights=weights,
        image_shape=(h, w),
    )
