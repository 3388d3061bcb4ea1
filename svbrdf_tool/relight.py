"""Relighting and photo validation (the paper's validation figure; docs/simulator.md).

:func:`relight` renders an SVBRDF maps folder (a reconstruction, or a simulator's
ground truth) through a device into the camera view under one lighting pattern,
with the simulator's renderer (:func:`svbrdf_tool.simulate.render_camera`: the
same shared physics, no noise).  Units:

- ``"device"`` (default): device units per pixel, ``B_c = sum_l P(l) m_c(l)``,
  i.e. what a calibrated, HDR-merged photo shows after the radiometry of
  ingestion (``scale * color_matrix @ (x / flat_field)``);
- ``"camera"``: camera values per second of exposure (the inverse radiometry,
  :func:`svbrdf_tool.capture.from_device_units`), times ``exposure_s`` if
  given: what a noise-free, unclipped frame at that exposure would hold.

:func:`validate` compares the relit image with a captured photo of a scan: the
capture's exposure bracket is HDR-merged and converted to device units with the
ingestion code (:mod:`svbrdf_tool.capture`), the reconstruction is relit under
the same pattern, and both are compared on the pixels that see a valid texel and
are not clipped in every frame:

- tone mapping: ``T(v) = srgb_encode(clip(v / s, 0, 1))`` with one scale ``s``
  for both images, the 99.5th percentile of the photo's luminance
  ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` (linear, device units) over the
  compared pixels;
- SSIM (Wang et al. 2004: Gaussian window sigma 1.5 px truncated at 11 x 11,
  K1 = 0.01, K2 = 0.03, data range 1) on the tone-mapped luminance ``T(Y)``,
  averaged over the compared pixels (pixels outside them are 0 in both images);
- PSNR (dB) on the tone-mapped RGB ``T(R, G, B)`` over the compared pixels,
  data range 1; and the linear relative RMSE ``rms(ours - photo) / mean(photo)``.

The figure is photo | ours | error, each tone-mapped with ``s``; the error panel
is ``|T(Y_ours) - T(Y_photo)|`` through a dark-to-bright colour ramp spanning
0 .. :data:`ERROR_RANGE`, with a ramp bar under it.  The numbers go to a JSON
file beside the figure (``fig.json``).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter

from .capture import load_scan, merge_capture, read_frame, to_device_units
from .capture.radiometry import from_device_units
from .capture.scan import Capture, read_frame_header, resolve_inside
from .device import Device, load_device
from .errors import InputError, MismatchError, OutputError
from .io.images import srgb_encode, write_exr, write_png8
from .patterns import load_patterns, patterns_sha256
from .safety import check_output, device_inputs, path_input, scan_folder
from .simulate import camera_hits, random_pattern, render_camera, scaled_device
from .simulate.render import default_workers
from .svbrdf import SVBRDF

UNITS = ("device", "camera")
#: Luminance weights (Rec. 709 / sRGB primaries) for the gray and the tone-mapping scale.
LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)
#: Percentile of the photo's luminance that tone-maps to white.
TONEMAP_PERCENTILE = 99.5
#: SSIM constants (Wang, Bovik, Sheikh, Simoncelli 2004).
SSIM_SIGMA_PX = 1.5
SSIM_K1, SSIM_K2 = 0.01, 0.03
#: The error panel's colour ramp spans |T(Y_ours) - T(Y_photo)| in [0, ERROR_RANGE].
ERROR_RANGE = 0.25
_RAMP = np.array([[0.0, 0.0, 0.0], [0.32, 0.07, 0.45], [0.87, 0.27, 0.30], [0.99, 0.75, 0.35], [1.0, 1.0, 0.8]])


# ----------------------------------------------------------------- metrics
def luminance(rgb: np.ndarray) -> np.ndarray:
    """``0.2126 R + 0.7152 G + 0.0722 B`` of (..., 3) linear RGB."""
    return np.asarray(rgb, np.float32) @ LUMA


def tonemap(values: np.ndarray, scale: float) -> np.ndarray:
    """``srgb_encode(clip(values / scale, 0, 1))``, float32 in [0, 1]."""
    return srgb_encode(np.asarray(values, np.float64) / max(float(scale), 1e-30)).astype(np.float32)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, data_range: float = 1.0) -> tuple[float, np.ndarray]:
    """Mean SSIM of two (H, W) images over ``mask`` (all pixels if None), and the SSIM map.

    Gaussian-weighted statistics (sigma 1.5 px, window radius 5 px), K1 = 0.01,
    K2 = 0.03 (Wang et al. 2004).

    >>> x = np.linspace(0, 1, 64 * 64).reshape(64, 64)
    >>> round(ssim(x, x)[0], 6)
    1.0
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"ssim needs two 2-D images of one shape, got {a.shape} and {b.shape}")
    f = lambda x: gaussian_filter(x, SSIM_SIGMA_PX, truncate=5 / SSIM_SIGMA_PX, mode="reflect")
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    mu_a, mu_b = f(a), f(b)
    var_a = f(a * a) - mu_a * mu_a
    var_b = f(b * b) - mu_b * mu_b
    cov = f(a * b) - mu_a * mu_b
    smap = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
    m = np.ones(a.shape, bool) if mask is None else np.asarray(mask, bool)
    return (float(smap[m].mean()) if m.any() else float("nan")), smap.astype(np.float32)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, data_range: float = 1.0) -> float:
    """PSNR in dB of ``a`` against ``b`` ((H, W) or (H, W, C)) over ``mask``; inf where they are equal."""
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    if mask is not None:
        d = d[np.asarray(mask, bool)]
    mse = float(d.mean()) if d.size else float("nan")
    return float("inf") if mse == 0 else float(10 * np.log10(data_range ** 2 / mse))


