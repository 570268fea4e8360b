"""Settings of :func:`ralpmr.register.fuzzy.register_surface`: one frozen object per stage.

Change a field with :func:`dataclasses.replace`, e.g. ``RegistrationOptions(polish=PolishOptions(enabled=False))``.
The defaults are the measured ones (``docs/registration.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .confidence import ConfidenceParams
from .prior import DEFAULT_CENTRAL_FRACTION
from .result import INLIER_THRESHOLD_MM


@dataclass(frozen=True)
class ScheduleOptions:
    """The fuzzy levels, coarse to fine."""

    levels: tuple[tuple[float, float], ...] = ((3.0, 4.0), (1.5, 2.0))  # (voxel_mm, sigma_mm) per level
    n_neighbours: int = 6  # neighbours per fuzzy correspondence
    grid_cell_mm: float = 1.5  # smallest cell of the neighbour grids
    max_iterations: int = 20  # LM iterations per level and start
    step_tolerance: float = 0.2  # convergence step (° and mm) of the finest level
    coarse_step_tolerance: float = 0.3  # of the others (loose: the polish pins the pose)
    max_model_points: int = 1000  # random caps per level after the voxel grid
    max_data_points: int = 1000


@dataclass(frozen=True)
class ObjectiveOptions:
    """Terms of the fuzzy (proximity + coverage) objective."""

    coverage_weight: float = 1.0  # relative to proximity
    tangential_weight: float = 0.05  # tangential part of the data → model offsets
    coverage_tangential_weight: float = (
        0.3  # of the model → data offsets: a model point past the data's edge is uncovered
    )
    occluder_kernel_ratio: float = 0.75  # kernel width, relative to σ, of data in front of the model (occluders)
    facing_min_cos: float = 0.1  # cosine of a model normal to the line of sight above which a point is visible
    footprint_cell_mm: float = 3.0  # cell of the data's image footprint, at the data's depth
    scale_prior_sd: float = 0.1  # SD of the log-scale prior about 1 (similarity mode)


@dataclass(frozen=True)
class PolishOptions:
    """The robust point-to-plane polish on all the front data: it pins the roll a central patch leaves loose."""

    enabled: bool = True
    thresholds_mm: tuple[float, ...] = (4.0, 2.0)  # the annealed Tukey kernels
    iterations: int = 20  # per kernel
    voxel_mm: float = 2.0  # data voxel (count-weighted means)
    model_voxel_mm: float = 1.0
    adaptive_min_mm: float | None = 1.0  # one more kernel at three robust SDs of the residuals, not below this
    max_change_deg: float = 25.0  # the polish is kept within these changes of the fuzzy pose
    max_change_mm: float = 10.0
    max_cost_increase: float = 0.10  # and this rise of its fuzzy cost


@dataclass(frozen=True)
class ContextOptions:
    """The context structures (bladder, seminal vesicles, urethra, bundles) around the prostate.

    They only refine the prostate's result (from a pose far off they pull into wrong minima), within these changes.
    """

    max_change_deg: float = 3.0
    max_change_mm: float = 2.0


@dataclass(frozen=True)
class NonRigidOptions:
    """The optional normal displacement field after a rigid fit (:func:`~.nonrigid.refine_nonrigid`)."""

    enabled: bool = False
    controls: int = 48
    width_mm: float = 12.0
    max_displacement_mm: float = 3.0


#: The predicted error of the final pose and its basin hops (:mod:`ralpmr.register.confidence`).
ConfidenceOptions = ConfidenceParams


@dataclass(frozen=True)
class AcceptanceOptions:
    """Plausibility limits: outside them the result is failed."""

    min_data_points: int = 300  # in the central region
    max_mean_residual_mm: float = 2.0
    min_inlier_fraction: float = 0.3
    min_coverage: float = 0.5
    scale_limits: tuple[float, float] = (0.8, 1.25)  # plausible similarity scales
    max_prior_deviation_deg: float = 45.0  # largest rotation from the RALP view prior (standard port placement)
    max_extent_ratio: float = 20.0  # model/data extent ratio beyond which they are in different units


@dataclass(frozen=True)
class RegistrationOptions:
    """Settings of :func:`ralpmr.register.fuzzy.register_surface`, one object per stage."""

    central_fraction: float = DEFAULT_CENTRAL_FRACTION  # share of the image area, centred, the fuzzy levels use
    inlier_threshold_mm: float = INLIER_THRESHOLD_MM  # a data point nearer is an inlier, a visible model point covered
    seed: int = 0  # of the random subsampling
    schedule: ScheduleOptions = field(default_factory=ScheduleOptions)
    objective: ObjectiveOptions = field(default_factory=ObjectiveOptions)
    polish: PolishOptions = field(default_factory=PolishOptions)
    context: ContextOptions = field(default_factory=ContextOptions)
    nonrigid: NonRigidOptions = field(default_factory=NonRigidOptions)
    confidence: ConfidenceOptions = field(default_factory=ConfidenceOptions)
    acceptance: AcceptanceOptions = field(default_factory=AcceptanceOptions)
