"""Settings of :func:`ralpmr.register.fuzzy.register_surface`: one frozen object per stage.

Change a field with :func:`dataclasses.replace`, e.g.
``RegistrationOptions(polish=PolishOptions(enabled=False))``.  The defaults are the measured ones
(``docs/registration.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .confidence import ConfidenceParams
from .prior import DEFAULT_CENTRAL_FRACTION
from .result import INLIER_THRESHOLD_MM


@dataclass(frozen=True)
class ScheduleOptions:
    """The fuzzy levels.

    Attributes
    ----------
    levels
        ``(voxel_mm, sigma_mm)`` per level, coarse to fine: point resolution and kernel width.
    n_neighbours, grid_cell_mm
        Neighbours per fuzzy correspondence; smallest cell of the neighbour grids.
    max_iterations, step_tolerance, coarse_step_tolerance
        LM iterations per level and start; convergence step (° and mm) of the finest level and of
        the others (loose: the polish pins the pose).
    start_angle_deg, n_refine
        Angle of six extra starts about the camera axes (0: none); starts carried to finer levels.
    max_model_points, max_data_points, coarse_max_data_points
        Random caps per level after the voxel grid (data: finest level, then the others).
    """

    levels: tuple[tuple[float, float], ...] = ((3.0, 4.0), (1.5, 2.0))
    n_neighbours: int = 6
    grid_cell_mm: float = 1.5
    max_iterations: int = 20
    step_tolerance: float = 0.2
    coarse_step_tolerance: float = 0.3
    start_angle_deg: float = 0.0
    n_refine: int = 2
    max_model_points: int = 1000
    max_data_points: int = 1000
    coarse_max_data_points: int = 1000


@dataclass(frozen=True)
class ObjectiveOptions:
    """Terms of the fuzzy (proximity + coverage) objective.

    Attributes
    ----------
    coverage_weight
        Weight of coverage relative to proximity.
    tangential_weight, coverage_tangential_weight
        Weight of the tangential part of the data → model and of the model → data offsets (the
        larger one makes a model point beyond the data's edge count as uncovered).
    occluder_kernel_ratio
        Kernel width, relative to σ, of data in front of the model (possible occluders).
    facing_min_cos
        Cosine between a model normal and the line of sight above which a point is visible.
    footprint_cell_mm
        Cell of the data's image footprint, at the data's depth.
    scale_prior_sd
        SD of the log-scale prior about 1 (similarity mode).
    """

    coverage_weight: float = 1.0
    tangential_weight: float = 0.05
    coverage_tangential_weight: float = 0.3
    occluder_kernel_ratio: float = 0.75
    facing_min_cos: float = 0.1
    footprint_cell_mm: float = 3.0
    scale_prior_sd: float = 0.1


@dataclass(frozen=True)
class PolishOptions:
    """The robust point-to-plane polish on all the front data: it pins the roll a central patch leaves loose.

    Attributes
    ----------
    enabled, thresholds_mm, iterations, adaptive_min_mm
        Run it; the annealed Tukey kernels and the iterations per kernel; with *adaptive_min_mm*,
        one more kernel at three robust SDs of the residuals (not below it).
    voxel_mm, model_voxel_mm
        Voxel of the data (count-weighted means) and of the model.
    max_change_deg, max_change_mm, max_cost_increase
        The polish is kept within these changes of the fuzzy pose and this rise of its cost.
    """

    enabled: bool = True
    thresholds_mm: tuple[float, ...] = (4.0, 2.0)
    iterations: int = 20
    voxel_mm: float = 2.0
    model_voxel_mm: float = 1.0
    adaptive_min_mm: float | None = 1.0
    max_change_deg: float = 25.0
    max_change_mm: float = 10.0
    max_cost_increase: float = 0.10


@dataclass(frozen=True)
class ContextOptions:
    """The context structures (bladder, seminal vesicles, urethra, bundles) around the prostate.

    They only refine the prostate's result (from a pose still far off they pull into wrong
    minima); that refinement is kept within *max_change_deg* / *max_change_mm* of it.
    """

    max_change_deg: float = 3.0
    max_change_mm: float = 2.0


@dataclass(frozen=True)
class NonRigidOptions:
    """The optional normal displacement field after the rigid fit (:func:`ralpmr.register.nonrigid.refine_nonrigid`).

    Rigid mode only; ``T_mri_to_camera`` stays the rigid pose.
    """

    enabled: bool = False
    controls: int = 48
    width_mm: float = 12.0
    max_displacement_mm: float = 3.0


@dataclass(frozen=True)
class ConfidenceOptions:
    """The predicted error of the final pose (:mod:`ralpmr.register.confidence`).

    Attributes
    ----------
    enabled, params
        Predict it, and fail the result beyond the limits of *params*
        (:class:`~ralpmr.register.confidence.ConfidenceParams`).
    basin_hops, basin_hop_min_gain
        A restart settling below ``basin_hop_min_gain`` × the final cost moves the pose there and
        the prediction is redone, at most ``basin_hops`` times.
    hops_only
        The restarts only move the pose: none runs after the last hop allowed, and no prediction
        is reported or gates the result (a fit whose pose only starts another).
    """

    enabled: bool = True
    params: ConfidenceParams = field(default_factory=ConfidenceParams)
    basin_hops: int = 3
    basin_hop_min_gain: float = 0.95
    hops_only: bool = False


@dataclass(frozen=True)
class AcceptanceOptions:
    """Plausibility limits: outside them the result is failed.

    Attributes
    ----------
    min_data_points
        Data points the region needs.
    max_mean_residual_mm, min_inlier_fraction, min_coverage
        Limits on the reported residuals and coverage.
    scale_limits
        Plausible similarity scales.
    max_prior_deviation_deg
        Largest rotation from the RALP view prior (the standard port placement).
    max_extent_ratio
        Model/data extent ratio beyond which they are taken to be in different units.
    """

    min_data_points: int = 300
    max_mean_residual_mm: float = 2.0
    min_inlier_fraction: float = 0.3
    min_coverage: float = 0.5
    scale_limits: tuple[float, float] = (0.8, 1.25)
    max_prior_deviation_deg: float = 45.0
    max_extent_ratio: float = 20.0


@dataclass(frozen=True)
class RegistrationOptions:
    """Settings of :func:`ralpmr.register.fuzzy.register_surface`.

    Attributes
    ----------
    central_fraction
        Share of the image area, centred, whose points the fuzzy levels use (with pixels or K).
    inlier_threshold_mm
        Residual under which a data point is an inlier and a visible model point covered.
    seed
        Seed of the random subsampling.
    schedule, objective, polish, context, nonrigid, confidence, acceptance
        The stages' settings.
    """

    central_fraction: float = DEFAULT_CENTRAL_FRACTION
    inlier_threshold_mm: float = INLIER_THRESHOLD_MM
    seed: int = 0
    schedule: ScheduleOptions = field(default_factory=ScheduleOptions)
    objective: ObjectiveOptions = field(default_factory=ObjectiveOptions)
    polish: PolishOptions = field(default_factory=PolishOptions)
    context: ContextOptions = field(default_factory=ContextOptions)
    nonrigid: NonRigidOptions = field(default_factory=NonRigidOptions)
    confidence: ConfidenceOptions = field(default_factory=ConfidenceOptions)
    acceptance: AcceptanceOptions = field(default_factory=AcceptanceOptions)