def error_colors(err01: np.ndarray) -> np.ndarray:
    """A dark-to-bright colour ramp (..., 3) of values in [0, 1] (already display-encoded)."""
    t = np.clip(err01, 0, 1) * (len(_RAMP) - 1)
    x = np.arange(len(_RAMP))
    return np.stack([np.interp(t, x, _RAMP[:, c]) for c in range(3)], -1).astype(np.float32)


# ------------------------------------------------------------------ relight
@dataclass
class RelitImage:
    """A relit camera view.

    Attributes
    ----------
    image : (H, W, 3) float32
        In ``units`` (see the module docstring); 0 where the pixel sees no valid texel.
    mask : (H, W) bool
        Pixels that see a valid texel.
    units : str
        "device" or "camera".
    exposure_s : float or None
        The exposure the camera values are for (None: per second).
    """

    image: np.ndarray
    mask: np.ndarray
    units: str
    exposure_s: float | None = None


def resolve_pattern(device: Device, pattern=None, row: int | None = None, led: int | None = None,
                    pattern_seed: int | None = None, pattern_kind: str = "uniform") -> tuple[np.ndarray, dict]:
    """One physical pattern (L,) float32 from exactly one of: a patterns file/array (+ row), an LED index, a seed.

    ``pattern_seed`` gives the seeded random pattern of :func:`svbrdf_tool.simulate.random_pattern`
    (the simulator's held-out captures record theirs).
    """
    given = sum(v is not None for v in (pattern, led, pattern_seed))
    if given != 1:
        raise InputError("give exactly one of a patterns file (with --row), an LED index (--led) or --pattern-seed")
    L = device.n_leds
    if led is not None:
        if not (0 <= int(led) < L):
            raise InputError(f"LED index {led} is outside 0..{L - 1} of device '{device.name}'")
        p = np.zeros(L, np.float32)
        p[int(led)] = 1.0
        return p, {"kind": "led", "led": int(led)}
    if pattern_seed is not None:
        return (random_pattern(int(pattern_seed), L, pattern_kind),
                {"kind": "seed", "pattern_seed": int(pattern_seed), "pattern_kind": pattern_kind})
    if isinstance(pattern, np.ndarray):
        P = np.asarray(pattern, np.float32)
        P = P[None] if P.ndim == 1 else P
        src = {"kind": "array"}
        path = None
    else:
        path = Path(os.fspath(pattern))
        P = load_patterns(path, n_leds=L)
        src = {"kind": "file", "file": str(path), "sha256": patterns_sha256(P)}
    if P.shape[1] != L:
        raise MismatchError(f"patterns have {P.shape[1]} columns but device '{device.name}' has {L} LEDs", path)
    r = 0 if row is None else int(row)
    if not (0 <= r < P.shape[0]):
        raise InputError(f"row {r} is outside 0..{P.shape[0] - 1} of the patterns", path)
    return P[r], {**src, "row": r}


