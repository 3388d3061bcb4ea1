"""Loading a device: a built-in preset by name, or a ``device.json`` (docs/design.md section 4).

>>> load_device("builtin:lightstage-mini").n_leds
768
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

from ..errors import InputError
from ..schema import read_json
from .model import Device, device_from_json
from .presets import DEVICE_PRESETS


@functools.lru_cache(maxsize=8)
def _preset(name: str) -> Device:
    return DEVICE_PRESETS[name]()


def load_device(name_or_path: str | os.PathLike | Device, base_dir: str | os.PathLike | None = None) -> Device:
    """Load a device: a :class:`Device`, a preset name (``builtin:NAME`` or ``NAME``) or a device.json path.

    Relative paths are resolved against ``base_dir`` (default: the working directory).

    >>> load_device("builtin:lightstage-12288").n_leds
    12288
    """
    if isinstance(name_or_path, Device):
        return name_or_path
    s = os.fspath(name_or_path)
    if s.startswith("builtin:") or (s in DEVICE_PRESETS):
        name = s.split(":", 1)[1] if s.startswith("builtin:") else s
        if name not in DEVICE_PRESETS:
            raise InputError(f"unknown device preset '{name}'; valid presets: {', '.join(sorted(DEVICE_PRESETS))}")
        return _preset(name)
    path = Path(s)
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    if path.is_dir():
        path = path / "device.json"
    if not path.exists():
        raise InputError(
            f"no such device file (and not a preset; valid presets: {', '.join(sorted(DEVICE_PRESETS))})", path
        )
    doc = read_json(path)
    return device_from_json(doc, path=path, base_dir=path.parent)
