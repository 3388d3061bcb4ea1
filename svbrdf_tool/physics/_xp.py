"""The few array operations where numpy and torch spell things differently.

Physics code is written once against this namespace (plus operators, which
both libraries share), so the simulator, fitting and relighting (numpy) and
training (torch) evaluate the very same formulas.  torch is not imported with this
module: a torch tensor is recognised by its module name, and torch is imported only
when one is seen.
"""

from __future__ import annotations

import numpy as np


class _Numpy:
    name = "numpy"
    pi = np.pi
    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    log1p = staticmethod(np.log1p)
    abs = staticmethod(np.abs)

    @staticmethod
    def where(cond, a, b):
        return np.where(cond, a, b)

    @staticmethod
    def pos(x):
        return np.maximum(x, 0)

    @staticmethod
    def clamp_min(x, lo):
        return np.maximum(x, lo)

    @staticmethod
    def sum(x, axis):
        # np.sum over a last axis of length 3 (every dot product here) is a slow
        # strided reduce; the explicit sequential adds give bit-identical results
        # and make lumitexel_basis ~2.4x faster on numpy.
        if axis in (-1, x.ndim - 1) and x.shape[-1] == 3:
            return x[..., 0] + x[..., 1] + x[..., 2]
        return np.sum(x, axis=axis)

    @staticmethod
    def stack(xs, axis):
        return np.stack(xs, axis=axis)

    @staticmethod
    def interp(x, xp_, fp):
        return np.interp(x, xp_, fp)

    @staticmethod
    def asarray(x, like):
        return np.asarray(x, dtype=like.dtype)


class _Torch:
    name = "torch"
    pi = float(np.pi)

    def __init__(self):
        import torch  # only when a tensor is seen: torch stays optional (the runtime has none)

        self.t = torch
        self.sqrt = torch.sqrt
        self.exp = torch.exp
        self.log1p = torch.log1p
        self.abs = torch.abs

    def where(self, cond, a, b):
        return self.t.where(cond, a, b)

    def pos(self, x):
        return x.clamp(min=0)

    def clamp_min(self, x, lo):
        return x.clamp(min=lo)

    def sum(self, x, axis):
        return x.sum(dim=axis)

    def stack(self, xs, axis):
        return self.t.stack(xs, dim=axis)

    def interp(self, x, xp_, fp):
        xp_ = self.asarray(xp_, x)
        fp = self.asarray(fp, x)
        i = self.t.searchsorted(xp_, x.detach().contiguous()).clamp(1, xp_.numel() - 1)
        x0, x1 = xp_[i - 1], xp_[i]
        w = ((x - x0) / (x1 - x0)).clamp(0, 1)
        return fp[i - 1] + w * (fp[i] - fp[i - 1])

    def asarray(self, x, like):
        if isinstance(x, self.t.Tensor):
            return x.to(dtype=like.dtype, device=like.device)
        return self.t.as_tensor(np.asarray(x), dtype=like.dtype, device=like.device)


_NP = _Numpy()
_TORCH = None


def namespace(*arrays):
    """The operation namespace for the arrays given (torch if any is a tensor)."""
    global _TORCH
    for a in arrays:
        if type(a).__module__.startswith("torch"):
            if _TORCH is None:
                _TORCH = _Torch()
            return _TORCH
    return _NP
