"""On-the-fly synthetic lumitexels for training, from the shared physics (torch tensors).

A training sample is one surface point of the sample plane under the device's LEDs:

- position: uniform over the sample region ``[-W/2, W/2] x [-H/2, H/2]``, z = 0 (mm);
- normal: polar angle from +z half-normal with ``normal_sigma_deg`` (redrawn above
  ``normal_max_deg``), azimuth uniform -- biased towards +z as real near-planar
  samples are; tangent: uniform azimuth around the normal;
- ``ax, ay``: log-uniform in [0.006, 0.503], both redrawn while both > 0.35
  (Kang et al. 2018/2019);
- ``rho_d ~ U[0, 1]``, ``rho_s ~ U[0, 10]`` (gray).

Labels are the diffuse lumitexel (LED-group means of the rho_d term, (N, G)) and the
specular lumitexel (rho_s term per LED, (N, L)); the network's input is the full
lumitexel (N, L) that the pattern layer turns into measurements.  All radiometry comes
from :func:`svbrdf_tool.physics.lumitexel_basis` on ``Rig.to_torch()``: nothing here
re-derives GGX.

Randomness comes only from the ``torch.Generator`` passed in, so a run is reproducible
from its seed and resumable from the generator state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..physics import ALPHA_MAX, ALPHA_MIN, RHO_D_MAX, RHO_S_MAX, Rig, lumitexel_basis, shading_frame
from .models import parameter_features

ALPHA_REDRAW = 0.35
"""Both alphas are redrawn while both exceed this (Kang et al.)."""


@dataclass(frozen=True)
class DataConfig:
    """How training samples are drawn."""

    normal_sigma_deg: float = 30.0
    """sigma of the half-normal polar angle of the normal from +z, degrees."""
    normal_max_deg: float = 75.0
    """Normals further than this from +z are redrawn, degrees."""
    noise: float = 0.05
    """sigma of the multiplicative Gaussian noise (mean 1) on the measurements."""
    position_noise_mm: float = 0.5
    """sigma of the additive Gaussian noise on the position input (mm; models with positions only)."""
    n_val: int = 1024
    """Size of the fixed validation set."""
    val_seed: int = 20240611
    """Seed of the validation set (the same for every run on one device, so runs compare)."""
    chunk: int = 256
    """Texels rendered at once (memory: chunk x L x 3 floats per intermediate)."""


@dataclass
class Batch:
    """One batch: parameters (N, ...) and lumitexels, torch tensors."""

    position_mm: torch.Tensor  # (N, 3)
    normal: torch.Tensor  # (N, 3) world unit
    tangent: torch.Tensor  # (N, 3) world unit, orthogonal to normal
    ax: torch.Tensor  # (N,)
    ay: torch.Tensor  # (N,)
    rho_d: torch.Tensor  # (N,)
    rho_s: torch.Tensor  # (N,)
    full: torch.Tensor | None = None  # (N, L) full lumitexel, network input
    diffuse: torch.Tensor | None = None  # (N, G) label
    specular: torch.Tensor | None = None  # (N, L) label

    def __len__(self):
        return int(self.ax.shape[0])

    def subset(self, sl) -> "Batch":
        g = lambda t: None if t is None else t[sl]
        return Batch(*(g(getattr(self, k)) for k in self.__dataclass_fields__))


def sample_alphas(n: int, gen: torch.Generator, device="cpu"):
    """``(ax, ay)`` (n,) log-uniform in [ALPHA_MIN, ALPHA_MAX], redrawn while both > 0.35."""
    lo, hi = math.log(ALPHA_MIN), math.log(ALPHA_MAX)
    draw = lambda k: torch.exp(lo + (hi - lo) * torch.rand(k, 2, generator=gen, device=device))
    a = draw(n)
    bad = (a > ALPHA_REDRAW).all(dim=1)
    while bool(bad.any()):
        a[bad] = draw(int(bad.sum()))
        bad = (a > ALPHA_REDRAW).all(dim=1)
    return a[:, 0], a[:, 1]


def sample_normals(n: int, gen: torch.Generator, sigma_deg: float, max_deg: float, device="cpu"):
    """(n, 3) unit normals, polar angle half-normal(sigma) truncated at ``max_deg``, azimuth uniform."""
    sigma, tmax = math.radians(sigma_deg), math.radians(max_deg)
    theta = (torch.randn(n, generator=gen, device=device) * sigma).abs()
    bad = theta > tmax
    while bool(bad.any()):
        theta[bad] = (torch.randn(int(bad.sum()), generator=gen, device=device) * sigma).abs()
        bad = theta > tmax
    phi = torch.rand(n, generator=gen, device=device) * (2 * math.pi)
    st = torch.sin(theta)
    return torch.stack([st * torch.cos(phi), st * torch.sin(phi), torch.cos(theta)], dim=1)


class Sampler:
    """Draws and renders training batches for one device.

    Parameters
    ----------
    device : svbrdf_tool.device.Device
    cfg : DataConfig
    torch_device : str, where tensors live (``"cpu"`` or ``"cuda"``)
    """

    def __init__(self, device, cfg: DataConfig, torch_device="cpu"):
        self.cfg = cfg
        self.torch_device = torch_device
        self.rig = Rig.from_device(device).to_torch(torch_device)
        self.half_size_mm = torch.tensor([float(device.sample_size_mm[0]) / 2, float(device.sample_size_mm[1]) / 2])
        self.n_leds = self.rig.n_leds
        self.n_groups = self.rig.n_groups
        # the group means by index_add: the dense (L, G) averaging product is 99.5 % zeros
        self.group_index = torch.as_tensor(device.led_groups, dtype=torch.int64, device=torch_device)
        counts = torch.bincount(self.group_index, minlength=self.n_groups).to(torch.float32)
        self.group_scale = 1.0 / counts
        self._render_chunk = self._render_chunk_eager

    def group_means(self, per_led):
        """(N, L) per-LED values -> (N, G) means over the device's LED groups."""
        out = torch.zeros(per_led.shape[0], self.n_groups, dtype=per_led.dtype, device=per_led.device)
        return out.index_add_(1, self.group_index, per_led) * self.group_scale.to(per_led.dtype)

    def _render_chunk_eager(self, pos, normal, tangent, ax, ay, rho_d, rho_s):
        dif, spe = lumitexel_basis(self.rig, pos, normal, tangent, ax, ay)
        dif = rho_d[:, None] * dif
        spe = rho_s[:, None] * spe
        return dif + spe, dif, spe

    def features(self, b: "Batch"):
        """(N, 13) :func:`~svbrdf_tool.training.models.parameter_features` of a batch."""
        return parameter_features(b.position_mm, b.normal, b.tangent, b.ax, b.ay, b.rho_d, b.rho_s,
                                  self.half_size_mm.to(b.position_mm.device))

    def compile(self) -> None:
        """Render through ``torch.compile`` (fused elementwise kernels; ~5x faster here at 12,288 LEDs).

        Compiles once per batch shape (~20 s each on this CPU); falls back to eager
        rendering if compilation fails.
        """
        compiled = torch.compile(self._render_chunk_eager, dynamic=False)

        def guarded(*args):
            try:
                return compiled(*args)
            except Exception as e:  # no compiler toolchain, unsupported backend, ...
                import sys

                print(f"warning: torch.compile of the synthesis failed ({type(e).__name__}); rendering eagerly",
                      file=sys.stderr)
                self._render_chunk = self._render_chunk_eager
                return self._render_chunk_eager(*args)

        self._render_chunk = guarded

    def sample_parameters(self, n: int, gen: torch.Generator) -> Batch:
        d = self.torch_device
        xy = (torch.rand(n, 2, generator=gen, device=d) * 2 - 1) * self.half_size_mm.to(d)
        pos = torch.cat([xy, torch.zeros(n, 1, device=d)], dim=1)
        normal = sample_normals(n, gen, self.cfg.normal_sigma_deg, self.cfg.normal_max_deg, d)
        guess = torch.randn(n, 3, generator=gen, device=d)  # isotropic: its projection has uniform azimuth
        t, _, nrm = shading_frame(normal, guess)
        ax, ay = sample_alphas(n, gen, d)
        rho_d = torch.rand(n, generator=gen, device=d) * RHO_D_MAX
        rho_s = torch.rand(n, generator=gen, device=d) * RHO_S_MAX
        return Batch(pos, nrm, t, ax, ay, rho_d, rho_s)

    @torch.no_grad()
    def render(self, b: Batch) -> Batch:
        """Fill ``full``, ``diffuse`` and ``specular`` from the shared physics, in chunks."""
        fulls, diffs, specs = [], [], []
        for s in range(0, len(b), self.cfg.chunk):
            c = b.subset(slice(s, s + self.cfg.chunk))
            full, dif, spe = self._render_chunk(c.position_mm, c.normal, c.tangent, c.ax, c.ay, c.rho_d, c.rho_s)
            fulls.append(full)
            diffs.append(self.group_means(dif))  # outside torch.compile: its index_add corrupted the heap here
            specs.append(spe)
        b.full, b.diffuse, b.specular = torch.cat(fulls), torch.cat(diffs), torch.cat(specs)
        return b

    def batch(self, n: int, gen: torch.Generator) -> Batch:
        return self.render(self.sample_parameters(n, gen))

    def noise(self, shape, gen: torch.Generator):
        """Multiplicative noise factors ``1 + sigma * N(0, 1)``."""
        return 1 + self.cfg.noise * torch.randn(*shape, generator=gen, device=self.torch_device)

    def position_noise(self, n: int, gen: torch.Generator):
        """(n, 3) additive position noise, mm (z stays 0: the sample plane)."""
        e = self.cfg.position_noise_mm * torch.randn(n, 3, generator=gen, device=self.torch_device)
        e[:, 2] = 0
        return e


