"""Compare a reconstruction with ground truth maps (quality figures of docs/quality.md).

Errors over the texels valid in both:

- normal: angle between the unit normals, degrees;
- tangent: angle between the tangent axes modulo 180 degrees (a tangent and its
  negation describe the same anisotropic lobe), only where the ground truth is
  anisotropic (``max(ax, ay) / min(ax, ay) >= 1.5``); an (ax, ay) pair fitted the
  other way round (the tangent rotated by 90 degrees) is compared as such;
- alpha: relative error of (ax, ay) after matching that axis order;
- albedo: absolute error of rho_d (RGB) and relative error of rho_s (RGB, where
  the ground truth rho_s > 0.05).

When the reconstruction has a measurement residual map (``maps/residual.exr``), the texels
are also binned by it (:func:`residual_bins`): how well "where these maps do not explain the
photographs" predicts where they are wrong.

When resolutions differ the ground truth is resampled to the reconstruction's
grid by box averaging (an integer factor is required).
"""

from __future__ import annotations

import numpy as np

from dataclasses import replace
from typing import TYPE_CHECKING

from .errors import InputError

if TYPE_CHECKING:  # annotations only: svbrdf.py's save writes report.html, which uses this module
    from .svbrdf import SVBRDF

ANISOTROPIC_RATIO = 1.5


def _box(a: np.ndarray, f: int) -> np.ndarray:
    R = a.shape[0] // f
    return a.reshape(R, f, R, f, -1).mean(axis=(1, 3))


def resample_to(gt: SVBRDF, resolution: int) -> SVBRDF:
    """Ground truth box-averaged to ``resolution`` (normals and tangents renormalised)."""
    R = gt.resolution
    if R == resolution:
        return gt
    if R % resolution:
        raise InputError(f"ground truth resolution {R} is not a multiple of {resolution}")
    f = R // resolution
    unit = lambda v: v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    n = unit(_box(gt.normal, f))
    t = _box(gt.tangent * np.sign(gt.tangent[..., :1] + 1e-12), f)  # average axes, not signs
    t = unit(t - np.sum(t * n, -1, keepdims=True) * n)
    return replace(
        gt, diffuse_albedo=_box(gt.diffuse_albedo, f), specular_albedo=_box(gt.specular_albedo, f),
        normal=n.astype(np.float32), tangent=t.astype(np.float32), roughness=_box(gt.roughness, f),
        mask=_box(gt.mask[..., None].astype(np.float32), f)[..., 0] > 0.999, expert=None, gate=None, residual=None,
        meta={},
    )


def _angle_deg(a, b, axis_only=False):
    c = np.sum(a * b, axis=-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    if axis_only:
        c = np.abs(c)
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def _stats(x) -> dict:
    x = np.asarray(x, float)
    if x.size == 0:
        return {"median": None, "p90": None, "mean": None}
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)), "mean": float(np.mean(x))}


def texel_errors(recon: SVBRDF, gt: SVBRDF) -> dict:
    """Per-texel errors of ``recon`` against ``gt`` over the texels valid in both.

    Returns ``mask`` (R, R) bool (those texels, ``gt`` resampled to ``recon``'s grid) and,
    one row per texel of ``mask`` in row-major order: ``normal_deg`` (N,), ``tangent_deg``
    (N,), ``anisotropic`` (N,) bool, ``alpha_rel`` (N, 2) (after matching the axis order),
    ``rho_d_abs`` (N, 3) and ``rho_s_rel`` (N, 3), NaN where the ground truth rho_s <= 0.05.
    """
    gt = resample_to(gt, recon.resolution)
    m = recon.mask & gt.mask
    if not m.any():
        raise InputError("the reconstruction and the ground truth share no valid texel")
    n_err = _angle_deg(recon.normal[m], gt.normal[m])
    ra, rb = recon.roughness[m, 0], recon.roughness[m, 1]
    ga, gb = gt.roughness[m, 0], gt.roughness[m, 1]
    # the fitted tangent may name the other axis: compare tangent with tangent or with binormal
    t_err = _angle_deg(recon.tangent[m], gt.tangent[m], axis_only=True)
    swapped = t_err > 45
    ra2 = np.where(swapped, rb, ra)
    rb2 = np.where(swapped, ra, rb)
    t_err = np.where(swapped, 90 - t_err, t_err)
    gs = gt.specular_albedo[m]
    sel = gs > 0.05
    rs = np.full(gs.shape, np.nan, gs.dtype)
    np.divide(np.abs(recon.specular_albedo[m] - gs), gs, out=rs, where=sel)
    return {
        "mask": m,
        "normal_deg": n_err,
        "tangent_deg": t_err,
        "anisotropic": np.maximum(ga, gb) / np.minimum(ga, gb) >= ANISOTROPIC_RATIO,
        "alpha_rel": np.stack([np.abs(ra2 - ga) / ga, np.abs(rb2 - gb) / gb], -1),
        "rho_d_abs": np.abs(recon.diffuse_albedo[m] - gt.diffuse_albedo[m]),
        "rho_s_rel": rs,
        "residual": None if recon.residual is None else recon.residual[m][:, -1],
    }


def error_statistics(errors: dict) -> dict:
    """The statistics :func:`compare` reports, from :func:`texel_errors`' per-texel errors."""
    aniso = errors["anisotropic"]
    rs = errors["rho_s_rel"]
    return {
        "texels": int(errors["mask"].sum()),
        "normal_deg": _stats(errors["normal_deg"]),
        "tangent_deg_anisotropic": _stats(errors["tangent_deg"][aniso]),
        "anisotropic_texels": int(aniso.sum()),
        "alpha_rel": _stats(errors["alpha_rel"].T.ravel()),  # every ax error, then every ay error
        "rho_d_abs": _stats(errors["rho_d_abs"].ravel()),
        "rho_s_rel": _stats(rs[~np.isnan(rs)]),
        **({} if errors.get("residual") is None else {"residual_vs_error": residual_bins(errors)}),
    }


def residual_bins(errors: dict, n_bins: int = 5) -> dict:
    """How the measurement residual tracks the true error: texels in quintiles of the residual
    (``maps/residual.exr``, after refinement), with the median errors in each, and the rank
    correlation (Spearman) of residual and normal error."""
    r = np.asarray(errors["residual"], np.float64)
    edges = np.quantile(r, np.linspace(0, 1, n_bins + 1))
    which = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, n_bins - 1)
    med = lambda x: None if x.size == 0 or np.all(np.isnan(x)) else round(float(np.nanmedian(x)), 4)
    bins = []
    for b in range(n_bins):
        k = which == b
        bins.append({"residual": [round(float(edges[b]), 5), round(float(edges[b + 1]), 5)], "texels": int(k.sum()),
                     "normal_deg_median": med(errors["normal_deg"][k]),
                     "alpha_rel_median": med(errors["alpha_rel"][k].ravel()),
                     "rho_d_abs_median": med(errors["rho_d_abs"][k].ravel()),
                     "rho_s_rel_median": med(errors["rho_s_rel"][k].ravel())})
    rank = lambda x: np.argsort(np.argsort(x, kind="stable"), kind="stable").astype(np.float64)
    rho = float(np.corrcoef(rank(r), rank(errors["normal_deg"]))[0, 1]) if r.size > 2 else None
    return {"bins": bins, "spearman_residual_normal": None if rho is None or np.isnan(rho) else round(rho, 3)}


def compare(recon: SVBRDF, gt: SVBRDF) -> dict:
    """Error statistics of ``recon`` against ``gt`` (see the module docstring)."""
    return error_statistics(texel_errors(recon, gt))
