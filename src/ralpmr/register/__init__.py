"""MRI → stereo-camera registration of the pre-op prostate (landmark-free; see ``docs/registration.md``).

``register_surface`` registers pre-op surface points (patient LPS mm, with outward
normals) to stereo points (left camera mm) with fuzzy correspondences, a proximity
+ coverage objective and Levenberg–Marquardt coarse to fine, started from the RALP
view prior.  ``register_case_to_points`` does the same from a case folder and a
reconstruction's PLY (what ``ralpmr register --points`` and the capture pipeline call).
``refine_nonrigid`` optionally follows with a small smooth deformation of the surface.
"""

from .fuzzy import (
    RegistrationOptions,
    register_case_to_points,
    register_surface,
    surface_residuals,
    voxel_downsample,
)
from .nonrigid import NonRigidResult, refine_nonrigid
from .prior import (
    camera_facing,
    central_region_mask,
    initial_transform,
    project_points,
    select_central_region,
    transform_errors,
)
from .result import RegistrationResult

__all__ = [
    "NonRigidResult",
    "RegistrationOptions",
    "RegistrationResult",
    "camera_facing",
    "central_region_mask",
    "initial_transform",
    "project_points",
    "register_case_to_points",
    "refine_nonrigid",
    "register_surface",
    "select_central_region",
    "surface_residuals",
    "transform_errors",
    "voxel_downsample",
]
