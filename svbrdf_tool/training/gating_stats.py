"""Gating statistics on the validation set (data for the reconstruction's gating pictures).

Written into the run directory by the trainer:

``gating_stats.npz``
    ``expert`` (V,) int64 -- top-1 expert of each validation sample;
    ``gate`` (V,) float32 -- that expert's probability Pr(a);
    ``probabilities`` (V, n) float32 -- Pr(a) for every expert;
    ``counts`` (n,) int64 -- validation samples per expert;
    ``mean_full`` (n, L), ``mean_diffuse`` (n, G), ``mean_specular`` (n, L) float32 --
    mean lumitexels (label, device units) of the samples routed to each expert (zeros
    where an expert got none);
    ``mean_params`` (n, 6) float32 -- mean (ax, ay, rho_d, rho_s, normal z, max/min
    alpha ratio) per expert;
    ``hist_edges`` (B + 1,), ``hist_counts`` (B,) -- histogram of ``gate`` over [0, 1].
``gating_stats.json``
    the same counts, used-expert count, histogram and per-expert mean parameters as
    JSON.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .checkpoint import write_json_atomic

HIST_BINS = 20


@torch.no_grad()
def gating_statistics(model, val, out_dir=None) -> dict:
    """Route the validation set (eval mode, its fixed noise) and summarise per expert."""
    model.eval()
    n = model.arch.n_experts
    noise_m = val.noise(model.arch.n_patterns)
    noise_p = val.noise(3) if model.arch.use_position else None
    experts, gates, probs = [], [], []
    sums_full = sums_d = sums_s = None
    P = val.params
    for s, b in val.chunks(256):
        m = model.patterns(b.full) * noise_m[s:s + len(b)]
        pos = b.position_mm * noise_p[s:s + len(b)] if noise_p is not None else None
        pr = model.gate(model.normalise(m, pos))
        g, e = pr.max(dim=1)
        experts.append(e)
        gates.append(g)
        probs.append(pr)
        onehot = torch.nn.functional.one_hot(e, n).to(b.full.dtype).T  # (n, chunk)
        add = lambda acc, v: onehot @ v if acc is None else acc + onehot @ v
        sums_full, sums_d, sums_s = add(sums_full, b.full), add(sums_d, b.diffuse), add(sums_s, b.specular)
    expert = torch.cat(experts).cpu().numpy().astype(np.int64)
    gate = torch.cat(gates).cpu().numpy().astype(np.float32)
    counts = np.bincount(expert, minlength=n).astype(np.int64)
    div = np.maximum(counts, 1)[:, None].astype(np.float32)
    ax, ay = P.ax.cpu().numpy(), P.ay.cpu().numpy()
    params = np.stack([ax, ay, P.rho_d.cpu().numpy(), P.rho_s.cpu().numpy(), P.normal[:, 2].cpu().numpy(),
                       np.maximum(ax, ay) / np.minimum(ax, ay)], 1)
    mean_params = np.zeros((n, params.shape[1]), np.float32)
    for a in range(n):
        if counts[a]:
            mean_params[a] = params[expert == a].mean(0)
    hist_counts, hist_edges = np.histogram(gate, bins=HIST_BINS, range=(0.0, 1.0))
    out = {
        "expert": expert, "gate": gate, "probabilities": torch.cat(probs).cpu().numpy().astype(np.float32),
        "counts": counts,
        "mean_full": (sums_full.cpu().numpy() / div).astype(np.float32),
        "mean_diffuse": (sums_d.cpu().numpy() / div).astype(np.float32),
        "mean_specular": (sums_s.cpu().numpy() / div).astype(np.float32),
        "mean_params": mean_params, "hist_edges": hist_edges.astype(np.float32), "hist_counts": hist_counts,
    }
    summary = {
        "n_val": int(expert.size), "n_experts": n, "counts": counts.tolist(),
        "used_experts": int((counts > 0).sum()),
        "gate_mean": float(gate.mean()), "gate_median": float(np.median(gate)),
        "histogram": {"edges": [round(float(v), 4) for v in hist_edges], "counts": hist_counts.tolist()},
        "mean_params_columns": ["ax", "ay", "rho_d", "rho_s", "normal_z", "alpha_ratio"],
        "mean_params": [[round(float(v), 5) for v in row] for row in mean_params],
    }
    if out_dir is not None:
        out_dir = Path(out_dir)
        np.savez(out_dir / "gating_stats.npz", **out)
        write_json_atomic(out_dir / "gating_stats.json", summary)
    return {**summary, "arrays": out}