class ValidationSet:
    """A fixed, seeded set of ``n_val`` samples (parameters kept, lumitexels rendered once).

    The same seed gives the same set for every run on a device, so validation losses of
    different runs (MoE, LDAE, PCA, ...) are comparable.  The measurement noise is fixed
    too: :meth:`noise` returns the same factors for a given pattern count.
    """

    def __init__(self, sampler: Sampler, keep_lumitexels: bool = True):
        self.sampler = sampler
        gen = torch.Generator(device=sampler.torch_device).manual_seed(sampler.cfg.val_seed)
        self.params = sampler.sample_parameters(sampler.cfg.n_val, gen)
        self.keep = keep_lumitexels
        self._rendered = sampler.render(self.params) if keep_lumitexels else None

    def __len__(self):
        return len(self.params)

    def chunks(self, size: int):
        """Yield rendered sub-batches of at most ``size`` samples."""
        for s in range(0, len(self), size):
            if self._rendered is not None:
                yield s, self._rendered.subset(slice(s, s + size))
            else:
                yield s, self.sampler.render(self.params.subset(slice(s, s + size)))

    def noise(self, width: int):
        gen = torch.Generator(device=self.sampler.torch_device).manual_seed(self.sampler.cfg.val_seed + width)
        return self.sampler.noise((len(self), width), gen)

    def position_noise(self):
        gen = torch.Generator(device=self.sampler.torch_device).manual_seed(self.sampler.cfg.val_seed + 3)
        return self.sampler.position_noise(len(self), gen)
