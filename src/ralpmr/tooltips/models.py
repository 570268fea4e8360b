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

A model's state is a JSON-able ``meta`` dict plus named numpy arrays, so it
can be saved without pickle (see :mod:`ralpmr.tooltips.projector`).
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from sklearn.kernel_ridge import KernelRidge
from sklearn.metrics import make_scorer
from sklearn.metrics.pairwise import rbf_kernel
from sklearn.model_selection import GridSearchCV, GroupKFold
from sklearn.neural_network import MLPRegressor
from threadpoolctl import threadpool_limits

from ..errors import RalpmrError
from ..log import get_logger
from .data import TOOLS, Samples, ToolTipRecording, samples

log = get_logger("tooltips")

METHODS = ("mlp", "pinhole", "pinhole-sync", "hybrid", "mlp-sync")


# --------------------------------------------------------------------------- inputs


def kinematics_at(rec: ToolTipRecording, frames, latency_frames: float = 0.0):
    """Kinematics interpolated ``latency_frames`` before each frame (causal, clamped at the start).

    Returns
    -------
    tool_xyz : ndarray (N, 2, 3)
    camera_xyz : ndarray (N, 3)
    """
    t = np.asarray(frames, dtype=float) - float(latency_frames)
    t = np.clip(t, 0.0, rec.n_frames - 1.0)
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, rec.n_frames - 1)
    w = t - i0
    tool = rec.tool_xyz_mm[i0] * (1 - w)[:, None, None] + rec.tool_xyz_mm[i1] * w[:, None, None]
    cam = rec.camera_xyz_mm[i0] * (1 - w)[:, None] + rec.camera_xyz_mm[i1] * w[:, None]
    return tool, cam


def aligned_samples(rec: ToolTipRecording, frames=None, latency_frames: float = 0.0) -> Samples:
    """Labelled samples whose inputs are the kinematics ``latency_frames`` before each image."""
    s = samples(rec, frames)
    if latency_frames == 0.0:
        return s
    tool, cam = kinematics_at(rec, s.frame, latency_frames)
    return Samples(s.frame, s.tool, tool[np.arange(len(s)), s.tool], cam, s.pixels, s.n_skipped)


# --------------------------------------------------------------------------- base


class ProjectionModel(ABC):
    """Common interface: ``fit(rec, frames)``, ``predict(tool_xyz, camera_xyz, tool)``, state I/O."""

    method = ""

    def __init__(self):
        self.latency_frames = 0.0
        self.info: dict = {}

    @abstractmethod
    def fit(self, rec: ToolTipRecording, frames) -> ProjectionModel:
        """Fit on the labelled samples of *frames*; returns self."""

    @abstractmethod
    def predict(self, tool_xyz, camera_xyz, tool) -> np.ndarray:
        """Pixels ``(N, 2, 2)`` = ``[camera (left, right), (x, y)]`` for aligned kinematics."""

    def predict_frames(self, rec: ToolTipRecording, frames):
        """Predict the labelled samples of *frames*, feeding the kinematics the model expects.

        Returns ``(samples, predicted_pixels)``; the inputs are taken
        ``latency_frames`` before each image (only the past of the stream is used).
        """
        s = aligned_samples(rec, frames, self.latency_frames)
        return s, self.predict(s.tool_xyz, s.camera_xyz, s.tool)

    # state: a JSON-able dict and named arrays (no pickle)
    @abstractmethod
    def get_state(self) -> tuple[dict, dict]:
        """``(json-able metadata, named arrays)`` that :meth:`from_state` restores."""

    @classmethod
    @abstractmethod
    def from_state(cls, meta: dict, arrays: dict) -> ProjectionModel:
        """Rebuild a fitted model from :meth:`get_state`'s output."""


