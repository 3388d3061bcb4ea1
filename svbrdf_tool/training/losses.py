"""The paper's loss (Eq. 3), exact and top-k forms.

Per sample and decoder ``a``::

    l_a = lambda_d ||d_a - d||^2 + lambda_s ||s_a - log(1 + s)||^2
    L   = sum_a Pr(a) l_a

with ``d`` the diffuse lumitexel (G groups), ``s`` the specular one (L LEDs) and
``(d_a, s_a)`` the latent transform's output for decoder ``a``'s latent; squared norms
are sums over the groups / LEDs.  Losses are means over the batch.

**Sparse outputs** (``loss.sparse_leds > 0``, training only; validation stays exact): a step
computes the latent transform's last layer only for the G diffuse groups, the *lobe set*
(the union over the batch of each sample's ``lobe_leds`` brightest LEDs) and ``sparse_leds``
LEDs drawn uniformly from the rest; the drawn LEDs' squared errors are weighted by
``(L - |lobe set|) / sparse_leds``, so the specular term is an unbiased estimate of the dense
sum (:func:`output_columns`).

**Latent distillation** (``loss.latent_weight > 0``, or the first ``loss.distill_steps`` steps
alone): each decoder's latent is pulled towards the AE encoder's latent of the true (noise-free)
lumitexel (or of the true parameters, for a parameter-encoder AE),
``latent_weight * mean_j ((z_a,j - z*_j) / sigma_j)^2`` with sigma the per-dimension spread of
z* (Pr(a)-weighted like Eq. 3).  **Load balance** (``loss.balance > 0``): ``balance * (n
sum_a mean(Pr(a))^2 - 1)``, zero when the batch spreads evenly over the experts.
"""

from __future__ import annotations

import torch


def eq3_terms(y, diffuse, log_specular, n_groups: int):
    """Per-row squared errors ``(||d_hat - d||^2, ||s_hat - log1p s||^2)`` over the last axis."""
    ld = ((y[..., :n_groups] - diffuse) ** 2).sum(-1)
    ls = ((y[..., n_groups:] - log_specular) ** 2).sum(-1)
    return ld, ls


def output_columns(specular, n_groups: int, lobe_leds: int, sparse_leds: int, gen: torch.Generator):
    """The outputs a sparse step computes: ``(columns (C,), leds (C - G,), weights (C - G,))``.

    ``columns`` index the latent transform's G + L outputs (the G groups first), ``leds`` the
    specular LEDs among them, ``weights`` their multipliers in the specular sum (1 for the
    lobe set, ``(L - |lobe|) / m`` for the m uniformly drawn others).  ``specular``: (N, L).
    """
    N, L = specular.shape
    dev = specular.device
    k = max(0, min(int(lobe_leds), L))
    lobe = torch.unique(specular.topk(k, dim=1).indices) if k else torch.zeros(0, dtype=torch.int64, device=dev)
    rest_mask = torch.ones(L, dtype=torch.bool, device=dev)
    rest_mask[lobe] = False
    rest = rest_mask.nonzero()[:, 0]
    m = min(int(sparse_leds), int(rest.numel()))
    pick = rest[torch.randperm(int(rest.numel()), generator=gen, device=dev)[:m]]
    leds = torch.cat([lobe, pick])
    weights = torch.cat([torch.ones(lobe.numel(), device=dev),
                         torch.full((m,), float(rest.numel()) / max(m, 1), device=dev)])
    columns = torch.cat([torch.arange(n_groups, device=dev), n_groups + leds])
    return columns, leds, weights


def sparse_terms(y, diffuse, log_specular_sel, weights, n_groups: int):
    """:func:`eq3_terms` on the sparse outputs ``y`` (..., G + C) of :func:`output_columns`."""
    ld = ((y[..., :n_groups] - diffuse) ** 2).sum(-1)
    ls = (weights * (y[..., n_groups:] - log_specular_sel) ** 2).sum(-1)
    return ld, ls