def load_maps(recon_dir) -> SVBRDF:
    """An SVBRDF maps folder (reconstruction output or simulator ground truth)."""
    return SVBRDF.load(recon_dir)


def default_device_for(svbrdf: SVBRDF, maps_dir=None):
    """The device recorded with the maps, else ``builtin:lightstage-12288``.

    ``svbrdf.json`` ``device`` is ``builtin:NAME`` or a device.json path relative to
    the maps folder (the simulator's ``gt/`` records ``../device.json`` when the scan
    carries a device copy).
    """
    ref = svbrdf.meta.get("device")
    if isinstance(ref, str) and ref.startswith("builtin:"):
        return ref
    if isinstance(ref, str) and maps_dir is not None:
        path = Path(maps_dir) / ref
        if os.path.isfile(path):  # False, not OSError, for a name too long for the file system
            return path
    return "builtin:lightstage-12288"


def relight(svbrdf: SVBRDF, device: Device, pattern: np.ndarray, units: str = "device",
            exposure_s: float | None = None, camera_scale: float = 1.0, workers: int = 1,
            progress: bool = False) -> RelitImage:
    """Render ``svbrdf`` in ``device``'s camera view under one pattern (L,), without noise.

    ``camera_scale`` scales the camera resolution (as ``simulate --camera-scale``).
    """
    if units not in UNITS:
        raise InputError(f"unknown units '{units}'; valid units: {', '.join(UNITS)}")
    if exposure_s is not None and not (exposure_s > 0):
        raise InputError(f"exposure must be > 0 seconds, got {exposure_s}")
    dev = scaled_device(device, float(camera_scale))
    view = render_camera(svbrdf, dev, np.asarray(pattern, np.float32)[None], workers=workers, progress=progress)
    img = view.images[0]
    if units == "camera":
        img = from_device_units(img, dev) * np.float32(1.0 if exposure_s is None else exposure_s)
    return RelitImage(image=img, mask=view.mask, units=units, exposure_s=exposure_s if units == "camera" else None)


