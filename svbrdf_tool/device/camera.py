"""OpenCV pinhole camera with Brown-Conrady distortion (docs/design.md section 2).

``x_cam = R x_world + t`` (mm); the pixel is ``K [x/z, y/z, 1]`` after distortion
``(k1, k2, p1, p2, k3)``.  Pixel centres sit at integer coordinates, ``(0, 0)``
being the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Camera:
    """Calibrated camera of a lightstage.

    Attributes
    ----------
    width, height : int
        Image size in pixels.
    K : (3, 3) float64
        Intrinsic matrix (pixels).
    dist : (5,) float64
        Brown-Conrady coefficients ``k1, k2, p1, p2, k3``.
    R : (3, 3) float64
        World-to-camera rotation.
    t : (3,) float64
        World-to-camera translation, mm.
    """

    width: int
    height: int
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    @property
    def centre_mm(self) -> np.ndarray:
        """Camera centre in world coordinates (mm), ``-R^T t``."""
        return -self.R.T @ self.t

    def project(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels.

        Parameters
        ----------
        points_mm : (..., 3)
            World points in mm.

        Returns
        -------
        pixels : (..., 2) float64
            ``(u, v)``: column and row, pixel centres at integers.
        depth_mm : (...,) float64
            ``z`` in the camera frame; points with ``depth_mm <= 0`` are behind
            the camera and their pixels are meaningless.
        """
        p = np.asarray(points_mm, dtype=np.float64)
        xc = p @ self.R.T + self.t
        z = xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = xc[..., 0] / z
            y = xc[..., 1] / z
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        K = self.K
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        return np.stack([u, v], axis=-1), z

    def unproject_rays(self, pixels: np.ndarray, iterations: int = 8) -> np.ndarray:
        """Unit ray directions (world frame) through pixel centres ``(u, v)``.

        Distortion is inverted by fixed-point iteration (exact for zero
        distortion, converged to < 1e-6 px for the usual few-percent lenses).
        """
        pix = np.asarray(pixels, dtype=np.float64)
        K = self.K
        yd = (pix[..., 1] - K[1, 2]) / K[1, 1]
        xd = (pix[..., 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        x, y = xd.copy(), yd.copy()
        k1, k2, p1, p2, k3 = self.dist
        if np.any(self.dist != 0):
            for _ in range(iterations):
                r2 = x * x + y * y
                radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
                dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
                dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
                x = (xd - dx) / radial
                y = (yd - dy) / radial
        d_cam = np.stack([x, y, np.ones_like(x)], axis=-1)
        d = d_cam @ self.R  # R^T d_cam, row vectors
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def to_json(self) -> dict:
        return {
            "width": int(self.width),
            "height": int(self.height),
            "K": np.asarray(self.K, float).tolist(),
            "distortion": np.asarray(self.dist, float).tolist(),
            "R": np.asarray(self.R, float).tolist(),
            "t": np.asarray(self.t, float).tolist(),
        }


def look_at_camera(centre_mm, target_mm, up_world, width: int, height: int, focal_px: float) -> Camera:
    """A distortion-free camera at ``centre_mm`` looking at ``target_mm``.

    Image rows run downwards, so the camera's -y axis is the projection of
    ``up_world``; the principal point is the image centre.
    """
    c = np.asarray(centre_mm, float)
    z = np.asarray(target_mm, float) - c
    z /= np.linalg.norm(z)
    up = np.asarray(up_world, float)
    up = up - (up @ z) * z
    up /= np.linalg.norm(up)
    y = -up
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    t = -R @ c
    K = np.array([[focal_px, 0, (width - 1) / 2], [0, focal_px, (height - 1) / 2], [0, 0, 1.0]])
    return Camera(width=width, height=height, K=K, R=R, t=t, dist=np.zeros(5))
