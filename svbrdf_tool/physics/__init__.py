"""The forward model shared by simulation, training, fitting and relighting (docs/design.md section 3).

The reference (:mod:`.ggx`, :mod:`.lumitexel`, numpy or torch), the shading frames
(:mod:`.frames`), and the fast float32 forms the fit and the simulator run
(:mod:`.kernels` on gathered LEDs, :mod:`.patterned` against pattern weights), held
equal to the reference by ``tests/physics/``.
"""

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
from .frames import cross, frame_matrix, orthogonal_tangent, shading_frame
from .lumitexel import (
    Rig,
    full_lumitexel,
    light_geometry,
    lumitexel_basis,
    lumitexels,
    measurements,
    view_direction,
)

__all__ = [
    "ALPHA_MAX", "ALPHA_MIN", "F0", "RHO_D_MAX", "RHO_S_MAX",
    "fresnel_schlick", "ggx_brdf", "ggx_d", "ggx_specular_cos", "half_vector", "smith_g1",
    "Rig", "cross", "full_lumitexel", "light_geometry", "lumitexel_basis", "lumitexels",
    "measurements", "shading_frame", "frame_matrix", "orthogonal_tangent", "view_direction",
]
