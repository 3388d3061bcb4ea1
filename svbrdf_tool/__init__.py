"""svbrdf-tool: neural reflectance capture on a near-field lightstage.

Library entry points (the CLI ``svbrdf-tool`` calls the same functions):

- :func:`load_device` -- a lightstage calibration or preset;
- :func:`simulate` -- render an HDR capture stack of a material;
- :func:`load_scan` / :func:`ingest` -- read a scan folder into measurements;
- :func:`reconstruct` -- measurements to an :class:`SVBRDF`;
- :class:`SVBRDF` -- texture maps, ``save``/``load``.

Runtime code imports neither torch nor onnx.
"""

from ._version import __version__
from .device import Device, load_device
from .errors import InputError, MismatchError, OutputError, SvbrdfError

__all__ = [
    "__version__",
    "Device",
    "load_device",
    "SvbrdfError",
    "InputError",
    "MismatchError",
    "OutputError",
]


def __getattr__(name):  # lazy entry points of the later stages
    import importlib

    lazy = {
        "simulate": ("svbrdf_tool.simulate", "simulate"),
        "load_scan": ("svbrdf_tool.capture", "load_scan"),
        "ingest": ("svbrdf_tool.capture", "ingest"),
        "reconstruct": ("svbrdf_tool.reconstruct", "reconstruct"),
        "SVBRDF": ("svbrdf_tool.svbrdf", "SVBRDF"),
        "batch": ("svbrdf_tool.batch", "batch"),
    }
    if name in lazy:
        mod, attr = lazy[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'svbrdf_tool' has no attribute {name!r}")
