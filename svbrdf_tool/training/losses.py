"""The paper's loss (Eq. 3), exact and top-k forms.

Per sample and decoder ``a``::

    l_a = lambda_d ||d_a - d||^2 + lambda_s ||s_a - log(1 + s)||^2
    L   = sum_a Pr(a) l_a

with ``d`` the diffuse lumitexel (G groups), ``s`` the specular one (L LEDs) and
``(d_a, s_a)`` the latent transform's output for decoder ``a``'s latent; squared norms
are sums over the groups / LEDs.  Losses are means over the batch.
"""

from __future__ import annotations

import torch


def eq3_terms(y, diffuse, log_specular, n_groups: int):
    """Per-row squared errors ``(||d_hat - d||^2, ||s_hat - log1p s||^2)`` over the last axis."""
    ld = ((y[..., :n_groups] - diffuse) ** 2).sum(-1)
    ls = ((y[..., n_groups:] - log_specular) ** 2).sum(-1)
    return ld, ls


def moe_loss(model, x, diffuse, specular, loss_cfg):
    """Pr(a)-weighted Eq. 3 of a batch: ``(loss, parts)``; parts has d / s terms (batch means).

    ``x``: (N, in) normalised network input; labels ``diffuse`` (N, G), ``specular`` (N, L).
    ``loss_cfg.mode == "exact"`` sends every decoder's latent through the latent
    transform; ``"topk"`` only the ``top_k`` most probable ones per sample, with their
    probabilities renormalised to sum to 1 (a cheaper approximation).
    """
    G = model.arch.n_groups
    log_spec = torch.log1p(specular)
    pr = model.gate(x)  # (N, n)
    z = model.decode(x)  # (n, N, D)
    if loss_cfg.mode == "exact" or pr.shape[1] == 1:
        y = model.transform(z)  # (n, N, G + L)
        ld, ls = eq3_terms(y, diffuse[None], log_spec[None], G)  # (n, N)
        w = pr.T
    else:
        k = min(int(loss_cfg.top_k), pr.shape[1])
        top, idx = pr.topk(k, dim=1)  # (N, k)
        w = (top / top.sum(dim=1, keepdim=True).clamp(min=1e-12)).T  # (k, N)
        zt = z.permute(1, 0, 2)  # (N, n, D)
        zsel = zt.gather(1, idx[..., None].expand(-1, -1, zt.shape[-1])).permute(1, 0, 2)  # (k, N, D)
        y = model.transform(zsel)
        ld, ls = eq3_terms(y, diffuse[None], log_spec[None], G)
    loss = (w * (loss_cfg.lambda_d * ld + loss_cfg.lambda_s * ls)).sum(0).mean()
    with torch.no_grad():
        parts = {"loss_d": float((w * ld).sum(0).mean()), "loss_s": float((w * ls).sum(0).mean())}
    return loss, parts


def ae_loss(ae, full, diffuse, specular, loss_cfg):
    """Eq. 3 for the autoencoder's reconstruction: ``(loss, parts)``."""
    y = ae(full)
    ld, ls = eq3_terms(y, diffuse, torch.log1p(specular), ae.arch.n_groups)
    loss = (loss_cfg.lambda_d * ld + loss_cfg.lambda_s * ls).mean()
    return loss, {"loss_d": float(ld.detach().mean()), "loss_s": float(ls.detach().mean())}
