"""Capture ingestion: scan folder -> HDR merge -> radiometry -> texel-grid measurements (docs/design.md section 5).

- :func:`load_scan` reads and checks ``scan.json``, its device, patterns and frame headers;
- :func:`ingest` merges each exposure bracket, converts to device units and
  rectifies onto the R x R texel grid, returning :class:`Measurements`.

The scan folder format, the merge formula and the errors are documented in
``docs/scan-format.md``.
"""

from .hdr_merge import MergeResult, merge_bracket, merge_capture, read_frame
from .ingest import Measurements, ingest
from .radiometry import from_device_units, to_device_units
from .rectify import TexelSampler, sample_footprint, texel_sampler
from .scan import Capture, Frame, Scan, Sensor, load_scan, resolve_inside

__all__ = [
    "Capture",
    "Frame",
    "Measurements",
    "MergeResult",
    "Scan",
    "Sensor",
    "TexelSampler",
    "from_device_units",
    "ingest",
    "load_scan",
    "merge_bracket",
    "merge_capture",
    "read_frame",
    "resolve_inside",
    "sample_footprint",
    "texel_sampler",
    "to_device_units",
]
