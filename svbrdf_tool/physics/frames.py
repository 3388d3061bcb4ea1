"""Shading frames: the orthonormal ``(t, b, n)`` of a normal and a tangent, ``b = n x t`` (docs/design.md section 3).

A tangent map, a fitted frame after many rotations or a random draw gives a
tangent that is not quite orthogonal to the normal; every such tangent is made
orthogonal here, by one Gram-Schmidt step (:func:`orthogonal_tangent`), and the
frames are built from it (:func:`shading_frame` as three vectors, numpy or torch;
:func:`frame_matrix` as the (N, 3, 3) matrices the fit works with, columns
``t, b, n``, whose transpose takes world vectors to local coordinates).

Example: a tangent leaning towards the normal is straightened.

>>> import numpy as np
>>> t, b, n = shading_frame(np.array([[0.0, 0.0, 2.0]]), np.array([[1.0, 0.0, 1.0]]))
>>> t.tolist(), b.tolist(), n.tolist()
([[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0]])
"""

from __future__ import annotations

import numpy as np

from ._xp import namespace

EPS = 1e-12
"""Floor of a vector's length before it is divided by it (a zero vector stays zero)."""
PARALLEL_TOL = 1e-6
"""A tangent whose part orthogonal to the normal is shorter than this has no direction of its own
(:func:`orthogonal_tangent` with a ``fallback``)."""


def dot(a, b):
    """Dot product along the last axis (numpy or torch)."""
    xp = namespace(a, b)
    return xp.sum(a * b, -1)


def normalize(v):
    """``v / |v|`` along the last axis, ``|v|`` floored at :data:`EPS` (numpy or torch)."""
    xp = namespace(v)
    return v / xp.clamp_min(xp.sqrt(dot(v, v)), EPS)[..., None]


def cross(a, b):
    """Cross product along the last axis (numpy or torch)."""
    xp = namespace(a, b)
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], -1)


def orthogonal_tangent(tangent, normal, fallback=None):
    """The unit tangent orthogonal to ``normal``: ``normalize(tangent - (tangent . n) n)`` (Gram-Schmidt).

    Parameters
    ----------
    tangent : (..., 3) a tangent guess, any length (numpy or torch)
    normal : (..., 3) unit normals
    fallback : None, or a (3,) unit vector: where the guess is within
        :data:`PARALLEL_TOL` of parallel to the normal, the tangent made from it instead
        (without one such a tangent is noise, or zero for an exactly parallel guess)

    Returns
    -------
    (..., 3) unit vectors orthogonal to ``normal``

    >>> orthogonal_tangent(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), fallback=np.array([0.0, 1.0, 0.0])).tolist()
    [0.0, 1.0, 0.0]
    """
    xp = namespace(tangent, normal)
    t = tangent - dot(tangent, normal)[..., None] * normal
    length = xp.sqrt(dot(t, t))
    t = t / xp.clamp_min(length, EPS)[..., None]
    if fallback is None:
        return t
    alt = orthogonal_tangent(xp.asarray(fallback, normal) + 0 * normal, normal)
    return xp.where((length > PARALLEL_TOL)[..., None], t, alt)


def shading_frame(normal, tangent, fallback=None):
    """Orthonormal ``(t, b, n)`` from a normal and a tangent guess, each (..., 3): ``n`` normalised,
    ``t`` by :func:`orthogonal_tangent` (``fallback`` as there), ``b = n x t``; numpy or torch."""
    n = normalize(normal)
    t = orthogonal_tangent(tangent, n, fallback)
    return t, cross(n, t), n


_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])


def frame_matrix(normal: np.ndarray, tangent: np.ndarray | None = None) -> np.ndarray:
    """Frames ``B`` (N, 3, 3) of normals (N, 3), columns ``t, b, n``; local coordinates of a world ``v`` are ``B^T v``.

    ``t`` from ``tangent`` (default the world +x axis) by :func:`shading_frame`, and
    from +y where the tangent is parallel to the normal.

    >>> frame_matrix(np.array([[0.0, 0.0, 1.0]]))[0].tolist()
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    normal = np.asarray(normal)
    if tangent is None:
        tangent = np.broadcast_to(_X, normal.shape)
    return np.stack(shading_frame(normal, tangent, fallback=_Y), -1)
