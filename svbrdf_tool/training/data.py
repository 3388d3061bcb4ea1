"""On-the-fly synthetic lumitexels for training, from the shared physics (torch tensors).

A training sample is one surface point of the sample plane under the device's LEDs,
drawn by the project's one random-material sampler
(:func:`svbrdf_tool.physics.sampling.random_materials`, its distribution there) with a
half-normal tilt of the normal (``normal_sigma_deg``, redrawn above ``normal_max_deg``):
biased towards +z as real near-planar samples are.

Labels are the diffuse lumitexel (LED-group means of the rho_d term, (N, G)) and the
specular lumitexel (rho_s term per LED, (N, L)); the network's input is the full
lumitexel (N, L) that the pattern layer turns into measurements.  All radiometry comes
from :func:`svbrdf_tool.physics.lumitexel_basis` on ``Rig.to_torch()``: nothing here
re-derives GGX.

Randomness comes only from the ``torch.Generator`` passed in, so a run is reproducible
from its seed and resumable from the generator state.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..physics import Rig, lumitexel_basis
from ..physics.sampling import random_materials
from .models import parameter_features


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
        self.sample_size_mm = (float(device.sample_size_mm[0]), float(device.sample_size_mm[1]))
        self.half_size_mm = torch.tensor([self.sample_size_mm[0] / 2, self.sample_size_mm[1] / 2])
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
        """``n`` random parameter sets (:func:`~svbrdf_tool.physics.sampling.random_materials`, half-normal tilt)."""
        m = random_materials(n, gen, max_tilt_deg=self.cfg.normal_max_deg, sample_size_mm=self.sample_size_mm,
                             tilt_sigma_deg=self.cfg.normal_sigma_deg, device=self.torch_device)
        return Batch(m["pos"], m["normal"], m["tangent"], m["ax"], m["ay"], m["rho_d"], m["rho_s"])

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
