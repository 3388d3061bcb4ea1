"""HDR merge of one exposure bracket: dark frame, clipping, inverse-variance weights.

Frames are normalised camera values ``v`` (16-bit files divided by 65535, so
full scale is 1; float EXR frames as stored).  For the frames ``i`` of one
bracket, with exposure ``e_i`` (s) and, per pixel and channel::

    y_i   = v_i - d e_i / e_d                      dark frame d (exposure e_d) scaled to e_i; 0 without one
    c_i   = v_i >= s                               clipped (s = sensor.saturation for 16-bit frames,
                                                   sensor.float_saturation or never for float frames)
    x0    = sum_{i not c_i} y_i / sum_{i not c_i} e_i          first estimate, camera units per second
    var_i = max(x0, 0) e_i F + r^2 + (F q_i)^2 / 12            electrons^2: shot + read + quantisation noise
    w_i   = e_i^2 / var_i  (0 where c_i)                       inverse variance of y_i / e_i (up to F^2)
    x     = sum_i w_i y_i / e_i / sum_i w_i                     merged radiance, camera units per second

``F`` is the full well (electrons at full scale), ``r`` the read noise
(electrons RMS), ``q_i`` one code value (1/65535 for 16-bit frames, 0 for
float).  The variance uses the first estimate ``x0`` rather than each frame's
own noisy value, so the weights do not correlate with the noise (Granados et
al., "Optimal HDR reconstruction with linear digital cameras", CVPR 2010).
Without noise every unclipped ``y_i / e_i`` equals the radiance and so does ``x``.

A pixel channel clipped in *every* frame keeps the shortest exposure's
estimate ``y / e`` (a lower bound) and the pixel is flagged ``saturated``; the
rectification masks out texels that sample it.  Non-finite pixels are an error.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io.images import read_image
from .scan import Capture, Frame, Sensor

#: Variance floor, electrons^2 (keeps weights finite for noise-free float frames at zero signal).
VARIANCE_FLOOR_E2 = 1e-6


@dataclass
class MergeResult:
    """The HDR image of one bracket.

    Attributes
    ----------
    radiance : (H, W, 3) float32
        Camera values per second of exposure (full scale = 1), dark-subtracted.
    saturated : (H, W) bool
        Pixels with at least one channel clipped in every frame of the bracket.
    read_s, merge_s : float
        Seconds spent reading the frames and merging them.
    """

    radiance: np.ndarray
    saturated: np.ndarray
    read_s: float = 0.0
    merge_s: float = 0.0


def read_frame(frame: Frame) -> np.ndarray:
    """Pixels of ``frame`` as (H, W, 3) float32 normalised values; NaN/Inf or a changed size is an error."""
    try:
        img = read_image(frame.path, channels=3, dtype="float")
    except InputError:
        raise
    except Exception as e:  # OpenImageIO raising rather than reporting
        raise InputError(f"cannot read pixels ({type(e).__name__}: {e})", frame.path) from None
    if img.shape[:2] != (frame.height, frame.width):
        raise InputError(f"pixels are {img.shape[1]}x{img.shape[0]}, the header said {frame.width}x{frame.height}",
                         frame.path)
    img = np.asarray(img, np.float32)
    bad = ~np.isfinite(img)
    if bad.any():
        n = int(bad.any(axis=-1).sum())
        raise InputError(f"frame holds NaN or Inf values in {n} pixel(s)", frame.path)
    return img


def clip_level(frame: Frame, sensor: Sensor) -> float | None:
    """Normalised value at and above which ``frame``'s pixels count as clipped (None: never)."""
    return sensor.float_saturation if frame.is_float else sensor.saturation


