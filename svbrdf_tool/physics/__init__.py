"""The forward model shared by simulation, training, fitting and relighting (docs/design.md section 3)."""

from .ggx import (
    ALPHA_MAX,
    ALPHA_MIN,
    F0,
    RHO_D_MAX,
    RHO_S_MAX,
    fresnel_schlick,
    ggx_brdf,
    ggx_d,
    ggx_specular_cos,
    half_vector,
    smith_g1,
)
from .lumitexel import (
    Rig,
    cross,
    full_lumitexel,
    light_geometry,
    lumitexel_basis,
    lumitexels,
    measurements,
    shading_frame,
    view_direction,
)

__all__ = [
    "ALPHA_MAX", "ALPHA_MIN", "F0", "RHO_D_MAX", "RHO_S_MAX",
    "fresnel_schlick", "ggx_brdf", "ggx_d", "ggx_specular_cos", "half_vector", "smith_g1",
    "Rig", "cross", "full_lumitexel", "light_geometry", "lumitexel_basis", "lumitexels",
    "measurements", "shading_frame", "view_direction",
]
