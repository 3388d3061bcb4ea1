"""Closed-form initialisation of the specular lobe: one weighted least-squares solve per texel.

With the light geometry ``g``, Fresnel ``F`` and masking ``G`` divided out, the
specular lumitexel is ``z = y / (g F G) = kappa D(h)``, ``kappa = rho_s / (4 n.wo)``.
GGX's D (docs/design.md section 3) is ``1 / (pi ax ay (h^T Q h)^2)`` with
``Q = B diag(1/ax^2, 1/ay^2, 1) B^T`` (``B`` the true frame, columns t, b, n) for
any unit half vector ``h`` in any frame, so

    q = z^(-1/2) = c h^T Q h = h^T M h,      c = sqrt(pi ax ay / kappa),

is *linear* in the six entries of the symmetric ``M = c Q``.  (In the slopes
``s = (hx/hz, hy/hz)`` of a trial frame, ``q / hz^2 = (y hz^4)^(-1/2)`` up to the
geometry factor, a quadratic in the slopes: the same thing.)  One weighted
least-squares solve per texel gives ``M``; its eigen-decomposition gives all of
the lobe at once:

- the eigenvector of the smallest eigenvalue ``c`` is the normal (the other two
  are ``c / ax^2, c / ay^2 >= 3.9 c`` since alphas are <= 0.503);
- the other eigenvectors are the tangent and bitangent, ``ax = sqrt(c / lambda)``;
- ``rho_s = 4 (n.wo) pi ax ay / c^2``.

Noise: ``y`` with relative noise ``sigma`` gives ``q`` relative noise
``sigma / 2``; the rows are weighted by ``1 / q`` (relative least squares, the
first-order equivalent of fitting ``log y``).  ``G`` depends on the unknowns
(weakly: within a few percent for non-grazing light), so it is evaluated at the
trial frame and alphas and the solve is repeated with the result.  Exact on
noise-free data once ``G`` is right.
"""

from __future__ import annotations

import numpy as np

from ..physics import ALPHA_MAX, ALPHA_MIN, RHO_S_MAX, frame_matrix, fresnel_schlick, half_vector, smith_g1
from ..physics.kernels import to_local

# Kang et al.'s starting roughness, the geometric middle of the range
ALPHA_START = float(np.sqrt(ALPHA_MIN * ALPHA_MAX))


def _quadratic_features(h):
    """The six monomials of ``h^T M h`` for unit ``h`` (..., 3): xx, yy, zz, 2xy, 2xz, 2yz."""
    x, y, z = h[..., 0], h[..., 1], h[..., 2]
    return np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z], -1)


def _symmetric(m):
    xx, yy, zz, xy, xz, yz = (m[:, i] for i in range(6))
    return np.stack(
        [np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2
    )


def closed_form_lobe(wi, g, wo, y, valid, frame0, ax0, ay0, passes: int = 2, max_tilt_deg: float = 30.0):
    """Frame, alphas and rho_s of each texel's specular lobe in closed form.

    Parameters
    ----------
    wi : (N, K, 3) world unit vectors to the selected LEDs
    g : (N, K) light geometry of those LEDs (1/m^2)
    wo : (N, 3) world unit vectors to the camera
    y : (N, K) specular lumitexel values of those LEDs (device units)
    valid : (N, K) bool, the LEDs to use
    frame0 : (N, 3, 3) trial frame (columns t, b, n); its normal should be near the lobe's
    ax0, ay0 : (N,) trial roughness (along the trial frame's t and b) for G
    passes : solves, each re-evaluating G at the previous result
    max_tilt_deg : a result whose normal is further than this from the trial normal is rejected

    Returns
    -------
    frame (N, 3, 3), ax (N,), ay (N,), rho_s (N,), ok (N,) bool.  Where no pass
    succeeded (``ok`` False) the trial frame and alphas are returned with
    ``rho_s = 0`` (the LM then starts from there).
    """
    N = y.shape[0]
    frame = frame0.copy()
    ax, ay = ax0.copy(), ay0.copy()
    rho_s = np.zeros(N)
    ok = np.zeros(N, bool)
    cos_max_tilt = np.cos(np.radians(max_tilt_deg))
    n_trial = frame0[:, :, 2]
    for _ in range(passes):
        wi_l = to_local(frame, wi)
        wo_l = to_local(frame, wo).astype(wi_l.dtype)[:, None, :]
        h = half_vector(wi_l, wo_l)
        F = fresnel_schlick(np.sum(wi_l * h, -1))
        axc, ayc = ax.astype(wi_l.dtype)[:, None], ay.astype(wi_l.dtype)[:, None]
        den = g * F * smith_g1(wi_l, axc, ayc) * smith_g1(wo_l, axc, ayc)
        use = valid & (y > 0) & (den > 0)
        inv_q = np.where(use, np.sqrt(np.where(use, y / np.where(use, den, 1), 1)), 0).astype(np.float64)
        # rows phi(h) / q, target 1 (relative least squares), float64 from here on
        A = _quadratic_features(h.astype(np.float64)) * inv_q[..., None]  # (N, K, 6)
        AtA = np.matmul(A.transpose(0, 2, 1), A)
        Atb = np.sum(A * use[..., None], axis=1)
        scale = np.sqrt(np.maximum(np.einsum("nii->ni", AtA), 1e-300))
        AtA_s = AtA / scale[:, :, None] / scale[:, None, :] + 1e-12 * np.eye(6)
        enough = use.sum(1) >= 6
        AtA_s[~enough] = np.eye(6)
        m = np.linalg.solve(AtA_s, (Atb / scale)[..., None])[..., 0] / scale
        M_loc = _symmetric(m)
        lam, vec = np.linalg.eigh(M_loc)  # ascending, local coordinates of `frame`
        vec_w = np.matmul(frame, vec)  # world
        n = vec_w[:, :, 0]
        n = n * np.where(np.sum(n * n_trial, -1) < 0, -1.0, 1.0)[:, None]
        c = lam[:, 0]
        good = enough & (c > 0) & (lam[:, 1] > 0) & (np.sum(n * n_trial, -1) > cos_max_tilt)
        c_safe = np.where(good, c, 1.0)
        ax_new = np.sqrt(c_safe / np.where(good, lam[:, 1], 1.0))
        ay_new = np.sqrt(c_safe / np.where(good, lam[:, 2], 1.0))
        t = vec_w[:, :, 1]
        new_frame = frame_matrix(n, t)
        cos_o = np.sum(n * wo, -1)
        good &= cos_o > 0
        rs = 4.0 * cos_o * np.pi * ax_new * ay_new / c_safe**2
        good &= np.isfinite(rs) & (rs > 0)
        # a failed pass keeps the previous pass's result (or the trial values)
        frame = np.where(good[:, None, None], new_frame, frame)
        ax = np.where(good, np.clip(ax_new, ALPHA_MIN, ALPHA_MAX), ax)
        ay = np.where(good, np.clip(ay_new, ALPHA_MIN, ALPHA_MAX), ay)
        rho_s = np.where(good, np.minimum(rs, RHO_S_MAX), rho_s)
        ok |= good
    return frame, ax, ay, rho_s, ok