def merge_bracket(
    frames: list[np.ndarray],
    exposures_s: list[float],
    sensor: Sensor,
    clip_levels: list[float | None] | None = None,
    quantization_steps: list[float] | None = None,
    dark: np.ndarray | None = None,
    dark_exposure_s: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Merge normalised frames of one bracket into radiance (formula in the module docstring).

    Parameters
    ----------
    frames : list of (H, W, 3) float32
        Normalised camera values (full scale 1).
    exposures_s : list of float
        Exposure of each frame, seconds, > 0.
    sensor : Sensor
        Full well and read noise for the weights; ``saturation`` is the default
        clip level when ``clip_levels`` is not given.
    clip_levels : list of (float or None), optional
        Per frame; ``None`` means the frame is never clipped.
    quantization_steps : list of float, optional
        One code value per frame in normalised units (default 0).
    dark, dark_exposure_s : (H, W, 3) float32 and float, optional
        Dark frame and its exposure; subtracted as ``dark * e_i / dark_exposure_s``.

    Returns
    -------
    radiance : (H, W, 3) float32
        Camera values per second.
    all_clipped : (H, W, 3) bool
        Channels clipped in every frame.

    >>> f = [np.full((1, 1, 3), 0.2, np.float32), np.full((1, 1, 3), 0.8, np.float32)]
    >>> x, c = merge_bracket(f, [0.01, 0.04], Sensor())
    >>> round(float(x[0, 0, 0]), 4), bool(c.any())
    (20.0, False)
    """
    n = len(frames)
    if n == 0 or len(exposures_s) != n:
        raise ValueError("merge_bracket needs one exposure per frame and at least one frame")
    clip_levels = [sensor.saturation] * n if clip_levels is None else list(clip_levels)
    quantization_steps = [0.0] * n if quantization_steps is None else list(quantization_steps)
    e = [float(v) for v in exposures_s]
    full_well = float(sensor.full_well_e)
    read_var = float(sensor.read_noise_e) ** 2

    ys, unclipped = [], []
    sum_y = np.zeros(frames[0].shape, np.float32)
    sum_e = np.zeros(frames[0].shape, np.float32)
    for v, ei, clip in zip(frames, e, clip_levels):
        ok = np.ones(v.shape, bool) if clip is None else (v < clip)
        y = v if dark is None else v - dark * np.float32(ei / dark_exposure_s)
        ys.append(y)
        unclipped.append(ok)
        sum_y += np.where(ok, y, 0)
        sum_e += ok * np.float32(ei)
    with np.errstate(divide="ignore", invalid="ignore"):
        x0 = np.where(sum_e > 0, sum_y / sum_e, 0).astype(np.float32)
    np.maximum(x0, 0, out=x0)
    del sum_y

    num = np.zeros(frames[0].shape, np.float32)
    den = np.zeros(frames[0].shape, np.float32)
    for y, ok, ei, q in zip(ys, unclipped, e, quantization_steps):
        var = x0 * np.float32(ei * full_well) + np.float32(read_var + (full_well * q) ** 2 / 12.0)
        np.maximum(var, VARIANCE_FLOOR_E2, out=var)
        w = np.float32(ei * ei) / var
        w *= ok
        num += w * (y * np.float32(1.0 / ei))
        den += w
    all_clipped = den <= 0
    with np.errstate(divide="ignore", invalid="ignore"):
        radiance = np.where(all_clipped, 0, num / den).astype(np.float32)
    if all_clipped.any():
        shortest = int(np.argmin(e))
        fallback = ys[shortest] * np.float32(1.0 / e[shortest])
        radiance = np.where(all_clipped, fallback, radiance).astype(np.float32)
    return radiance, all_clipped


def merge_capture(capture: Capture, sensor: Sensor, dark: np.ndarray | None = None,
                  dark_exposure_s: float | None = None) -> MergeResult:
    """Read the frames of one bracket (only this bracket in memory) and merge them.

    Returns radiance in camera values per second and the pixels saturated in every frame.
    """
    t0 = time.perf_counter()
    frames = [read_frame(f) for f in capture.frames]
    t1 = time.perf_counter()
    radiance, all_clipped = merge_bracket(
        frames,
        [f.exposure_s for f in capture.frames],
        sensor,
        clip_levels=[clip_level(f, sensor) for f in capture.frames],
        quantization_steps=[f.quantization_step for f in capture.frames],
        dark=dark,
        dark_exposure_s=dark_exposure_s,
    )
    del frames
    saturated = all_clipped.any(axis=-1)
    return MergeResult(radiance=radiance, saturated=saturated, read_s=t1 - t0, merge_s=time.perf_counter() - t1)