def _as_inputs(tool_xyz, camera_xyz, tool):
    tool_xyz = np.atleast_2d(np.asarray(tool_xyz, dtype=float))
    camera_xyz = np.atleast_2d(np.asarray(camera_xyz, dtype=float))
    camera_xyz = np.broadcast_to(camera_xyz, tool_xyz.shape)
    tool = np.broadcast_to(np.asarray(tool, dtype=int), tool_xyz.shape[:1])
    if tool_xyz.shape[-1] != 3:
        raise RalpmrError(f"tool_xyz must have 3 columns (x, y, z mm), got shape {tool_xyz.shape}")
    if np.any((tool < 0) | (tool >= len(TOOLS))):
        raise RalpmrError(f"tool index must be 0 ({TOOLS[0]}) or 1 ({TOOLS[1]})")
    return tool_xyz, camera_xyz, tool


# --------------------------------------------------------------------------- pinhole


def _rcm_rotation(camera_xyz: np.ndarray) -> np.ndarray:
    """Rotation of the ECM shaft: the smallest rotation taking the home axis (0, 0, -1) to RCM → tip.

    The ECM reports its tip in a frame centred on its remote centre of motion,
    so the tip position alone gives the shaft direction (yaw and pitch); the
    roll is constant in this recording and is absorbed by the hand-eye rotation.
    """
    d = camera_xyz / np.maximum(np.linalg.norm(camera_xyz, axis=1, keepdims=True), 1e-9)
    home = np.array([0.0, 0.0, -1.0])
    axis = np.cross(home, d)
    s = np.linalg.norm(axis, axis=1)
    angle = np.arctan2(s, d @ home)
    axis = axis / np.maximum(s, 1e-12)[:, None]
    return Rotation.from_rotvec(axis * angle[:, None]).as_matrix()