def moe_loss(model, x, diffuse, specular, loss_cfg, sparse=None, z_target=None, z_scale=None, eq3: bool = True):
    """Pr(a)-weighted Eq. 3 of a batch: ``(loss, parts)``; parts has d / s terms (batch means).

    ``x``: (N, in) normalised network input; labels ``diffuse`` (N, G), ``specular`` (N, L).
    ``loss_cfg.mode == "exact"`` sends every decoder's latent through the latent
    transform; ``"topk"`` only the ``top_k`` most probable ones per sample, with their
    probabilities renormalised to sum to 1 (a cheaper approximation).  ``sparse``: the
    ``(columns, leds, weights)`` of :func:`output_columns` for sparse outputs; ``z_target``
    (N, D) and ``z_scale`` (D,): the latent-distillation target (with ``loss_cfg.latent_weight``).
    ``eq3=False``: the latent term alone (weight 1), no latent transform (pure distillation).
    """
    G = model.arch.n_groups
    pr = model.gate(x)  # (N, n)
    z = model.decode(x)  # (n, N, D)
    if not eq3:  # every decoder, Pr(a)-weighted: without the latent transform that is cheap
        lz = (((z - z_target[None]) / z_scale) ** 2).mean(-1)
        loss = (pr.T * lz).sum(0).mean()
        parts = {"loss_z": float((pr.T * lz).detach().sum(0).mean()), "loss_d": float("nan"), "loss_s": float("nan")}
        return _balanced(loss, pr, loss_cfg, parts)
    if loss_cfg.mode == "exact" or pr.shape[1] == 1:
        zsel, w = z, pr.T  # (n, N, D), (n, N)
    else:
        k = min(int(loss_cfg.top_k), pr.shape[1])
        top, idx = pr.topk(k, dim=1)  # (N, k)
        w = (top / top.sum(dim=1, keepdim=True).clamp(min=1e-12)).T  # (k, N)
        zt = z.permute(1, 0, 2)  # (N, n, D)
        zsel = zt.gather(1, idx[..., None].expand(-1, -1, zt.shape[-1])).permute(1, 0, 2)  # (k, N, D)
    if sparse is None:
        y = model.transform(zsel)
        ld, ls = eq3_terms(y, diffuse[None], torch.log1p(specular)[None], G)
    else:
        columns, leds, weights = sparse
        y = model.transform(zsel, columns)
        ld, ls = sparse_terms(y, diffuse[None], torch.log1p(specular[:, leds])[None], weights, G)
    per = loss_cfg.lambda_d * ld + loss_cfg.lambda_s * ls
    parts = {}
    if z_target is not None and loss_cfg.latent_weight > 0:
        lz = (((zsel - z_target[None]) / z_scale) ** 2).mean(-1)
        per = per + loss_cfg.latent_weight * lz
        parts["loss_z"] = float((w * lz).detach().sum(0).mean())
    loss = (w * per).sum(0).mean()
    with torch.no_grad():
        parts.update({"loss_d": float((w * ld).sum(0).mean()), "loss_s": float((w * ls).sum(0).mean())})
    return _balanced(loss, pr, loss_cfg, parts)


def _balanced(loss, pr, loss_cfg, parts):
    """Add the load-balance term ``balance * (n sum_a mean(Pr(a))^2 - 1)`` (0 for an even spread)."""
    if loss_cfg.balance > 0 and pr.shape[1] > 1:
        load = pr.mean(0)
        lb = pr.shape[1] * (load ** 2).sum() - 1
        loss = loss + loss_cfg.balance * lb
        parts["loss_balance"] = float(lb.detach())
    return loss, parts


def ae_loss(ae, inputs, diffuse, specular, loss_cfg, sparse=None):
    """Eq. 3 for the autoencoder's reconstruction: ``(loss, parts)``.

    ``inputs``: the full lumitexels, or the parameter features of a parameter-encoder AE.
    """
    if sparse is None:
        y = ae(inputs)
        ld, ls = eq3_terms(y, diffuse, torch.log1p(specular), ae.arch.n_groups)
    else:
        columns, leds, weights = sparse
        y = ae(inputs, columns)
        ld, ls = sparse_terms(y, diffuse, torch.log1p(specular[:, leds]), weights, ae.arch.n_groups)
    loss = (loss_cfg.lambda_d * ld + loss_cfg.lambda_s * ls).mean()
    return loss, {"loss_d": float(ld.detach().mean()), "loss_s": float(ls.detach().mean())}
