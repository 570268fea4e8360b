"""Projection models: robot kinematics (tool tip + endoscope tip) → tip pixels in both images.

All models map, per tool, the tip position (mm, in the tool arm's base frame)
and the endoscope (ECM) tip position (mm, in the ECM base frame) to the tip's
pixel in the left and the right image, ``(N, 2, 2)`` as ``[camera, xy]``.

``mlp``
    The paper's dense network: 6 inputs → 4 × 1024 ReLU → 4 outputs, Adam, MSE,
    standardised inputs and outputs; one network per tool, trained with
    scikit-learn's ``MLPRegressor`` (no deep-learning framework needed).
``pinhole``
    Calibration + kinematics (the "slave calibration" idea of the older da
    Vinci AR paper): a rigid transform from each tool arm's base frame to the
    ECM base frame, the endoscope pose from the ECM kinematics -- the ECM arm
    pivots about its remote centre of motion (RCM), so the camera looks along
    the RCM → ECM-tip axis with a fixed hand-eye transform (roll included) --
    and pinhole intrinsics with radial/tangential distortion per camera plus
    the left→right stereo transform.  All fitted jointly by robust least
    squares on the training frames' 3D↔2D pairs.
``pinhole-sync``
    The same camera model plus one more physical parameter: the video latency
    (the image of row *i* shows the robot as it was ``latency`` frames
    earlier).  The kinematics are interpolated at that earlier time.
``hybrid``
    ``pinhole-sync`` plus a Gaussian-kernel ridge regression (scikit-learn's
    ``KernelRidge``, width and ridge by blocked ``GridSearchCV``), per tool, of
    what the physics misses (its residual on the training frames).
``mlp-sync``
    The paper's network fed the latency-aligned kinematics found by
    ``pinhole-sync``.

The interface is :class:`~ralpmr.tooltips.base.ProjectionModel`; each method
lives in its own module (``pinhole``, ``network``, ``hybrid``) and this module
builds and fits them by name.
"""

from ..errors import RalpmrError
from .base import ProjectionModel, aligned_samples, kinematics_at
from .data import ToolTipRecording
from .hybrid import HybridModel
from .network import MLPModel
from .pinhole import PinholeModel

__all__ = [
    "METHODS",
    "MODEL_CLASSES",
    "HybridModel",
    "MLPModel",
    "PinholeModel",
    "ProjectionModel",
    "aligned_samples",
    "fit_model",
    "kinematics_at",
    "make_model",
]

METHODS = ("mlp", "pinhole", "pinhole-sync", "hybrid", "mlp-sync")

# --------------------------------------------------------------------------- factory

MODEL_CLASSES: dict[str, type[ProjectionModel]] = {
    "mlp": MLPModel,
    "mlp-sync": MLPModel,
    "pinhole": PinholeModel,
    "pinhole-sync": PinholeModel,
    "hybrid": HybridModel,
}


def make_model(method: str, *, small: bool = False, **options) -> ProjectionModel:
    """A fresh, unfitted model of *method* (``small`` → a quick configuration for tests/demos)."""
    if method not in METHODS:
        raise RalpmrError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
    if method in ("mlp", "mlp-sync"):
        if small:
            options = {
                "hidden": (64, 64),
                "epochs": 40,
                "batch_size": 64,
                "lr": 3e-3,
                **options,
            }
        return MLPModel(**options)
    if small and method == "pinhole":
        options = {"max_nfev": 40, **options}
    if method == "pinhole":
        return PinholeModel(fit_latency=False, **options)
    if small:
        options = {"max_nfev": 40, "latency_step": 2.0, "max_latency_frames": 6.0, **options}
    if method == "pinhole-sync":
        return PinholeModel(fit_latency=True, **options)
    if small:
        options = {"base": PinholeModel(fit_latency=True, **options)}
    return HybridModel(**options)


def fit_model(
    method: str, rec: ToolTipRecording, frames, *, small: bool = False, split: str | None = None, **options
) -> ProjectionModel:
    """Fit *method* on the labelled samples of *frames*.

    ``mlp-sync`` first fits ``pinhole-sync`` to find the video latency and then
    trains the network on the kinematics aligned to it.  With ``split="random"``
    the networks train on every training frame (the paper's protocol),
    otherwise they keep the best epoch on 2 s runs of validation frames.
    """
    if method in ("mlp", "mlp-sync") and split is not None:
        options.setdefault("validation", "none" if split == "random" else "blocked")
    if method == "mlp-sync" and "latency_frames" not in options:
        sync = make_model("pinhole-sync", small=small)
        model = make_model("mlp-sync", small=small, **options)
        with _training_bar(method, sync, model):  # the latency fit, then the network on it: one bar
            model.latency_frames = sync.fit(rec, frames).latency_frames
            model.fit(rec, frames)
        model.method = "mlp-sync"
        return model
    model = make_model(method, small=small, **options)
    with _training_bar(method, model):
        return model.fit(rec, frames)


def _training_bar(method: str, *models: ProjectionModel):
    """A progress bar over the fitting units of *models* (epochs, solves), which tick it; see :mod:`ralpmr.progress`."""
    from ..progress import Steps

    steps = Steps(sum(m.fit_units() for m in models), desc=f"training {method}")
    for m in models:
        m.on_step = steps.next
    return steps
