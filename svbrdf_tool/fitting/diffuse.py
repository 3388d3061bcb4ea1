"""Normal and gray diffuse albedo from the diffuse lumitexel (group means).

The diffuse lumitexel of the shared physics is, per LED group ``G`` of ``n_G`` LEDs,

    y_G = rho_d / n_G  sum_{l in G} g_l (n . wi_l)+ / pi

(``wi_l, g_l`` from :func:`svbrdf_tool.physics.light_geometry`, docs/design.md section 3;
zero where the camera is below the surface).  For a group whose LEDs are all
above the surface this is *linear* in the 3-vector ``v = rho_d n``::

    y_G = v . A_G,   A_G = 1 / (pi n_G) sum_{l in G} g_l wi_l

so the fit is one 3x3 weighted linear least-squares solve per texel on the
groups that are fully lit; ``rho_d = |v|``, ``n = v / |v|``.  Which groups are
fully lit depends on ``n``: each group's LEDs lie in a cone (axis ``u_G``,
half-angle ``c_G``) seen from the texel, and the group is used when
``n . u_G > sin(c_G + margin)``.  The first solve uses the groups lit for every
normal within ``first_tilt_deg`` of +z; the solve is repeated with the new normal
and shrinking margins (5, 1, 0.25 degrees), so no group is used with the wrong
set of lit LEDs and noise-free data give the exact normal.  Groups that straddle
the horizon are left out (their term is not linear in ``v``).

Weights: relative (``1 / y_G^2``), matching multiplicative noise.  The
covariance of ``n`` (the specular fit's prior) is the least-squares one,
``s^2 (A^T W A)^-1`` projected onto the tangent plane and divided by
``rho_d^2``, ``s^2`` the weighted residual variance.

``A_G, u_G, c_G`` per texel come from the shared physics' per-LED geometry
(:func:`group_basis`, a few hundred us per texel) or, for many texels on a
plane z = const (the flat sample of docs/design.md section 2), from
:class:`GroupBasisTable`: ``A_G`` evaluated on a 10 mm grid over the texels'
extent and interpolated bicubically (relative error ~1e-5, see
``tests/fitting/test_diffuse.py``), a few tens of us per texel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..physics import light_geometry
from ..physics.lumitexel import Rig

MARGINS_DEG = (5.0, 1.0, 0.25)
CONE_SAFETY_RAD = 2e-3  # added to interpolated cone half-angles (interpolation error ~1e-5 rad)


@dataclass(frozen=True)
class GroupLayout:
    """LEDs reordered by group, padded to equal group size.

    Attributes
    ----------
    order : (G, S) int LED index of each slot (pads repeat a member of the group)
    pad : (G, S) bool, True for padding slots
    size : (G,) LEDs per group
    """

    order: np.ndarray
    pad: np.ndarray
    size: np.ndarray

    @classmethod
    def build(cls, rig: Rig) -> "GroupLayout":
        gm = np.asarray(rig.group_matrix)
        groups = np.argmax(gm, axis=1)
        G = gm.shape[1]
        size = np.bincount(groups, minlength=G)
        S = int(size.max())
        by_group = np.argsort(groups, kind="stable")
        start = np.concatenate([[0], np.cumsum(size)[:-1]])
        slot = np.minimum(np.arange(S)[None, :], np.maximum(size - 1, 0)[:, None])
        order = by_group[np.minimum(start[:, None] + slot, groups.size - 1)]
        pad = np.arange(S)[None, :] >= size[:, None]
        return cls(order.astype(np.int64), pad, size)


def _group_sums(wi, g, layout: GroupLayout):
    """``A`` (N, G, 3), cone axes ``u`` (N, G, 3) and half-angles (N, G) from per-LED ``wi`` (N, L, 3), ``g`` (N, L)."""
    real = ~layout.pad
    g = np.where(real[None], g[:, layout.order], 0.0)  # (N, G, S)
    wi_g = wi[:, layout.order]  # (N, G, S, 3)
    A = np.matmul(g[:, :, None, :], wi_g)[:, :, 0] / (np.pi * np.maximum(layout.size, 1))[None, :, None]
    u = np.matmul(real[None, :, None, :].astype(wi.dtype), wi_g)[:, :, 0]
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-300)
    cos_in = np.min(np.where(real[None], np.matmul(wi_g, u[..., None])[..., 0], 1.0), axis=2)
    return A, u, np.arccos(np.clip(cos_in, -1.0, 1.0))


def group_basis(rig: Rig, layout: GroupLayout, positions_mm):
    """Exact per-texel group quantities from the shared physics.

    Returns
    -------
    A : (N, G, 3) ``1 / (pi n_G) sum_l g_l wi_l`` (device units)
    u : (N, G, 3) unit axis of each group's cone of LED directions
    cone : (N, G) the cone's half-angle, radians
    """
    wi, g = light_geometry(rig, np.asarray(positions_mm, np.float64))
    return _group_sums(wi, g, layout)


def catmull_rom(t):
    """Cubic convolution weights (..., 4) for fractional positions ``t`` in [0, 1)."""
    t2, t3 = t * t, t * t * t
    return np.stack([(-t3 + 2 * t2 - t) / 2, (3 * t3 - 5 * t2 + 2) / 2, (-3 * t3 + 4 * t2 + t) / 2, (t3 - t2) / 2], -1)


def bicubic(values, x0: float, y0: float, spacing: float, positions_mm) -> np.ndarray:
    """Catmull-Rom interpolation of node values (ny, nx, C) at the (N, >= 2) positions: (N, C), values' dtype.

    Node ``(j, i)`` sits at ``(x0 + i spacing, y0 + j spacing)``; each position needs one node
    beyond its cell on every side (the tables' ``covers``).
    """
    p = np.asarray(positions_mm, float)
    ny, nx, C = values.shape
    fx = (p[:, 0] - x0) / spacing
    fy = (p[:, 1] - y0) / spacing
    ix = np.clip(np.floor(fx).astype(int), 1, nx - 3)
    iy = np.clip(np.floor(fy).astype(int), 1, ny - 3)
    wx = catmull_rom(fx - ix)  # (N, 4)
    wy = catmull_rom(fy - iy)
    off = np.arange(-1, 3)
    flat = ((iy[:, None] + off)[:, :, None] * nx + (ix[:, None] + off)[:, None, :]).reshape(-1, 16)
    w = (wy[:, :, None] * wx[:, None, :]).reshape(-1, 1, 16).astype(values.dtype)
    return np.matmul(w, values.reshape(-1, C)[flat])[:, 0]  # (N, C)


def lattice(lo_xy, hi_xy, spacing_mm: float):
    """``(lo_i, n)``: the first node index (2,) and the node counts (2,) of a bicubic table covering the box."""
    h = float(spacing_mm)
    lo_i = np.floor(np.asarray(lo_xy, float) / h).astype(int) - 1
    hi_i = np.floor(np.asarray(hi_xy, float) / h).astype(int) + 2
    return lo_i, hi_i - lo_i + 1


def reuse_nodes(values: np.ndarray, lo_i, previous) -> np.ndarray:
    """Copy into ``values`` the nodes of ``previous`` that lie on its lattice; returns the nodes still to compute.

    ``values`` (ny, nx, C) are the nodes of a new table whose node (0, 0) has the lattice index
    ``lo_i`` (2,), as :func:`lattice` gives it; ``previous`` is None or a table (``x0, y0, spacing,
    values``) of the same quantity, plane and spacing.  Returns the (ny, nx) bool mask of the
    nodes it did not hold.
    """
    todo = np.ones(values.shape[:2], bool)
    if previous is None:
        return todo
    p0 = np.rint(np.array([previous.x0, previous.y0]) / previous.spacing).astype(int)
    pn = np.array(previous.values.shape[1::-1])
    a = np.maximum(lo_i, p0)
    b = np.minimum(lo_i + np.array(values.shape[1::-1]), p0 + pn)
    if np.all(b > a):
        dst = (slice(a[1] - lo_i[1], b[1] - lo_i[1]), slice(a[0] - lo_i[0], b[0] - lo_i[0]))
        values[dst] = previous.values[a[1] - p0[1] : b[1] - p0[1], a[0] - p0[0] : b[0] - p0[0]]
        todo[dst] = False
    return todo


def covered(positions_mm, x0, y0, spacing, shape, z_mm) -> bool:
    """True when every position lies on the plane ``z_mm`` and inside a table of ``shape`` (ny, nx, ...)."""
    p = np.asarray(positions_mm, float)
    ny, nx = shape[:2]
    fx = (p[:, 0] - x0) / spacing
    fy = (p[:, 1] - y0) / spacing
    return bool(
        np.all(np.abs(p[:, 2] - z_mm) < 1e-6)
        and np.all((fx >= 1) & (fx <= nx - 2) & (fy >= 1) & (fy <= ny - 2))
    )


@dataclass(frozen=True)
class GroupBasisTable:
    """``A_G`` of :func:`group_basis` on a regular grid of the plane ``z = z_mm``, interpolated bicubically.

    The cone of each group is taken about ``A_G / |A_G|`` (the intensity-weighted
    mean direction, within a fraction of a degree of the cone axis); its
    half-angle is interpolated too and widened by ``CONE_SAFETY_RAD`` (far more
    than the interpolation error), so a group near the horizon may be left out
    but is never used with a LED below it.

    Attributes
    ----------
    x0, y0 : coordinates of node (0, 0), mm; spacing : node spacing, mm; z_mm : the plane
    values : (ny, nx, G * 4) float32 nodes: per group ``A`` (3) and the cone half-angle (radians)
    n_groups : G
    """

    x0: float
    y0: float
    spacing: float
    z_mm: float
    values: np.ndarray
    n_groups: int

    @classmethod
    def build(cls, rig: Rig, layout: GroupLayout, lo_xy, hi_xy, z_mm: float, spacing_mm: float = 10.0, previous=None):
        """Nodes on the lattice ``(i, j) * spacing_mm`` covering ``[lo_xy, hi_xy]`` (mm) for bicubic interpolation.

        ``previous``: a table of the same rig, plane and spacing whose nodes are reused.
        """
        h = float(spacing_mm)
        lo_i, n = lattice(lo_xy, hi_xy, h)
        G = layout.size.size
        values = np.zeros((n[1], n[0], G * 4), np.float32)
        same_lattice = previous is not None and previous.spacing == h and previous.z_mm == float(z_mm)
        todo = reuse_nodes(values, lo_i, previous if same_lattice else None)
        jj, ii = np.nonzero(todo)
        pts = np.stack([(lo_i[0] + ii) * h, (lo_i[1] + jj) * h, np.full(ii.size, float(z_mm))], -1)
        real = ~layout.pad[None]
        for s in range(0, pts.shape[0], 8):
            wi, g = light_geometry(rig, pts[s : s + 8])
            A, _, _ = _group_sums(wi, g, layout)
            a_dir = A / np.maximum(np.linalg.norm(A, axis=-1, keepdims=True), 1e-300)
            cos_in = np.min(np.where(real, np.matmul(wi[:, layout.order], a_dir[..., None])[..., 0], 1.0), axis=2)
            node = np.concatenate([A, np.arccos(np.clip(cos_in, -1.0, 1.0))[..., None]], -1)
            values[jj[s : s + 8], ii[s : s + 8]] = node.reshape(node.shape[0], G * 4)
        return cls(float(lo_i[0] * h), float(lo_i[1] * h), h, float(z_mm), values, G)

    def covers(self, positions_mm) -> bool:
        """True when every position is on the plane and inside the interpolation range."""
        return covered(positions_mm, self.x0, self.y0, self.spacing, self.values.shape, self.z_mm)

    def __call__(self, positions_mm):
        """``(A, u, cone)`` as :func:`group_basis`; the positions must be covered."""
        v = bicubic(self.values, self.x0, self.y0, self.spacing, positions_mm).astype(np.float64)
        v = v.reshape(-1, self.n_groups, 4)
        A = v[..., :3]
        u = A / np.maximum(np.linalg.norm(A, axis=-1, keepdims=True), 1e-300)
        return A, u, v[..., 3] + CONE_SAFETY_RAD


@dataclass
class DiffuseFit:
    """Result per texel: ``normal`` (N, 3), ``rho_d`` (N,), ``normal_cov`` (N, 3, 3) world,
    ``cost`` (N,) weighted sum of squared relative residuals, ``n_used`` (N,) groups used,
    ``ok`` (N,) bool (False: no usable diffuse signal)."""

    normal: np.ndarray
    rho_d: np.ndarray
    normal_cov: np.ndarray
    cost: np.ndarray
    n_used: np.ndarray
    ok: np.ndarray


def fit_diffuse(A, u, cone, y, wo, first_tilt_deg: float = 40.0, floor: float = 1e-9) -> DiffuseFit:
    """Fit ``n`` and gray ``rho_d`` to diffuse lumitexels ``y`` (N, G) (device units).

    Parameters
    ----------
    A, u, cone : (N, G, 3), (N, G, 3), (N, G) from :func:`group_basis` or a table
    y : (N, G) diffuse lumitexel (group means), device units
    wo : (N, 3) unit vectors to the camera (a fitted normal facing away from the
        camera gives ``ok = False``: such a texel has no diffuse signal)
    first_tilt_deg : the first solve uses the groups lit for every normal within
        this angle of +z (if fewer than 6, all groups above z = 0)
    floor : group values at or below ``floor * max(y)`` are treated as dark
    """
    y = np.asarray(y, np.float64)
    N = y.shape[0]
    At = np.ascontiguousarray(np.swapaxes(A, 1, 2))  # (N, 3, G)
    ymax = y.max(axis=1)
    lit = y > (floor * ymax)[:, None]
    w_data = np.where(lit, 1.0 / np.where(lit, y, 1.0) ** 2, 0.0)
    sin_c, cos_c = np.sin(cone), np.cos(cone)
    # the first solve: cones above the horizon of every normal within first_tilt of +z
    t = np.radians(first_tilt_deg)
    use = lit & (u[..., 2] > sin_c * np.cos(t) + cos_c * np.sin(t))
    few = use.sum(1) < 6
    use[few] = (lit & (u[..., 2] > sin_c))[few]
    n = np.tile(np.array([0.0, 0.0, 1.0]), (N, 1))
    rho = np.zeros(N)
    good = np.zeros(N, bool)
    H = np.tile(np.eye(3), (N, 1, 1))
    for margin in (None,) + MARGINS_DEG:
        if margin is not None:
            m = np.radians(margin)
            # n . u_G > sin(cone + margin)
            use = lit & (np.matmul(u, n[:, :, None])[:, :, 0] > sin_c * np.cos(m) + cos_c * np.sin(m))
        w = np.where(use, w_data, 0.0)
        AtW = At * w[:, None, :]
        H_new = np.matmul(AtW, A)
        rhs = np.matmul(AtW, y[:, :, None])[:, :, 0]
        step_ok = (use.sum(1) >= 3) & (np.linalg.det(H_new) > 0)
        H_new = np.where(step_ok[:, None, None], H_new, np.eye(3))
        v = np.linalg.solve(H_new, rhs[..., None])[..., 0]
        rho_new = np.linalg.norm(v, axis=1)
        step_ok &= rho_new > 0
        n = np.where(step_ok[:, None], v / np.where(step_ok, rho_new, 1.0)[:, None], n)
        rho = np.where(step_ok, rho_new, rho)
        H = np.where(step_ok[:, None, None], H_new, H)
        good |= step_ok
    res = y - np.matmul(A, (rho[:, None] * n)[:, :, None])[:, :, 0]
    used = np.count_nonzero(w > 0, axis=1)
    cost = np.sum(w * res * res, axis=1)
    s2 = cost / np.maximum(used - 3, 1)
    P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    ok = good & (ymax > 0) & (np.sum(n * wo, axis=1) > 0)
    inv_rho2 = np.where(ok, 1.0 / np.where(ok, rho, 1.0) ** 2, 0.0)
    cov = (s2 * inv_rho2)[:, None, None] * np.matmul(np.matmul(P, np.linalg.inv(H)), P)
    return DiffuseFit(n, rho, cov, cost, used, ok)


def rho_d_at(A, u, cone, y, normal, margin_deg: float = MARGINS_DEG[-1], floor: float = 1e-9):
    """Gray ``rho_d`` of diffuse lumitexels ``y`` (N, G) at given unit normals (N, 3): ``(rho_d, ok)``.

    The albedo that goes with the normal a texel reports: after the specular fit has
    moved the normal away from :func:`fit_diffuse`'s, the diffuse lumitexel is matched
    again at the final one.  One unknown per texel, in log space as the lobe fit (the
    noise is multiplicative): ``log rho_d`` is the mean over the fully lit groups of
    ``log(y_G / (A_G . n))``, the exact value on noise-free data.  ``ok`` is False
    where no group is fully lit with ``margin_deg`` to spare (keep the previous value).
    """
    y = np.asarray(y, np.float64)
    n = np.asarray(normal, np.float64)
    lit = y > (floor * y.max(axis=1))[:, None]
    m = np.radians(margin_deg)
    an = np.matmul(A, n[:, :, None])[:, :, 0]
    use = lit & (np.matmul(u, n[:, :, None])[:, :, 0] > np.sin(cone) * np.cos(m) + np.cos(cone) * np.sin(m)) & (an > 0)
    ratio = np.where(use, np.log(np.where(use, y, 1.0) / np.where(use, an, 1.0)), 0.0)
    count = use.sum(axis=1)
    ok = count > 0
    return np.where(ok, np.exp(ratio.sum(axis=1) / np.maximum(count, 1)), 0.0), ok