def _distort_project(xc: np.ndarray, intr: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy, k1, k2, p1, p2 = intr
    z = np.where(np.abs(xc[:, 2]) < 1e-6, 1e-6, xc[:, 2])
    x, y = xc[:, 0] / z, xc[:, 1] / z
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([fx * xd + cx, fy * yd + cy], axis=1)


# parameter layout: tool k rotvec+t (6 each), hand-eye rotvec+t (6), left intrinsics (8),
# right intrinsics (8), left→right rotvec+t (6)
_N_PARAMS = 6 * len(TOOLS) + 6 + 8 + 8 + 6


def _unpack(th):
    i = 0
    tools = []
    for _ in TOOLS:
        tools.append((Rotation.from_rotvec(th[i : i + 3]).as_matrix(), th[i + 3 : i + 6]))
        i += 6
    he = (Rotation.from_rotvec(th[i : i + 3]).as_matrix(), th[i + 3 : i + 6])
    i += 6
    kl, kr = th[i : i + 8], th[i + 8 : i + 16]
    i += 16
    lr = (Rotation.from_rotvec(th[i : i + 3]).as_matrix(), th[i + 3 : i + 6])
    return tools, he, kl, kr, lr


def _pinhole_predict(th, tool_xyz, camera_xyz, tool):
    tools, (Rh, th_), kl, kr, (Rlr, tlr) = _unpack(th)
    xe = np.empty_like(tool_xyz)
    for k, (R, t) in enumerate(tools):
        m = tool == k
        xe[m] = tool_xyz[m] @ R.T + t
    Re = _rcm_rotation(camera_xyz)
    xs = np.einsum("nji,nj->ni", Re, xe - camera_xyz)  # into the ECM tip frame
    xl = (xs - th_) @ Rh  # hand-eye: camera frame
    xr = xl @ Rlr.T + tlr
    return np.stack([_distort_project(xl, kl), _distort_project(xr, kr)], axis=1)


def _linear_tool_pose(tool_xyz, px, camera_xyz, M, f0, c0):
    """Tool base → ECM base pose from one camera's pixels, the camera rotations M being known.

    The projection constraints are linear in the 9 rotation entries and the
    translation (a DLT for a moving camera); the rotation is then projected
    onto SO(3) and the translation refitted.
    """
    xn = (px - c0) / f0
    rows, rhs = [], []
    for j in range(2):
        a = xn[:, j : j + 1] * M[:, 2] - M[:, j]
        rows.append(np.c_[(a[:, :, None] * tool_xyz[:, None, :]).reshape(len(a), 9), a])
        rhs.append((a * camera_xyz).sum(1))
    A, b = np.vstack(rows), np.concatenate(rhs)
    sol = np.linalg.lstsq(A, b, rcond=None)[0]
    U, _, Vt = np.linalg.svd(sol[:9].reshape(3, 3))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        return None
    t = np.linalg.lstsq(A[:, 9:], b - A[:, :9] @ R.ravel(), rcond=None)[0]
    xc = np.einsum("nij,nj->ni", M, tool_xyz @ R.T + t - camera_xyz)
    if np.median(xc[:, 2]) <= 0:
        return None
    err = np.linalg.norm(f0 * xc[:, :2] / xc[:, 2:] + c0 - px, axis=1)
    return R, t, float(np.median(err))


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pinhole_initial(s: Samples, image_size=(640, 480)):
    """Initial parameters: grid over hand-eye roll and focal length, linear tool poses."""
    c0 = np.array(image_size, dtype=float) / 2
    Re = _rcm_rotation(s.camera_xyz)
    best = None
    for roll in np.radians(np.arange(0, 360, 30)):
        Rh = np.diag([1.0, -1.0, -1.0]) @ _rz(roll)  # camera z along the shaft, roll unknown
        M = np.einsum("ij,nkj->nik", Rh.T, Re)  # ECM base → camera rotation per sample
        for f0 in (450.0, 650.0, 900.0):
            poses: list = []  # (R, t, median px) per tool, None where a tool has too few samples
            for k in range(len(TOOLS)):
                m = s.tool == k
                if m.sum() < 8:
                    poses.append(None)
                    continue
                poses.append(_linear_tool_pose(s.tool_xyz[m], s.pixels[m, 0], s.camera_xyz[m], M[m], f0, c0))
            if any(p is None for p in poses):
                continue
            score = sum(p[2] for p in poses)
            if best is None or score < best[0]:
                best = (score, Rh, f0, poses)
    if best is None:
        raise RalpmrError("pinhole model: could not initialise (too few labelled samples per tool?)")
    _, Rh, f0, poses = best
    th = []
    for R, t, _ in poses:
        th += list(Rotation.from_matrix(R).as_rotvec()) + list(t)
    th += list(Rotation.from_matrix(Rh).as_rotvec()) + [0.0, 0.0, 0.0]
    th += [f0, f0, c0[0], c0[1], 0, 0, 0, 0] * 2
    th += [0.0, 0.0, 0.0, -5.0, 0.0, 0.0]  # right camera ~5 mm to the right of the left one
    return np.asarray(th, dtype=float)


class PinholeModel(ProjectionModel):
    """Calibration + kinematics projection with an RCM-pivoting endoscope (see module doc).

    Parameters
    ----------
    fit_latency : bool
        Also fit the video latency (frames between the kinematics and the image).
    max_latency_frames : float
        Search range of the latency.
    """

    method = "pinhole"

    def __init__(
        self, fit_latency: bool = False, max_latency_frames: float = 8.0, max_nfev: int = 200, latency_step: float = 1.0
    ):
        super().__init__()
        self.latency_step = float(latency_step)
        self.fit_latency = bool(fit_latency)
        self.max_latency_frames = float(max_latency_frames)
        self.max_nfev = int(max_nfev)
        self.params = np.zeros(_N_PARAMS)
        if fit_latency:
            self.method = "pinhole-sync"

    def fit(self, rec, frames):
        t0 = time.perf_counter()
        with threadpool_limits(1):
            base = samples(rec, frames)
            if len(base) < 20:
                raise RalpmrError(f"pinhole model: only {len(base)} labelled samples to fit")
            lat0 = 0.0
            if self.fit_latency:
                # coarse scan with the linear initialisation, then refine jointly
                scores = {}
                for lat in np.arange(0.0, self.max_latency_frames + 1e-9, self.latency_step):
                    s = aligned_samples(rec, frames, lat)
                    th = _pinhole_initial(s)
                    th = self._solve(th, s, max_nfev=15)
                    r = _pinhole_predict(th, s.tool_xyz, s.camera_xyz, s.tool) - s.pixels
                    scores[f"{lat:g}"] = float(np.median(np.linalg.norm(r, axis=-1)))
                lat0 = float(min(scores, key=scores.get))
                log.info("pinhole-sync latency scan (frames → median px): %s", scores)
                self.info["latency_scan"] = scores
            s = aligned_samples(rec, frames, lat0)
            th = _pinhole_initial(s)
            th = self._solve(th, s, max_nfev=self.max_nfev)
            if self.fit_latency:
                th, lat = self._solve_with_latency(th, lat0, rec, base)
            else:
                lat = 0.0
        self.params, self.latency_frames = th, float(lat)
        s = aligned_samples(rec, frames, self.latency_frames)
        r = np.linalg.norm(self.predict(s.tool_xyz, s.camera_xyz, s.tool) - s.pixels, axis=-1)
        self.info.update(
            train_median_px=[float(v) for v in np.median(r, axis=0)],
            n_train=len(s),
            fit_s=time.perf_counter() - t0,
            latency_frames=self.latency_frames,
        )
        return self

    @staticmethod
    def _solve(th0, s: Samples, max_nfev: int):
        def residual(th):
            return (_pinhole_predict(th, s.tool_xyz, s.camera_xyz, s.tool) - s.pixels).ravel()

        sol = least_squares(residual, th0, loss="soft_l1", f_scale=3.0, x_scale="jac", max_nfev=max_nfev)
        return sol.x

    def _solve_with_latency(self, th0, lat0, rec, base: Samples):
        frames = base.frame
        idx = np.arange(len(base))

        def residual(x):
            tool, cam = kinematics_at(rec, frames, x[-1])
            return (_pinhole_predict(x[:-1], tool[idx, base.tool], cam, base.tool) - base.pixels).ravel()

        x0 = np.r_[th0, lat0]
        bounds = (np.r_[np.full(_N_PARAMS, -np.inf), 0.0], np.r_[np.full(_N_PARAMS, np.inf), self.max_latency_frames])
        sol = least_squares(
            residual,
            x0,
            loss="soft_l1",
            f_scale=3.0,
            x_scale="jac",
            bounds=bounds,
            diff_step=np.r_[np.full(_N_PARAMS, 1e-6), 1e-3],
            max_nfev=self.max_nfev,
        )
        return sol.x[:-1], float(sol.x[-1])

    def predict(self, tool_xyz, camera_xyz, tool):
        tool_xyz, camera_xyz, tool = _as_inputs(tool_xyz, camera_xyz, tool)
        return _pinhole_predict(self.params, tool_xyz, camera_xyz, tool)

    def camera_parameters(self) -> dict:
        """The fitted calibration, for inspection: intrinsics, distortion, stereo and hand-eye."""
        tools, (Rh, th_), kl, kr, (Rlr, tlr) = _unpack(self.params)
        names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
        return {
            "left": dict(zip(names, map(float, kl))),
            "right": dict(zip(names, map(float, kr))),
            "baseline_mm": float(np.linalg.norm(tlr)),
            "R_left_to_right_deg": float(np.degrees(np.linalg.norm(Rotation.from_matrix(Rlr).as_rotvec()))),
            "latency_frames": self.latency_frames,
        }

    def get_state(self):
        return (
            {"fit_latency": self.fit_latency, "latency_frames": self.latency_frames, "info": self.info},
            {"pinhole_params": self.params},
        )

    @classmethod
    def from_state(cls, meta, arrays):
        m = cls(fit_latency=meta.get("fit_latency", False))
        m.params = np.asarray(arrays["pinhole_params"], dtype=float)
        if m.params.shape != (_N_PARAMS,):
            raise RalpmrError(f"pinhole parameters have shape {m.params.shape}, expected ({_N_PARAMS},)")
        m.latency_frames = float(meta.get("latency_frames", 0.0))
        m.info = meta.get("info", {})
        return m


# --------------------------------------------------------------------------- dense network


def mlp_forward(coefs, intercepts, X) -> np.ndarray:
    """Output of a ReLU network with a linear output layer (what ``MLPRegressor.predict`` computes).

    Kept beside scikit-learn because a model file holds only the weight arrays
    (no pickle), and an ``MLPRegressor`` cannot be rebuilt from arrays through
    its public API.
    """
    h = np.asarray(X, dtype=np.float32)
    for i, (W, b) in enumerate(zip(coefs, intercepts)):
        h = h @ W + b
        if i < len(coefs) - 1:
            np.maximum(h, 0, out=h)
    return h


def batch_size_schedule(epoch: int, epochs: int, batch_size: int, final_batch_size: int) -> int:
    """Mini-batch size at *epoch* (1-based): doubles in equal stages from *batch_size* to *final_batch_size*.

    Growing the batch anneals Adam's gradient noise the way a decaying learning
    rate would (Smith et al. 2018, "Don't decay the learning rate, increase the
    batch size"); scikit-learn's Adam has no learning-rate schedule, but its
    ``batch_size`` may change between ``partial_fit`` epochs.
    """
    stages = max(int(round(np.log2(max(final_batch_size, batch_size) / batch_size))), 0) + 1
    stage = min((epoch - 1) * stages // max(epochs, 1), stages - 1)
    return int(batch_size * 2**stage)


def _fit_network(
    X,
    Y,
    Xval,
    Yval,
    *,
    hidden,
    epochs,
    batch_size,
    final_batch_size,
    lr,
    alpha,
    patience,
    seed,
    cpu_limit_s,
    on_epoch=None,
):
    """Adam on MSE with scikit-learn's ``MLPRegressor``, one ``partial_fit`` per epoch; best-validation weights.

    Returns ``(coefs, intercepts, history)``.
    """
    net = MLPRegressor(
        hidden_layer_sizes=hidden,
        activation="relu",
        solver="adam",
        alpha=alpha,
        batch_size=batch_size,
        learning_rate_init=lr,
        shuffle=True,
        random_state=seed,
    )
    X, Y = np.asarray(X, np.float32), np.asarray(Y, np.float32)
    Xval, Yval = np.asarray(Xval, np.float32), np.asarray(Yval, np.float32)
    best_loss, best_epoch, best = np.inf, 0, None
    hist: dict = {"val_loss": [], "cpu_s": []}
    t0 = time.process_time()
    epoch = 0
    for epoch in range(1, epochs + 1):
        net.set_params(batch_size=batch_size_schedule(epoch, epochs, batch_size, final_batch_size))
        net.partial_fit(X, Y)
        val = (
            float(((mlp_forward(net.coefs_, net.intercepts_, Xval) - Yval) ** 2).mean())
            if len(Xval)
            else float(net.loss_)
        )
        hist["val_loss"].append(val)
        hist["cpu_s"].append(time.process_time() - t0)
        if val < best_loss:
            best_loss, best_epoch = val, epoch
            best = ([c.copy() for c in net.coefs_], [b.copy() for b in net.intercepts_])
        if on_epoch is not None:
            on_epoch(epoch, net.coefs_, net.intercepts_)
        if epoch - best_epoch >= patience:
            break
        if cpu_limit_s is not None and hist["cpu_s"][-1] > cpu_limit_s:
            log.warning("network training stopped at the %.0f s CPU limit (epoch %d of %d)", cpu_limit_s, epoch, epochs)
            break
    hist.update(epochs_run=epoch, best_epoch=best_epoch, best_val_loss=best_loss, cpu_s=hist["cpu_s"][-1])
    return best[0], best[1], hist


class MLPModel(ProjectionModel):
    """The paper's dense network, one per tool (6 inputs → 4 × 1024 ReLU → 4 outputs), via scikit-learn.

    Parameters
    ----------
    hidden : tuple of int
        Hidden layer widths (paper: four of 1024).
    epochs : int
        Adam epochs per tool network (the paper: 500 at batch 256 on a GPU; here 150 epochs with
        batches of 64, 128 then 256 -- 1750 Adam steps -- fit the 5 min CPU budget).
    batch_size, final_batch_size : int
        The mini-batch starts at ``batch_size`` and doubles in equal stages of
        the epochs up to ``final_batch_size`` (see :func:`batch_size_schedule`).
    lr, alpha : float
        Adam step size and L2 penalty (the paper: plain MSE, ``alpha = 0``).
    patience : int
        Stop this many epochs after the best validation loss.
    cpu_limit_s : float or None
        Stop a tool's network after this much CPU time of the training process.
        The weights of the best validation epoch are kept either way.
    validation : {"blocked", "random"}
        How the 10 % validation frames are drawn from the training frames:
        2 s runs (``blocked``) or at random (``random``, the paper's protocol;
        use it with the ``random`` split).
    latency_frames : float
        Feed the kinematics this many frames before each image (``mlp-sync``).
    """

    method = "mlp"

    def __init__(
        self,
        hidden=(1024, 1024, 1024, 1024),
        epochs=150,
        batch_size=64,
        final_batch_size=256,
        lr=1e-3,
        alpha=0.0,
        patience=150,
        seed=0,
        latency_frames: float | None = 0.0,
        cpu_limit_s: float | None = 140.0,
        validation: str = "blocked",
    ):
        super().__init__()
        self.hidden = tuple(int(h) for h in hidden)
        self.epochs, self.batch_size, self.final_batch_size = int(epochs), int(batch_size), int(final_batch_size)
        self.lr, self.alpha, self.patience, self.seed = float(lr), float(alpha), int(patience), int(seed)
        self.cpu_limit_s = cpu_limit_s
        if validation not in ("random", "blocked"):
            raise RalpmrError(f"validation must be 'random' or 'blocked', not {validation!r}")
        self.validation = validation
        self.latency_frames = 0.0 if latency_frames is None else float(latency_frames)
        self.weights: list[tuple[list[np.ndarray], list[np.ndarray]]] = []
        self.scalers: dict = {}
        if self.latency_frames:
            self.method = "mlp-sync"

    def _validation_frames(self, frames: np.ndarray) -> np.ndarray:
        # drawn like the test frames: a random 10 % (the paper's protocol) or every tenth 2 s run
        # (then they are not copies of their training neighbours)
        if self.validation == "random":
            return np.random.default_rng(self.seed).permutation(frames)[: len(frames) // 10]
        return frames[(frames // 20) % 10 == 3]

    def fit(self, rec, frames, on_epoch=None):
        """Fit one network per tool; ``on_epoch(tool, epoch, predict)`` is called after every epoch.

        ``predict(tool_xyz, camera_xyz)`` gives that epoch's pixels ``(N, 2, 2)``
        (for learning curves; see ``benchmarks/tooltips.py``).
        """
        t0, c0 = time.perf_counter(), time.process_time()
        frames = np.sort(np.asarray(frames, dtype=int))
        s = aligned_samples(rec, frames, self.latency_frames)
        is_val = np.isin(s.frame, self._validation_frames(frames))
        self.weights, hists = [], []
        scalers: dict = {"x_mean": [], "x_scale": [], "y_mean": [], "y_scale": []}
        with threadpool_limits(1):  # small dense problems run fastest on one BLAS thread on a shared machine
            for k in range(len(TOOLS)):
                mk = s.tool == k
                X, Y = np.c_[s.tool_xyz[mk], s.camera_xyz[mk]], s.pixels[mk].reshape(-1, 4)
                mu, sd, my, sy = X.mean(0), X.std(0) + 1e-9, Y.mean(0), Y.std(0) + 1e-9
                for key, val in zip(scalers, (mu, sd, my, sy)):
                    scalers[key].append(val)
                callback = None
                if on_epoch is not None:

                    def callback(epoch, coefs, intercepts, k=k, mu=mu, sd=sd, my=my, sy=sy):
                        on_epoch(
                            k,
                            epoch,
                            lambda t, c: (mlp_forward(coefs, intercepts, (np.c_[t, c] - mu) / sd) * sy + my).reshape(
                                -1, 2, 2
                            ),
                        )

                v = is_val[mk]
                coefs, intercepts, hist = _fit_network(
                    (X[~v] - mu) / sd,
                    (Y[~v] - my) / sy,
                    (X[v] - mu) / sd,
                    (Y[v] - my) / sy,
                    hidden=self.hidden,
                    epochs=self.epochs,
                    batch_size=self.batch_size,
                    final_batch_size=self.final_batch_size,
                    lr=self.lr,
                    alpha=self.alpha,
                    patience=self.patience,
                    seed=self.seed + k,
                    cpu_limit_s=self.cpu_limit_s,
                    on_epoch=callback,
                )
                self.weights.append((coefs, intercepts))
                hists.append(hist)
        self.scalers = {key: np.array(vals) for key, vals in scalers.items()}
        self.info.update(
            epochs_run=[h["epochs_run"] for h in hists],
            best_epoch=[h["best_epoch"] for h in hists],
            best_val_loss=[h["best_val_loss"] for h in hists],
            fit_s=time.perf_counter() - t0,
            fit_cpu_s=time.process_time() - c0,
            val_loss=[h["val_loss"] for h in hists],
            hidden=list(self.hidden),
            n_train=int((~is_val).sum()),
            n_val=int(is_val.sum()),
        )
        return self

    def predict(self, tool_xyz, camera_xyz, tool):
        tool_xyz, camera_xyz, tool = _as_inputs(tool_xyz, camera_xyz, tool)
        out = np.empty((len(tool_xyz), 4))
        for k, (coefs, intercepts) in enumerate(self.weights):
            m = tool == k
            if not m.any():
                continue
            X = (np.c_[tool_xyz[m], camera_xyz[m]] - self.scalers["x_mean"][k]) / self.scalers["x_scale"][k]
            out[m] = mlp_forward(coefs, intercepts, X) * self.scalers["y_scale"][k] + self.scalers["y_mean"][k]
        return out.reshape(-1, 2, 2)

    def get_state(self):
        arrays = dict(self.scalers)
        for k, (coefs, intercepts) in enumerate(self.weights):
            for i, (W, b) in enumerate(zip(coefs, intercepts)):
                arrays[f"net{k}_W{i}"], arrays[f"net{k}_b{i}"] = W, b
        info = {key: val for key, val in self.info.items() if key != "val_loss"}  # curves stay in memory
        meta = {
            "hidden": list(self.hidden),
            "latency_frames": self.latency_frames,
            "validation": self.validation,
            "info": info,
        }
        return meta, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        m = cls(hidden=meta.get("hidden", ()), latency_frames=meta.get("latency_frames", 0.0))
        m.scalers = {k: np.asarray(arrays[k], float) for k in ("x_mean", "x_scale", "y_mean", "y_scale")}
        for k in range(len(TOOLS)):
            n = sum(1 for key in arrays if key.startswith(f"net{k}_W"))
            if n == 0:
                raise RalpmrError(f"network weights net{k}_W* missing from the model file")
            m.weights.append(
                (
                    [np.asarray(arrays[f"net{k}_W{i}"], np.float32) for i in range(n)],
                    [np.asarray(arrays[f"net{k}_b{i}"], np.float32) for i in range(n)],
                )
            )
        m.info = meta.get("info", {})
        return m


# --------------------------------------------------------------------------- hybrid


def _median_pair_error(y_true, y_pred) -> float:
    """Median Euclidean error over (sample, camera) of 4-column ``[lx, ly, rx, ry]`` pixel targets."""
    return float(np.median(np.linalg.norm((np.asarray(y_true) - y_pred).reshape(-1, 2, 2), axis=-1)))


class HybridModel(ProjectionModel):
    """``pinhole-sync`` plus a kernel ridge regression of its residual, per tool.

    The residual model's inputs are the standardised tool and camera
    positions; its width and ridge are chosen by scikit-learn's
    ``GridSearchCV`` over ``KernelRidge`` with ``GroupKFold`` on 10 s blocks of
    training frames (so a fold never validates on the neighbours of its
    training frames), scored by the median pixel error; with too little
    evidence it shrinks to the physics.
    """

    method = "hybrid"
    GAMMAS = (0.05, 0.2, 0.8)
    ALPHAS = (0.1, 1.0, 10.0)
    CV_FOLDS = 5
    CV_BLOCK_FRAMES = 100
    #: residuals beyond this (px) are gross label errors: clipped before regressing
    CLIP_PX = 40.0

    def __init__(self, base: PinholeModel | None = None, max_nfev: int = 200):
        super().__init__()
        self.base = base
        self.max_nfev = max_nfev
        self.kr: dict = {}

    def fit(self, rec, frames):
        t0 = time.perf_counter()
        if self.base is None:
            self.base = PinholeModel(fit_latency=True, max_nfev=self.max_nfev)
        if "n_train" not in self.base.info:  # not fitted yet (a fitted base may be shared)
            self.base.fit(rec, frames)
        self.latency_frames = self.base.latency_frames
        s, pred = self.base.predict_frames(rec, frames)
        resid = np.clip((s.pixels - pred).reshape(-1, 4), -self.CLIP_PX, self.CLIP_PX)
        X = np.c_[s.tool_xyz, s.camera_xyz]
        arrays, chosen = {}, []
        search = GridSearchCV(
            KernelRidge(kernel="rbf"),
            {"gamma": list(self.GAMMAS), "alpha": list(self.ALPHAS)},
            scoring=make_scorer(_median_pair_error, greater_is_better=False),
            cv=GroupKFold(n_splits=self.CV_FOLDS),
        )
        with threadpool_limits(1):
            for k in range(len(TOOLS)):
                mk = s.tool == k
                mu, sd = X[mk].mean(0), X[mk].std(0) + 1e-9
                Z = (X[mk] - mu) / sd
                search.fit(Z, resid[mk], groups=s.frame[mk] // self.CV_BLOCK_FRAMES)
                best = search.best_estimator_
                arrays.update(
                    {
                        f"kr{k}_Z": Z,
                        f"kr{k}_coef": best.dual_coef_,
                        f"kr{k}_mean": mu,
                        f"kr{k}_scale": sd,
                        f"kr{k}_gamma": np.array(best.gamma),
                    }
                )
                chosen.append({**search.best_params_, "cv_median_px": -float(search.best_score_)})
        self.kr = arrays
        self.info.update(base=self.base.info, kernel_ridge=chosen, fit_s=time.perf_counter() - t0)
        return self

    def predict(self, tool_xyz, camera_xyz, tool):
        tool_xyz, camera_xyz, tool = _as_inputs(tool_xyz, camera_xyz, tool)
        out = self.base.predict(tool_xyz, camera_xyz, tool).reshape(-1, 4)
        X = np.c_[tool_xyz, camera_xyz]
        for k in range(len(TOOLS)):
            m = tool == k
            if not m.any():
                continue
            Z = (X[m] - self.kr[f"kr{k}_mean"]) / self.kr[f"kr{k}_scale"]
            out[m] += rbf_kernel(Z, self.kr[f"kr{k}_Z"], gamma=float(self.kr[f"kr{k}_gamma"])) @ self.kr[f"kr{k}_coef"]
        return out.reshape(-1, 2, 2)

    def get_state(self):
        bmeta, barrays = self.base.get_state()
        return {"base": bmeta, "latency_frames": self.latency_frames, "info": self.info}, {**barrays, **self.kr}

    @classmethod
    def from_state(cls, meta, arrays):
        m = cls(base=PinholeModel.from_state(meta["base"], arrays))
        m.latency_frames = m.base.latency_frames
        m.kr = {k: np.asarray(v) for k, v in arrays.items() if k.startswith("kr")}
        m.info = meta.get("info", {})
        return m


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
                "final_batch_size": 64,
                "lr": 3e-3,
                "patience": 10,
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
    the networks validate on random frames (the paper's protocol), otherwise on
    2 s runs.
    """
    if method in ("mlp", "mlp-sync") and split is not None:
        options.setdefault("validation", "random" if split == "random" else "blocked")
    if method == "mlp-sync" and "latency_frames" not in options:
        lat = make_model("pinhole-sync", small=small).fit(rec, frames).latency_frames
        options["latency_frames"] = lat
        model = make_model("mlp-sync", small=small, **options).fit(rec, frames)
        model.method = "mlp-sync"
        return model
    return make_model(method, small=small, **options).fit(rec, frames)
