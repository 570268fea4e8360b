"""Settings of :func:`ralpmr.register.fuzzy.register_surface`, one object per stage.

Open3D-style nested options: ``RegistrationOptions`` holds the few settings that concern the
whole registration and one object per stage — the fuzzy coarse-to-fine ``schedule``, its
``objective``, the point-to-plane ``polish``, the ``context`` structures, the optional
``nonrigid`` refinement, the ``confidence`` prediction and the ``acceptance`` limits.  The
defaults are the measured ones (``docs/registration.md``).  Change one field with
:func:`dataclasses.replace`, e.g. ``RegistrationOptions(polish=PolishOptions(enabled=False))``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .confidence import ConfidenceParams
from .prior import DEFAULT_CENTRAL_FRACTION
from .result import INLIER_THRESHOLD_MM


@dataclass(frozen=True)
class ScheduleOptions:
    """The fuzzy levels: resolutions, kernels, starts and iterations.

    Attributes
    ----------
    levels
        Coarse-to-fine schedule: ``(voxel_mm, sigma_mm)`` per level — the point
        resolution (voxel-grid subsampling of both clouds) and the Gaussian kernel width.
    n_neighbours
        Neighbours in each fuzzy correspondence.
    grid_cell_mm
        Smallest cell of the neighbour lookup grids (the level's voxel otherwise).
    max_iterations
        LM iterations per level and start.
    step_tolerance, coarse_step_tolerance
        The finest level / the others have converged when their last step is under this (° and mm):
        loose, as the polish pins the pose (without it, pass 0.02); the others need only the basin.
    start_angle_deg
        Angle of the extra starts about the camera axes (0: a single start).
    n_refine
        Best coarse-level starts carried on to the finer levels.
    max_model_points, max_data_points, coarse_max_data_points
        Caps per level (random subsample after the voxel grid) that bound the time;
        the data cap of the levels before the last is the smaller ``coarse_max_data_points``.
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
        Weight of the coverage term relative to proximity.
    tangential_weight
        Weight of the tangential part of the data → model offset (0 = pure point-to-plane).
    coverage_tangential_weight
        The same for the model → data offset of the coverage term.  Larger than for
        proximity: it is what makes a model point beyond the data's edge count as uncovered.
    occluder_kernel_ratio
        Kernel width, relative to σ, for data points in front of the model surface
        (possible occluders such as the tissue around the gland).
    facing_min_cos
        Minimum cosine between a model normal and the direction to the camera for the
        point to count as visible.
    footprint_cell_mm
        Cell size (at the data's depth) of the data's image footprint.
    scale_prior_sd
        Standard deviation of the log-scale prior centred on 1 (similarity mode).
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
    """The robust point-to-plane polish on all the front data (level 3).

    Attributes
    ----------
    enabled
        Run it.  Tukey kernel annealed through *thresholds_mm*, then, with
        *adaptive_min_mm*, one stage at three robust standard deviations of the residuals,
        on *all* the data in front of the camera: the gland's flanks and outline, outside
        the central region, pin the roll/slide that a central patch leaves loose.
    thresholds_mm, iterations, adaptive_min_mm
        The kernel schedule and the iterations per kernel.
    voxel_mm, model_voxel_mm
        Voxel sizes of the data (means weighted by their counts, which keeps the
        information of every point) and of the model.
    max_change_deg, max_change_mm, max_cost_increase
        The polish is kept only within these changes of the fuzzy result, and when it
        raises the finest level's fuzzy cost by at most this fraction.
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
    """Optional smooth displacement of the prostate along its normals after the rigid fit.

    :func:`ralpmr.register.nonrigid.refine_nonrigid`: *controls* Gaussian basis functions of
    width *width_mm*, bounded by *max_displacement_mm*; the rigid ``T_mri_to_camera`` is kept
    as it is.  Rigid mode only.
    """

    enabled: bool = False
    controls: int = 48
    width_mm: float = 12.0
    max_displacement_mm: float = 3.0


@dataclass(frozen=True)
class ConfidenceOptions:
    """Prediction of the final pose's error at the target (:mod:`ralpmr.register.confidence`).

    Attributes
    ----------
    enabled
        Predict it (pose covariance of the final fit and restarts along its loosest axes)
        and fail the result when it exceeds ``params.max_predicted_tre_mm`` (or the
        rotation limits).
    params
        :class:`ralpmr.register.confidence.ConfidenceParams`.
    basin_hops, basin_hop_min_gain
        When a restart settles on a pose whose cost is below ``basin_hop_min_gain`` × the
        final cost, the pose moves there and the prediction is redone (at most
        ``basin_hops`` times): the final fit had stopped in a local minimum.
    """

    enabled: bool = True
    params: ConfidenceParams = field(default_factory=ConfidenceParams)
    basin_hops: int = 3
    basin_hop_min_gain: float = 0.95


@dataclass(frozen=True)
class AcceptanceOptions:
    """Plausibility limits: outside them the result is failed.

    Attributes
    ----------
    min_data_points
        Fewer data points than this in the region → failed.
    max_mean_residual_mm, min_inlier_fraction, min_coverage
        Limits on the reported residuals and coverage.
    scale_limits
        Plausible range of the similarity scale.
    max_prior_deviation_deg
        A rotation farther than this from the RALP view prior is implausible for the
        standard port placement.
    max_extent_ratio
        Model/data extent ratio beyond which the two are taken to be in different units.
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
    """Settings of :func:`ralpmr.register.fuzzy.register_surface` (the defaults are the measured ones).

    Attributes
    ----------
    central_fraction
        Share of the image area, centred, whose points the fuzzy levels use (when pixels
        or K are given).
    inlier_threshold_mm
        Residual under which a data point is an inlier, and distance under which a
        visible model point is covered.
    seed
        Seed of the random subsampling.
    schedule, objective, polish, context, nonrigid, confidence, acceptance
        The stages' settings (:class:`ScheduleOptions`, :class:`ObjectiveOptions`,
        :class:`PolishOptions`, :class:`ContextOptions`, :class:`NonRigidOptions`,
        :class:`ConfidenceOptions`, :class:`AcceptanceOptions`).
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


__all__ = [
    "AcceptanceOptions",
    "ConfidenceOptions",
    "ContextOptions",
    "NonRigidOptions",
    "ObjectiveOptions",
    "PolishOptions",
    "RegistrationOptions",
    "ScheduleOptions",
]
