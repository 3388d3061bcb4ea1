"""PCA lighting patterns: the fixed-pattern baseline, made physical.

The principal components of synthetic full lumitexels (centred, from the training
distribution) are signed; each of the first ``K / 2`` is split into two physical
patterns ``P+ = max(v, 0) / max|v|`` and ``P- = max(-v, 0) / max|v|`` (docs/design.md
section 3's split), quantised to 8 bits.  ``B+ - B-`` is then proportional to the
projection on the component.  Returns float32 (K, L) in [0, 1].
"""

from __future__ import annotations

import numpy as np
import torch

from ..patterns import quantize

N_PCA_SAMPLES = 4096


@torch.no_grad()
def pca_patterns(sampler, n_patterns: int, gen: torch.Generator, n_samples: int = N_PCA_SAMPLES) -> np.ndarray:
    """``n_patterns`` (even) physical PCA patterns (K, L) from ``n_samples`` synthetic lumitexels."""
    if n_patterns % 2:
        raise ValueError("PCA patterns come in +/- pairs: n_patterns must be even")
    rows = []
    for s in range(0, n_samples, 256):
        rows.append(sampler.batch(min(256, n_samples - s), gen).full.double().cpu())
    X = torch.cat(rows)
    X = X - X.mean(0, keepdim=True)
    # right singular vectors = principal directions over LEDs.  A full SVD of 4096 x 12,288
    # takes many minutes on a small CPU; the randomised one (Halko et al.) with power
    # iterations gives the leading components to high accuracy in seconds.
    q = min(n_patterns // 2 + 10, min(X.shape))
    with torch.random.fork_rng():
        torch.manual_seed(0)
        _, _, V = torch.svd_lowrank(X, q=q, niter=6)
    comps = V[:, : n_patterns // 2].T.numpy()
    out = []
    for v in comps:
        if v.sum() < 0:  # a sign convention: the positive half carries the larger mass
            v = -v
        s = np.abs(v).max()
        out.append(np.maximum(v, 0) / s)
        out.append(np.maximum(-v, 0) / s)
    return quantize(np.stack(out))
