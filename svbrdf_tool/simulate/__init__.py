"""The scan simulator: procedural materials, a camera-view renderer and a scan-folder writer.

``svbrdf_tool.simulate(output_dir, material="brushed", device=..., patterns=...)``
renders an HDR capture stack (see :mod:`.scan_writer`); :func:`render_camera`
and :func:`render_texel_measurements` expose the renderer (:mod:`.render`),
:func:`procedural_material` the built-in materials (:mod:`.materials`).
docs/simulator.md describes the models and the scan it writes.

This package is itself callable: ``import svbrdf_tool.simulate`` makes the
attribute ``svbrdf_tool.simulate`` this module (Python sets a package's
submodule as its attribute), so the module forwards calls to :func:`simulate`
and ``svbrdf_tool.simulate(...)`` works either way.
"""

import sys
import types

from .materials import MATERIALS, material_names, procedural_material, resolve_material_name
from .render import (
    CameraHits,
    CameraRender,
    MapSampler,
    camera_hits,
    render_camera,
    render_texel_measurements,
    shade_points,
)
from .scan_writer import (
    SensorModel,
    SimulationResult,
    auto_bracket,
    holdout_pattern_seeds,
    random_pattern,
    random_patterns,
    scale_camera,
    scaled_device,
    simulate,
)

__all__ = [
    "MATERIALS",
    "CameraHits",
    "CameraRender",
    "MapSampler",
    "SensorModel",
    "SimulationResult",
    "auto_bracket",
    "camera_hits",
    "holdout_pattern_seeds",
    "material_names",
    "procedural_material",
    "random_pattern",
    "random_patterns",
    "render_camera",
    "render_texel_measurements",
    "resolve_material_name",
    "scale_camera",
    "scaled_device",
    "shade_points",
    "simulate",
]


class _CallableModule(types.ModuleType):
    """A module that is also :func:`simulate` (see the module docstring)."""

    def __call__(self, *args, **kwargs):
        return simulate(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
