"""Render an SVBRDF through a device: per camera pixel, or at texel centres.

Per camera pixel (:func:`render_camera`): the ray from the camera centre through
the pixel centre (:meth:`Camera.unproject_rays`, lens distortion included) is
intersected with the sample plane z = 0; pixels whose hit lies outside the
sample region (or on a masked texel) stay black.  The maps are looked up
bilinearly at the hit (texel centres of docs/design.md section 2:
``x = -W/2 + (j + 0.5) W/R``, ``y = H/2 - (i + 0.5) H/R``), and the unit
diffuse and specular lumitexels at the hit, seen from the camera centre (the
values of the shared :func:`svbrdf_tool.physics.lumitexel_basis`), are summed
against the pattern weights by :func:`svbrdf_tool.physics.patterned.pattern_basis`
(float32 per LED, without forming the lumitexels).  Per pattern ``k`` and
colour channel ``c``::

    B_kc = sum_l P_k(l) I_lc (rho_d,c diffuse_l + rho_s,c specular_l)

in device units (the network's gray view is the mean over c).  The LED
intensity enters per channel here (the basis is evaluated with unit
intensity), so coloured LEDs are handled exactly.

Bilinear lookup details: the four neighbouring texels are weighted by the
bilinear weights times their mask; tangents are sign-aligned to the nearest
texel's before blending (``t`` and ``-t`` are the same anisotropic lobe);
normals and tangents are re-normalised (and re-orthogonalised) by the physics.

Work is streamed in chunks of pixels (default 256 pixels x all LEDs), so
memory is bounded by the chunk (the kernel's work arrays are ~3 MB whatever
the chunk); with ``workers > 1`` a process pool (one thread each) renders
chunks in parallel.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace

import numpy as np

from .._pools import blas_single_threaded, sigint_blocked, single_threaded_children, worker_signals
from ..device import Device
from ..errors import MismatchError
from ..physics import Rig, shading_frame
from ..physics.patterned import pattern_basis
from ..progress import Progress
from ..svbrdf import SVBRDF

#: Pixels (or texels) per chunk, the unit of work of a process (the kernel runs in cache-sized blocks inside;
#: 256 pixels x 12,288 LEDs runs at ~94 % of the kernel's large-chunk speed here).
DEFAULT_CHUNK = 256
#: Relative tolerance on the SVBRDF's sample size against the device's.
SAMPLE_SIZE_RTOL = 1e-4


def default_workers() -> int:
    """Processes to render with: the CPUs this process may use (at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


# ---------------------------------------------------------------- geometry
@dataclass(frozen=True)
class CameraHits:
    """Camera pixels that see the sample.

    Attributes
    ----------
    pixel_index : (M,) int64
        Row-major pixel indices ``v * width + u`` of the pixels whose ray hits the sample.
    points_mm : (M, 3) float64
        The hit points on z = 0, world frame, mm.
    width, height : int
        Camera image size.
    """

    pixel_index: np.ndarray
    points_mm: np.ndarray
    width: int
    height: int

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels that see the sample."""
        m = np.zeros(self.width * self.height, bool)
        m[self.pixel_index] = True
        return m.reshape(self.height, self.width)


def camera_hits(device: Device) -> CameraHits:
    """Intersect every pixel's ray with the plane z = 0 and keep the hits inside the sample region."""
    cam = device.camera
    W, H = (float(v) for v in device.sample_size_mm)
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    rays = cam.unproject_rays(np.stack([u, v], -1).reshape(-1, 2).astype(np.float64))
    c = cam.centre_mm
    dz = rays[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz < -1e-12, -c[2] / dz, -1.0)
    p = c[None, :] + t[:, None] * rays
    inside = (t > 0) & (np.abs(p[:, 0]) <= W / 2) & (np.abs(p[:, 1]) <= H / 2)
    idx = np.flatnonzero(inside)
    pts = p[idx]
    pts[:, 2] = 0.0
    return CameraHits(pixel_index=idx.astype(np.int64), points_mm=pts, width=cam.width, height=cam.height)


def check_sample_size(svbrdf: SVBRDF, device: Device) -> None:
    """The maps must cover the device's sample region (MismatchError otherwise)."""
    a = np.asarray(svbrdf.sample_size_mm, float)
    b = np.asarray(device.sample_size_mm, float)
    if a.shape != b.shape or np.any(np.abs(a - b) > SAMPLE_SIZE_RTOL * np.abs(b)):
        raise MismatchError(
            f"the SVBRDF covers {a[0]:g} x {a[1]:g} mm but device '{device.name}' has a "
            f"{b[0]:g} x {b[1]:g} mm sample region"
        )


# ------------------------------------------------------------ map lookups
@dataclass
class SurfacePoints:
    """SVBRDF parameters at surface points, the inputs of the physics (float32).

    positions_mm (N, 3); normal, tangent (N, 3); ax, ay (N,); rho_d, rho_s (N, 3).
    """

    positions_mm: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    rho_d: np.ndarray
    rho_s: np.ndarray

    def __len__(self) -> int:
        return int(self.positions_mm.shape[0])

    def take(self, sl) -> "SurfacePoints":
        return SurfacePoints(**{k: getattr(self, k)[sl] for k in self.__dataclass_fields__})


class MapSampler:
    """Bilinear lookup of an SVBRDF's maps at points of the sample plane (see the module docstring)."""

    def __init__(self, svbrdf: SVBRDF, sample_size_mm):
        self.R = svbrdf.resolution
        self.W, self.H = (float(v) for v in sample_size_mm)
        R = self.R
        flat = lambda a, c: np.asarray(a, np.float32).reshape(R * R, c)
        self.rho_d = flat(svbrdf.diffuse_albedo, 3)
        self.rho_s = flat(svbrdf.specular_albedo, 3)
        self.normal = flat(svbrdf.normal, 3)
        self.tangent = flat(svbrdf.tangent, 3)
        self.rough = flat(svbrdf.roughness, 2)
        self.mask = np.asarray(svbrdf.mask, bool).reshape(R * R)

    def __call__(self, points_mm: np.ndarray) -> tuple[SurfacePoints, np.ndarray]:
        """Parameters at ``points_mm`` (N, 3) and a (N,) bool of the points on valid texels."""
        R = self.R
        x, y = points_mm[:, 0], points_mm[:, 1]
        fj = np.clip((x + self.W / 2) * (R / self.W) - 0.5, 0, R - 1)
        fi = np.clip((self.H / 2 - y) * (R / self.H) - 0.5, 0, R - 1)
        j0 = np.minimum(np.floor(fj).astype(np.int64), R - 1)
        i0 = np.minimum(np.floor(fi).astype(np.int64), R - 1)
        j1, i1 = np.minimum(j0 + 1, R - 1), np.minimum(i0 + 1, R - 1)
        wj, wi = (fj - j0).astype(np.float32), (fi - i0).astype(np.float32)
        corners = [i0 * R + j0, i0 * R + j1, i1 * R + j0, i1 * R + j1]
        weights = [(1 - wi) * (1 - wj), (1 - wi) * wj, wi * (1 - wj), wi * wj]
        nearest = np.where(wi < 0.5, np.where(wj < 0.5, corners[0], corners[1]), np.where(wj < 0.5, corners[2], corners[3]))
        valid = self.mask[nearest]
        weights = [w * self.mask[c] for w, c in zip(weights, corners)]
        total = np.maximum(weights[0] + weights[1] + weights[2] + weights[3], 1e-12)
        weights = [w / total for w in weights]
        t_ref = self.tangent[nearest]

        def blend(a, align=False):
            out = np.zeros((len(x),) + a.shape[1:], np.float32)
            for c, w in zip(corners, weights):
                v = a[c]
                if align:
                    v = np.where(np.sum(v * t_ref, -1, keepdims=True) < 0, -v, v)
                out += (w[:, None] if v.ndim == 2 else w) * v
            return out

        rough = blend(self.rough)
        pts = SurfacePoints(
            positions_mm=np.asarray(points_mm, np.float32),
            normal=blend(self.normal),
            tangent=blend(self.tangent, align=True),
            ax=np.ascontiguousarray(rough[:, 0]),
            ay=np.ascontiguousarray(rough[:, 1]),
            rho_d=blend(self.rho_d),
            rho_s=blend(self.rho_s),
        )
        return pts, valid


def texel_points(svbrdf: SVBRDF, device: Device) -> SurfacePoints:
    """The SVBRDF's own texels as surface points (texel centres of the device's sample region)."""
    R = svbrdf.resolution
    f = lambda a, c: np.asarray(a, np.float32).reshape(R * R, c)
    rough = f(svbrdf.roughness, 2)
    return SurfacePoints(
        positions_mm=device.texel_positions_mm(R).astype(np.float32),
        normal=f(svbrdf.normal, 3),
        tangent=f(svbrdf.tangent, 3),
        ax=np.ascontiguousarray(rough[:, 0]),
        ay=np.ascontiguousarray(rough[:, 1]),
        rho_d=f(svbrdf.diffuse_albedo, 3),
        rho_s=f(svbrdf.specular_albedo, 3),
    )


# ------------------------------------------------------------------ shading
def pattern_weights(device: Device, patterns: np.ndarray) -> np.ndarray:
    """(L, K*3) float32: column ``3k + c`` holds ``P_k(l) I_lc``, the pattern times the LED's channel intensity."""
    P = np.asarray(patterns, np.float32)
    if P.ndim == 1:
        P = P[None, :]
    if P.shape[1] != device.n_leds:
        raise MismatchError(f"patterns have {P.shape[1]} columns but device '{device.name}' has {device.n_leds} LEDs")
    I = np.asarray(device.led_intensity, np.float32)
    return np.ascontiguousarray((P.T[:, :, None] * I[:, None, :]).reshape(device.n_leds, -1))


def unit_rig(device: Device) -> Rig:
    """The device's :class:`Rig` with unit LED intensity (intensity is applied per channel by the weights)."""
    rig = Rig.from_device(device, dtype=np.float32)
    return replace(rig, led_intensity=np.ones(device.n_leds, np.float32))


def subset_rig(rig: Rig, leds: np.ndarray) -> Rig:
    """The rig restricted to the LEDs ``leds`` (indices)."""
    return replace(
        rig,
        led_positions_mm=np.ascontiguousarray(rig.led_positions_mm[leds]),
        led_normals=np.ascontiguousarray(rig.led_normals[leds]),
        led_intensity=np.ascontiguousarray(rig.led_intensity[leds]),
        group_matrix=np.ascontiguousarray(rig.group_matrix[leds]),
    )


def shade(rig: Rig, weights: np.ndarray, pts: SurfacePoints) -> np.ndarray:
    """RGB measurements (N, K, 3) float32 of surface points under the weighted patterns (device units).

    ``weights`` (L, K*3) from :func:`pattern_weights`; the shading frame is the
    shared :func:`~svbrdf_tool.physics.shading_frame` of the (re-normalised)
    normal and tangent, in float64.
    """
    n = len(pts)
    k = weights.shape[1] // 3
    t, b, nrm = shading_frame(np.asarray(pts.normal, np.float64), np.asarray(pts.tangent, np.float64))
    d, sp = pattern_basis(rig, pts.positions_mm, np.stack([t, b, nrm], -1), pts.ax, pts.ay, weights)
    d, sp = d.reshape(n, k, 3), sp.reshape(n, k, 3)
    return (pts.rho_d[:, None, :] * d + pts.rho_s[:, None, :] * sp).astype(np.float32)


# --------------------------------------------------------------- execution
_WORKER: dict = {}


def _init_worker(rig, weights):
    worker_signals()  # Ctrl-C is handled by the parent (cancels, cleans up)
    _WORKER["rig"] = rig
    _WORKER["weights"] = weights


def _shade_chunk(pts: SurfacePoints) -> np.ndarray:
    return shade(_WORKER["rig"], _WORKER["weights"], pts)


def shade_points(
    pts: SurfacePoints,
    device: Device,
    patterns: np.ndarray,
    workers: int = 1,
    chunk: int = DEFAULT_CHUNK,
    progress: bool = False,
    desc: str = "rendering",
    unit: str = "px",
) -> np.ndarray:
    """Measurements (N, K, 3) float32 of ``pts`` under ``patterns`` (K, L) on ``device``, chunked.

    ``workers > 1`` renders chunks in a process pool (spawned, one BLAS thread
    each); at most ``2 * workers`` chunks are in flight, so memory stays bounded.
    """
    rig = unit_rig(device)
    weights = pattern_weights(device, patterns)
    n, k = len(pts), weights.shape[1] // 3
    out = np.zeros((n, k, 3), np.float32)
    active = np.flatnonzero(np.any(weights != 0, axis=1))
    if active.size == 0:
        return out
    if active.size < device.n_leds:  # LEDs off in every pattern contribute exactly 0: skip them
        rig = subset_rig(rig, active)
        weights = np.ascontiguousarray(weights[active])
    chunk = max(1, int(chunk))
    starts = list(range(0, n, chunk))
    with Progress(n, desc, unit=unit, enabled=progress) as bar:
        if workers <= 1 or len(starts) <= 1:
            with blas_single_threaded():  # as the pool's workers: the same values whatever ``workers``
                for s in starts:
                    out[s : s + chunk] = shade(rig, weights, pts.take(slice(s, s + chunk)))
                    bar.update(min(chunk, n - s))
            return out
        with single_threaded_children():  # spawned on demand while submitting: keep the settings meanwhile
            ex = ProcessPoolExecutor(max_workers=int(workers), mp_context=mp.get_context("spawn"),
                                     initializer=_init_worker, initargs=(rig, weights))
            try:
                pending = {}
                queue = iter(starts)
                with sigint_blocked():  # the workers start in these submits (svbrdf_tool._pools)
                    for s in queue:
                        pending[ex.submit(_shade_chunk, pts.take(slice(s, s + chunk)))] = s
                        if len(pending) >= 2 * workers:
                            break
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        s = pending.pop(f)
                        out[s : s + chunk] = f.result()
                        bar.update(min(chunk, n - s))
                        nxt = next(queue, None)
                        if nxt is not None:
                            pending[ex.submit(_shade_chunk, pts.take(slice(nxt, nxt + chunk)))] = nxt
            except BaseException:
                ex.shutdown(wait=True, cancel_futures=True)
                raise
            ex.shutdown(wait=True)
    return out


# ------------------------------------------------------------------ renders
@dataclass
class CameraRender:
    """A rendered camera view.

    Attributes
    ----------
    images : (K, H, W, 3) float32
        Device units per pattern (0 where the pixel does not see a valid texel).
    mask : (H, W) bool
        Pixels that see a valid texel of the sample.
    """

    images: np.ndarray
    mask: np.ndarray


def render_camera(
    svbrdf: SVBRDF,
    device: Device,
    patterns: np.ndarray,
    workers: int = 1,
    chunk: int = DEFAULT_CHUNK,
    progress: bool = False,
    out: np.ndarray | None = None,
) -> CameraRender:
    """Render ``svbrdf`` in the camera view of ``device`` under each row of ``patterns`` (K, L).

    Returns device units, no noise, no exposure (see the module docstring).
    ``out`` may be a preallocated (K, H, W, 3) float32 array (e.g. a memmap).
    """
    check_sample_size(svbrdf, device)
    P = np.asarray(patterns, np.float32)
    P = P[None, :] if P.ndim == 1 else P
    hits = camera_hits(device)
    pts, valid = MapSampler(svbrdf, device.sample_size_mm)(hits.points_mm)
    keep = np.flatnonzero(valid)
    values = shade_points(pts.take(keep), device, P, workers=workers, chunk=chunk, progress=progress)
    H, W = device.camera.height, device.camera.width
    K = P.shape[0]
    if out is None:
        out = np.zeros((K, H, W, 3), np.float32)
    else:
        out[...] = 0
    flat = out.reshape(K, H * W, 3)
    pix = hits.pixel_index[keep]
    for k in range(K):
        flat[k, pix] = values[:, k]
    mask = np.zeros(H * W, bool)
    mask[pix] = True
    return CameraRender(images=out, mask=mask.reshape(H, W))


def render_texel_measurements(
    svbrdf: SVBRDF, device: Device, patterns: np.ndarray, workers: int = 1, chunk: int = DEFAULT_CHUNK,
    progress: bool = False,
) -> np.ndarray:
    """Measurements at the SVBRDF's texel centres: (R*R, K, 3) float32, device units, row-major texels.

    What an ideal ingestion of a noise-free scan should return (no camera, no
    resampling); texels outside the SVBRDF's mask are 0.
    """
    check_sample_size(svbrdf, device)
    P = np.asarray(patterns, np.float32)
    P = P[None, :] if P.ndim == 1 else P
    pts = texel_points(svbrdf, device)
    keep = np.flatnonzero(np.asarray(svbrdf.mask, bool).ravel())
    out = np.zeros((len(pts), P.shape[0], 3), np.float32)
    out[keep] = shade_points(pts.take(keep), device, P, workers=workers, chunk=chunk, progress=progress,
                             desc="texels", unit="texels")
    return out