def write_image(path, image: np.ndarray, mask: np.ndarray | None = None) -> Path:
    """Write a relit image: ``.exr`` linear float, ``.png`` an 8-bit sRGB preview tone-mapped at the 99.5th percentile.

    Written to a temp file and renamed (no half-written file on failure).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".exr", ".png"):
        raise OutputError("output must end in .exr (linear float) or .png (sRGB preview)", path)
    if not path.parent.exists():
        raise OutputError("the output folder does not exist", path.parent)
    if path.is_dir():
        raise OutputError("is a folder; the output is an image file", path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        if suffix == ".exr":
            write_exr(tmp, image)
        else:
            sel = np.ones(image.shape[:2], bool) if mask is None else mask
            y = luminance(image)[sel]
            s = float(np.percentile(y, TONEMAP_PERCENTILE)) if y.size else 1.0
            write_png8(tmp, tonemap(image, s if s > 0 else 1.0), srgb=False)
        os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    return path


def relight_to_file(recon_dir, output, device=None, pattern=None, row=None, led=None, pattern_seed=None,
                    pattern_kind: str = "uniform", units: str = "device", exposure_s=None, camera_scale: float = 1.0,
                    workers: int | None = None, progress: bool = True) -> dict:
    """Load ``recon_dir``, relight it (:func:`relight`) and write ``output``; returns a summary dict."""
    t0 = time.perf_counter()
    sv = load_maps(recon_dir)
    device = device if device is not None else default_device_for(sv, recon_dir)
    # before anything is rendered or written: the image must stay clear of every input (svbrdf_tool.safety)
    check_output(output, [*sv.sources, path_input("patterns file", pattern), *device_inputs(device)])
    dev = load_device(device)
    p, src = resolve_pattern(dev, pattern=pattern, row=row, led=led, pattern_seed=pattern_seed,
                             pattern_kind=pattern_kind)
    res = relight(sv, dev, p, units=units, exposure_s=exposure_s, camera_scale=camera_scale,
                  workers=default_workers() if workers is None else workers, progress=progress)
    write_image(output, res.image, res.mask)
    return {
        "output": str(output),
        "device": dev.name,
        "pattern": src,
        "units": units,
        "exposure_s": res.exposure_s,
        "size": [int(res.image.shape[1]), int(res.image.shape[0])],
        "pixels_on_sample": int(res.mask.sum()),
        "max": float(res.image.max()) if res.image.size else 0.0,
        "seconds": round(time.perf_counter() - t0, 3),
    }


# ----------------------------------------------------------------- validate
def _holdout_capture(scan, index: int):
    """The held-out capture ``index`` of ``meta.holdout`` as (Capture, pattern (L,), info)."""
    hold = scan.meta.get("holdout") if isinstance(scan.meta, dict) else None
    caps = hold.get("captures") if isinstance(hold, dict) else None
    malformed = InputError("meta.holdout is malformed (needs patterns.file, patterns.sha256 and a list of captures, "
                           "each with a pattern and a list of frames, each with a file and an exposure_s)",
                           scan.manifest_path)
    if caps is None or caps == []:
        raise InputError("the scan has no held-out captures (simulate --holdout N writes them in meta.holdout)",
                         scan.manifest_path)
    if not isinstance(caps, list):
        raise malformed
    if not (0 <= index < len(caps)):
        raise InputError(f"held-out capture {index} is outside 0..{len(caps) - 1}", scan.manifest_path)
    try:
        pat_file = hold["patterns"]["file"]
        sha = hold["patterns"]["sha256"]
        cap = caps[index]
        row = int(cap["pattern"])
        frames_doc = cap["frames"]
        if not (isinstance(pat_file, str) and isinstance(sha, str) and isinstance(frames_doc, list)):
            raise TypeError
    except (KeyError, TypeError, ValueError, OverflowError):
        raise malformed from None
    P = load_patterns(resolve_inside(scan.root, pat_file, "meta.holdout.patterns.file", scan.manifest_path),
                      n_leds=scan.device.n_leds)
    if patterns_sha256(P) != sha:
        raise MismatchError("held-out patterns do not match the sha256 recorded in meta.holdout",
                            scan.root / pat_file)
    if not (0 <= row < P.shape[0]):
        raise InputError(f"meta.holdout.captures[{index}].pattern {row} is outside the held-out patterns",
                         scan.manifest_path)
    frames = []
    for j, fd in enumerate(frames_doc):
        where = f"meta.holdout.captures[{index}].frames[{j}]"
        try:
            e, rel = float(fd["exposure_s"]), fd["file"]
            if not isinstance(rel, str) or isinstance(fd["exposure_s"], bool):
                raise TypeError
        except (KeyError, TypeError, ValueError, OverflowError):
            raise malformed from None
        if not (e > 0):
            raise InputError(f"{where}.exposure_s must be > 0", scan.manifest_path)
        path = resolve_inside(scan.root, rel, where, scan.manifest_path)
        fr = read_frame_header(path, e, rel, where, scan.manifest_path)
        if (fr.width, fr.height) != (scan.device.camera.width, scan.device.camera.height):
            raise InputError(f"frame is {fr.width}x{fr.height} but the device camera is "
                             f"{scan.device.camera.width}x{scan.device.camera.height}", path)
        frames.append(fr)
    if not frames:
        raise InputError(f"meta.holdout.captures[{index}] has no frames", scan.manifest_path)
    info = {"kind": "holdout", "index": index, "pattern_row": row, "pattern_seed": cap.get("pattern_seed"),
            "pattern_kind": cap.get("pattern_kind"), "used_for_reconstruction": False}
    return Capture(index=index, pattern=row, frames=tuple(frames)), P[row], info


def _downsample(img: np.ndarray, n: int) -> np.ndarray:
    if n == 1:
        return img
    H, W = img.shape[0] // n * n, img.shape[1] // n * n
    x = img[:H, :W]
    return x.reshape(H // n, n, W // n, n, *img.shape[2:]).mean(axis=(1, 3))


def validate(recon_dir, scan_dir, capture: int | None = None, holdout: int | None = None, output=None,
             downsample: int = 1, workers: int | None = None, progress: bool = True) -> dict:
    """Compare ``recon_dir`` relit under a capture's pattern with that capture's HDR photo.

    Parameters
    ----------
    recon_dir : path
        SVBRDF maps folder.
    scan_dir : path
        Scan folder (its device and sensor model are used).
    capture, holdout : int
        Exactly one: index into the scan's ``captures`` (patterns the reconstruction
        normally saw) or into ``meta.holdout.captures`` (patterns it did not see).
    output : path, optional
        The figure (.png); the numbers are also written to the same name with ``.json``.
    downsample : int
        1, 2, 4 or 8: compare at 1/n of the camera resolution (the photo box-averaged
        over n x n pixels, the relit image rendered at the centres of those blocks).

    Returns
    -------
    dict with ``ssim``, ``psnr_db``, ``rmse_linear_rel``, the capture, the pixel count,
    the tone-mapping scale and the files written.
    """
    t0 = time.perf_counter()
    if (capture is None) == (holdout is None):
        raise InputError("give exactly one of --capture K (a scan capture) or --holdout K (a held-out capture)")
    if downsample not in (1, 2, 4, 8):
        raise InputError(f"downsample must be 1, 2, 4 or 8, got {downsample}")
    out_png = None if output is None else Path(output)
    if out_png is not None:
        check_output([output, out_png.with_suffix(".json")],
                     [("maps folder", recon_dir), ("scan folder", scan_folder(scan_dir))])
        if out_png.suffix.lower() != ".png":
            raise OutputError("the validation figure must be a .png", out_png)
        if not out_png.parent.exists():
            raise OutputError("the output folder does not exist", out_png.parent)
        if out_png.is_dir():
            raise OutputError("is a folder; the figure is a .png file", out_png)
    scan = load_scan(scan_dir)
    sv = load_maps(recon_dir)
    if capture is not None:
        if not (0 <= int(capture) < len(scan.captures)):
            raise InputError(f"capture {capture} is outside 0..{len(scan.captures) - 1}", scan.manifest_path)
        cap = scan.captures[int(capture)]
        pattern = scan.patterns[cap.pattern]
        info = {"kind": "capture", "index": int(capture), "pattern_row": int(cap.pattern),
                "used_for_reconstruction": True}
    else:
        cap, pattern, info = _holdout_capture(scan, int(holdout))
    dark = dark_e = None
    if scan.dark is not None:
        dark, dark_e = read_frame(scan.dark), scan.dark.exposure_s
    merged = merge_capture(cap, scan.sensor, dark, dark_e)
    photo = to_device_units(merged.radiance, scan.device)
    unclipped = ~merged.saturated
    t_photo = time.perf_counter()

    dev = scan.device
    if downsample > 1:
        photo = _downsample(photo, downsample)
        # a block counts if all its pixels are unclipped and see the sample (no background mixed in)
        inside = camera_hits(scan.device).mask & unclipped
        unclipped = _downsample(inside.astype(np.float32), downsample) > 0.999
        dev = scaled_device(dev, 1.0 / downsample)
        if (dev.camera.height, dev.camera.width) != photo.shape[:2]:
            raise InputError(f"downsample {downsample} needs a camera size divisible by it "
                             f"({scan.device.camera.width}x{scan.device.camera.height})")
    view = render_camera(sv, dev, pattern[None], workers=default_workers() if workers is None else workers,
                         progress=progress)
    ours = view.images[0]
    t_render = time.perf_counter()

    sel = view.mask & unclipped
    if not sel.any():
        raise InputError("no pixel both sees the sample and is unclipped in the photo", scan.manifest_path)
    y_photo, y_ours = luminance(photo), luminance(ours)
    scale = float(np.percentile(y_photo[sel], TONEMAP_PERCENTILE))
    if not scale > 0:
        raise InputError("the photo is black on the sample; nothing to compare", scan.manifest_path)
    z = lambda a: np.where(sel if a.ndim == 2 else sel[..., None], a, 0)
    t_yp, t_yo = z(tonemap(y_photo, scale)), z(tonemap(y_ours, scale))
    t_p, t_o = z(tonemap(photo, scale)), z(tonemap(ours, scale))
    s_mean, _ = ssim(t_yo, t_yp, sel)
    p_db = psnr(t_o, t_p, sel)
    diff = (ours - photo)[sel]
    rmse_rel = float(np.sqrt(np.mean(diff.astype(np.float64) ** 2)) / max(float(np.mean(photo[sel])), 1e-30))

    result = {
        "recon": str(recon_dir),
        "scan": str(scan.root),
        "capture": info,
        "device": dev.name,
        "size": [int(ours.shape[1]), int(ours.shape[0])],
        "downsample": int(downsample),
        "pixels_compared": int(sel.sum()),
        "pixels_clipped_in_photo": int((view.mask & ~unclipped).sum()),
        "ssim": round(s_mean, 6),
        "psnr_db": round(p_db, 4) if np.isfinite(p_db) else None,
        "rmse_linear_rel": round(rmse_rel, 6),
        "tonemap": {"scale_device_units": scale, "percentile": TONEMAP_PERCENTILE,
                    "how": "srgb_encode(clip(v / scale, 0, 1)), scale = 99.5th percentile of the photo's "
                           "Rec.709 luminance over the compared pixels"},
        "ssim_on": "tone-mapped luminance; Gaussian sigma 1.5 px, 11x11, K1 0.01, K2 0.03, data range 1",
        "psnr_on": "tone-mapped RGB, data range 1",
        "figure": None,
        "error_panel": f"|T(Y_ours) - T(Y_photo)| mapped 0..{ERROR_RANGE}",
        "timings_s": {"photo": round(t_photo - t0, 3), "render": round(t_render - t_photo, 3)},
    }
    if out_png is not None:
        err = np.abs(t_yo - t_yp) / ERROR_RANGE
        err_rgb = np.where(sel[..., None], error_colors(err), 0)
        h, w = ours.shape[:2]
        gutter = max(2, w // 64)
        bar_h = max(4, h // 40)
        canvas = np.ones((h + gutter + bar_h, 3 * w + 2 * gutter, 3), np.float32)
        canvas[:h, :w] = tonemap(photo, scale)
        canvas[:h, w + gutter : 2 * w + gutter] = tonemap(ours, scale)
        canvas[:h, 2 * (w + gutter) :] = err_rgb
        canvas[h + gutter :, 2 * (w + gutter) :] = error_colors(np.linspace(0, 1, w))[None]
        result["figure"] = str(out_png)
        result["figure_layout"] = ["photo", "ours", "error"]
        out_json = out_png.with_suffix(".json")
        result["json"] = str(out_json)
        result["timings_s"]["total"] = round(time.perf_counter() - t0, 3)
        _write_atomic(out_png, lambda p: write_png8(p, canvas, srgb=False))
        _write_atomic(out_json, lambda p: Path(p).write_text(json.dumps(result, indent=1) + "\n"))
    else:
        result["timings_s"]["total"] = round(time.perf_counter() - t0, 3)
    return result


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
