"""Camera values to device units (docs/design.md section 4, ``radiometry`` of the device).

The HDR merge gives camera values per second of exposure ``x`` (full scale of a
frame = 1).  The device's calibration turns them into the device units of the
forward model (LED intensity x 1/m^2 x 1/sr, docs/design.md section 3)::

    device_rgb = scale * color_matrix @ (x / flat_field)

``scale`` is "device units per camera unit per second of exposure",
``color_matrix`` (3 x 3) maps camera RGB to device RGB, and ``flat_field``
(H, W, 3; camera resolution, > 0) is the per-pixel response the camera values
are divided by.  :func:`from_device_units` is the exact inverse (used to render
synthetic frames).
"""

from __future__ import annotations

import numpy as np

from ..device import Device


def to_device_units(radiance: np.ndarray, device: Device) -> np.ndarray:
    """Camera values per second (H, W, 3) to device units (H, W, 3) float32.

    The flat field is applied per pixel, so ``radiance`` must be a full camera
    image when the device has one.

    >>> from svbrdf_tool.device import load_device
    >>> d = load_device("builtin:lightstage-mini")
    >>> float(to_device_units(np.full((256, 256, 3), 2.0, np.float32), d)[0, 0, 0])
    2.0
    """
    x = np.asarray(radiance, np.float32)
    if device.flat_field is not None:
        x = x / device.flat_field.astype(np.float32)
    cm = np.asarray(device.color_matrix, np.float64)
    if not np.array_equal(cm, np.eye(3)):
        x = x @ cm.T.astype(np.float32)
    scale = float(device.radiometric_scale)
    if scale != 1.0:
        x = x * np.float32(scale)
    return np.ascontiguousarray(x, dtype=np.float32)


def from_device_units(device_rgb: np.ndarray, device: Device) -> np.ndarray:
    """Device units (H, W, 3) to camera values per second (H, W, 3) float32: the inverse of :func:`to_device_units`."""
    x = np.asarray(device_rgb, np.float64) / float(device.radiometric_scale)
    cm = np.asarray(device.color_matrix, np.float64)
    if not np.array_equal(cm, np.eye(3)):
        x = x @ np.linalg.inv(cm).T
    if device.flat_field is not None:
        x = x * device.flat_field
    return x.astype(np.float32)
