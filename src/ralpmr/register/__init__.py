"""MRI → stereo-camera registration of the pre-op prostate (landmark-free; see ``docs/registration.md``).

:func:`register_surface` registers pre-op surface points (LPS mm, outward normals) to stereo points (left camera mm)
with fuzzy correspondences, coarse to fine from the RALP view prior; its settings are :class:`RegistrationOptions`,
one nested object per stage.  :func:`refine_nonrigid` optionally follows with a small smooth deformation.
"""

from ._cloud import surface_residuals, voxel_downsample
from ._prepare import ModelMemo
from .fuzzy import register_surface
from .nonrigid import NonRigidResult, refine_nonrigid
from .options import (
    AcceptanceOptions,
    ConfidenceOptions,
    ContextOptions,
    NonRigidOptions,
    ObjectiveOptions,
    PolishOptions,
    RegistrationOptions,
    ScheduleOptions,
)
from .prior import initial_transform, select_central_region, transform_errors
from .result import RegistrationResult

__all__ = [
    "AcceptanceOptions",
    "ConfidenceOptions",
    "ContextOptions",
    "ModelMemo",
    "NonRigidOptions",
    "NonRigidResult",
    "ObjectiveOptions",
    "PolishOptions",
    "RegistrationOptions",
    "RegistrationResult",
    "initial_transform",
    "refine_nonrigid",
    "register_surface",
    "ScheduleOptions",
    "select_central_region",
    "surface_residuals",
    "transform_errors",
    "voxel_downsample",
]
