"""Batched Levenberg-Marquardt for the specular lobe, vectorised over texels.

Parameters per texel (6): a rotation of the shading frame about its own axes
``(omega_t, omega_b, omega_n)`` (the first two tilt the normal, the third turns
the tangent: the normal is two angles and the tangent one, without the
singularities of spherical angles), ``log ax``, ``log ay`` and ``log rho_s``.
Each accepted step moves the frame, ``B <- B Exp([omega]x)``, so the rotation is
always linearised about zero.

Residuals, one per selected LED (each depends on that LED only)::

    r_l = w_l (log(rho_s S_l + eps) - log(y_l + eps))

with ``S_l`` the unit-albedo specular lumitexel of the shared physics on the
gathered LEDs and ``eps = eps_rel * max(y)`` per texel.  Why log space: the
lumitexel spans decades (a lobe at ax = 0.006 is ~10^4 times its shoulder), the
network's errors and the test noise are relative, and in log space a relative
error weighs the same at the peak and in the shoulder; ``eps`` stops the far
tails (where a network's output is least reliable, and where the relative noise
of a real measurement grows) from dominating.  An optional Gaussian prior on the
normal (two residuals, from the diffuse fit) is added by the driver.

Jacobian: analytic (:func:`~svbrdf_tool.fitting.derivatives.dlog_specular`), five
derivatives per LED plus ``d/d log rho_s = m / (m + eps)``.  Damping per texel
(Marquardt's ``lambda diag(J^T J)``), raised by 10 on a rejected step and
lowered by 3 on an accepted one; converged texels leave the active set.  Per-LED
work is float32 (see :mod:`.forward`), the 6x6 solves float64; texels are
processed in blocks that keep the per-LED arrays in cache.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..physics import ALPHA_MAX, ALPHA_MIN, RHO_S_MAX, frame_matrix
from ..physics.kernels import DTYPE, specular_local, to_local
from .derivatives import dlog_specular, rotation_about_local_axes

LOG_ALPHA_MIN, LOG_ALPHA_MAX = float(np.log(ALPHA_MIN)), float(np.log(ALPHA_MAX))
LOG_RHO_S_MAX = float(np.log(RHO_S_MAX))
LOG_RHO_S_MIN = float(np.log(1e-12))
N_PARAMS = 6


@dataclass
class LobeState:
    """Per-texel parameters: ``frame`` (N, 3, 3) columns t, b, n; ``la, lb, ls`` (N,) log ax, log ay, log rho_s."""

    frame: np.ndarray
    la: np.ndarray
    lb: np.ndarray
    ls: np.ndarray

    def take(self, idx):
        return LobeState(self.frame[idx], self.la[idx], self.lb[idx], self.ls[idx])

    def put(self, idx, other: "LobeState"):
        self.frame[idx] = other.frame
        self.la[idx] = other.la
        self.lb[idx] = other.lb
        self.ls[idx] = other.ls

    def copy(self):
        return LobeState(self.frame.copy(), self.la.copy(), self.lb.copy(), self.ls.copy())


@dataclass
class LobeData:
    """The fixed data of one stage: gathered LEDs and their observations.

    Attributes
    ----------
    wi : (N, K, 3) float32 world unit vectors to the LEDs (component-major view)
    g : (N, K) float32 light geometry (1/m^2)
    wo : (N, 3) float64 world unit vectors to the camera
    log_y : (N, K) float32 ``log(y + eps)``
    eps : (N,) the per-texel floor, device units
    w : (N, K) float32 residual weights (0 for padding)
    prior_basis : (N, 3, 2) or None, two unit vectors orthogonal to the prior normal
    prior_whiten : (N, 2, 2) maps ``prior_basis^T n`` to residuals (zeros: no prior)
    """

    wi: np.ndarray
    g: np.ndarray
    wo: np.ndarray
    log_y: np.ndarray
    eps: np.ndarray
    w: np.ndarray
    prior_basis: np.ndarray | None = None
    prior_whiten: np.ndarray | None = None

    def take(self, idx):
        pick = lambda a: None if a is None else a[idx]
        return LobeData(*(pick(getattr(self, f)) for f in self.__dataclass_fields__))

    @property
    def has_prior(self) -> bool:
        return self.prior_basis is not None


def _residuals(data: LobeData, state: LobeState):
    """Residuals (N, K [+2]) float32, and the pieces the Jacobian reuses."""
    wi_l = to_local(state.frame, data.wi)
    wo_l = to_local(state.frame, data.wo)
    ax, ay = np.exp(state.la), np.exp(state.lb)
    S = specular_local(wi_l, wo_l, data.g, ax, ay)
    m = np.exp(state.ls).astype(DTYPE)[:, None] * S
    lm = np.log(m + data.eps.astype(DTYPE)[:, None])
    r = data.w * (lm - data.log_y)
    if data.has_prior:
        dev = np.einsum("nji,nj->ni", data.prior_basis, state.frame[:, :, 2])  # (N, 2)
        prior = np.einsum("nij,nj->ni", data.prior_whiten, dev)
        r = np.concatenate([r, prior.astype(DTYPE)], axis=1)
    return r, (wi_l, wo_l, ax, ay, S, m)


def _jacobian(data: LobeData, state: LobeState, pieces):
    """(6, N, K [+2]) float32: parameter-major (rows of one parameter are contiguous)."""
    wi_l, wo_l, ax, ay, S, m = pieces
    N, K = S.shape
    n_res = K + (2 if data.has_prior else 0)
    J = np.zeros((N_PARAMS, N, n_res), DTYPE)
    frac = data.w * m / (m + data.eps.astype(DTYPE)[:, None])  # d r / d log m
    frac[S <= 0] = 0
    dlog_specular(wi_l, wo_l, ax, ay, out=J[:5, :, :K])
    J[:5, :, :K] *= frac[None]
    J[5, :, :K] = frac
    if data.has_prior:
        # d n / d omega = omega_b t - omega_t b (rotation of the frame about its own axes)
        t, b = state.frame[:, :, 0], state.frame[:, :, 1]
        dn = np.stack([-b, t, np.zeros_like(t)], -1)  # (N, 3, 3): columns d n / d omega_k
        dprior = np.einsum("nij,njk->nik", data.prior_whiten, np.einsum("nji,njk->nik", data.prior_basis, dn))
        J[:3, :, K:] = dprior.transpose(2, 0, 1)
    return J


def _normal_equations(J, r):
    """``J J^T`` (N, 6, 6) and ``J r`` (N, 6) in float64 from the parameter-major (6, N, K) Jacobian."""
    P, N = J.shape[:2]
    H = np.empty((N, P, P))
    for p in range(P):
        row = np.einsum("nk,qnk->nq", J[p], J[p:])
        H[:, p, p:] = row
        H[:, p:, p] = row
    return H, np.einsum("pnk,nk->np", J, r).astype(np.float64)


def _step(state: LobeState, delta):
    R = rotation_about_local_axes(delta[:, :3])
    return LobeState(
        frame=np.matmul(state.frame, R),
        la=np.clip(state.la + delta[:, 3], LOG_ALPHA_MIN, LOG_ALPHA_MAX),
        lb=np.clip(state.lb + delta[:, 4], LOG_ALPHA_MIN, LOG_ALPHA_MAX),
        ls=np.clip(state.ls + delta[:, 5], LOG_RHO_S_MIN, LOG_RHO_S_MAX),
    )


@dataclass
class LMReport:
    """Per texel: final ``cost`` (sum of squared residuals), ``data_cost`` (the same without the
    prior's), ``iterations`` run, ``converged``."""

    cost: np.ndarray
    data_cost: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray


def _lm_block(data: LobeData, state: LobeState, max_iter, lam0, ftol, settle):
    N = state.la.shape[0]
    state = state.copy()
    r, pieces = _residuals(data, state)
    cost = np.sum(np.square(r, dtype=np.float64), axis=1)
    lam = np.full(N, lam0)
    iters = np.zeros(N, np.int32)
    converged = np.zeros(N, bool)
    last_gain = np.full(N, np.inf)  # relative cost decrease of the last step (0 if rejected)
    active = np.arange(N)
    J = _jacobian(data, state, pieces)
    r_act = r
    eye = np.eye(N_PARAMS)[None]
    K = data.g.shape[1]
    data_cost = np.sum(np.square(r[:, :K], dtype=np.float64), axis=1)
    for it in range(max_iter):
        if active.size == 0:
            break
        d = data.take(active) if active.size < N else data
        st = state.take(active)
        H, grad = _normal_equations(J, r_act)
        diag = np.einsum("nii->ni", H)
        mu = 1e-9 * (diag.sum(1, keepdims=True) + 1e-30)
        A = H + (lam[active, None] * diag + mu)[:, :, None] * eye
        delta = -np.linalg.solve(A, grad[..., None])[..., 0]
        trial = _step(st, delta)
        r_new, pieces_new = _residuals(d, trial)
        c_new = np.sum(np.square(r_new, dtype=np.float64), axis=1)
        c_old = cost[active]
        ok = np.isfinite(c_new) & (c_new < c_old)
        iters[active] += 1
        acc = active[ok]
        gain = c_old[ok] - c_new[ok]
        state.put(acc, trial.take(ok))
        cost[acc] = c_new[ok]
        data_cost[acc] = np.sum(np.square(r_new[ok, :K], dtype=np.float64), axis=1)
        lam[acc] = np.maximum(lam[acc] / 3.0, 1e-9)
        lam[active[~ok]] *= 10.0
        last_gain[active] = 0.0
        last_gain[acc] = gain / np.maximum(c_new[ok], 1e-300)
        done = np.zeros(active.size, bool)
        done[ok] = gain <= ftol * c_new[ok] + 1e-14
        done |= lam[active] > 1e8
        converged[active[done]] = True
        keep = ~done
        if not keep.any() or it == max_iter - 1:  # no Jacobian after the last step
            active = active[:0]
            break
        # Jacobian at the accepted points; the old one where the step was rejected
        upd = ok & keep
        J, r_act = J[:, keep], r_act[keep]
        if upd.any():
            sel = np.nonzero(upd[keep])[0]
            where = np.nonzero(upd)[0]
            J[:, sel] = _jacobian(d.take(where), trial.take(where), tuple(p[where] for p in pieces_new))
            r_act[sel] = r_new[where]
        active = active[keep]
    state.frame = frame_matrix(state.frame[:, :, 2], state.frame[:, :, 0])  # orthonormal again after many rotations
    return state, cost, data_cost, iters, converged | (last_gain <= settle)


def levenberg_marquardt(
    data: LobeData,
    state: LobeState,
    max_iter: int,
    lam0: float = 1e-3,
    ftol: float = 1e-6,
    settle: float = 1e-3,
    block: int | None = None,
) -> tuple[LobeState, LMReport]:
    """Minimise the residuals of :func:`_residuals` for all texels at once.

    Parameters
    ----------
    data : the stage's :class:`LobeData` (N texels)
    state : starting :class:`LobeState`; not modified
    max_iter : iterations (each one solve and one forward pass; accepted steps add
        the Jacobian at the new point)
    lam0 : initial damping
    ftol : a texel stops when an accepted step lowers its cost by less than
        ``ftol * cost + 1e-14``, or when its damping exceeds 1e8
    settle : at the iteration limit a texel still counts as converged when its last
        step lowered the cost by less than this fraction (or was rejected)
    block : texels per block (independent problems; the size only sets cache use and
        memory); default ``65536 / K`` within [4, 256]

    Returns
    -------
    (final state, :class:`LMReport`)
    """
    N = state.la.shape[0]
    if block is None:
        block = int(np.clip(65536 // max(data.g.shape[1], 1), 4, 256))
    out = state.copy()
    cost = np.zeros(N)
    data_cost = np.zeros(N)
    iters = np.zeros(N, np.int32)
    conv = np.zeros(N, bool)
    for s in range(0, N, block):
        idx = np.arange(s, min(s + block, N))
        st, c, dc, it, cv = _lm_block(data.take(idx) if block < N else data, state.take(idx), max_iter, lam0, ftol, settle)
        out.put(idx, st)
        cost[idx], data_cost[idx], iters[idx], conv[idx] = c, dc, it, cv
    return out, LMReport(cost=cost, data_cost=data_cost, iterations=iters, converged=conv)
