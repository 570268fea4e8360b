"""Projection models: robot kinematics (tool tip + endoscope tip) → tip pixels in both images.

All models map, per tool, the tip position (mm, in the tool arm's base frame)
and the endoscope (ECM) tip position (mm, in the ECM base frame) to the tip's
pixel in the left and the right image, ``(N, 2, 2)`` as ``[camera, xy]``.

``mlp``
    The paper's dense network: 6 inputs → 4 × 1024 ReLU → 4 outputs, Adam, MSE,
    standardised inputs and outputs; one network per tool.  Implemented in
    numpy (float32) so that it needs no deep-learning framework.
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
    ``pinhole-sync`` plus a Gaussian-kernel ridge regression, per tool, of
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

from ..errors import RalpmrError
from ..log import get_logger
from .data import TOOLS, Samples, ToolTipRecording, samples

log = get_logger("tooltips")

METHODS = ("mlp", "pinhole", "pinhole-sync", "hybrid", "mlp-sync")


def _blas_single_thread():
    """Small dense problems run far faster on one BLAS thread on a shared machine."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl ships with scikit-learn
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1)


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
    def fit(self, rec: ToolTipRecording, frames) -> "ProjectionModel":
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
    def from_state(cls, meta: dict, arrays: dict) -> "ProjectionModel":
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
        tools.append((Rotation.from_rotvec(th[i:i + 3]).as_matrix(), th[i + 3:i + 6]))
        i += 6
    he = (Rotation.from_rotvec(th[i:i + 3]).as_matrix(), th[i + 3:i + 6])
    i += 6
    kl, kr = th[i:i + 8], th[i + 8:i + 16]
    i += 16
    lr = (Rotation.from_rotvec(th[i:i + 3]).as_matrix(), th[i + 3:i + 6])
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
        a = xn[:, j:j + 1] * M[:, 2] - M[:, j]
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
            poses = []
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

    def __init__(self, fit_latency: bool = False, max_latency_frames: float = 8.0, max_nfev: int = 200,
                 latency_step: float = 1.0):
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
        with _blas_single_thread():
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
        self.info.update(train_median_px=[float(v) for v in np.median(r, axis=0)],
                         n_train=len(s), fit_s=time.perf_counter() - t0, latency_frames=self.latency_frames)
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
        sol = least_squares(residual, x0, loss="soft_l1", f_scale=3.0, x_scale="jac", bounds=bounds,
                            diff_step=np.r_[np.full(_N_PARAMS, 1e-6), 1e-3], max_nfev=self.max_nfev)
        return sol.x[:-1], float(sol.x[-1])

    def predict(self, tool_xyz, camera_xyz, tool):
        tool_xyz, camera_xyz, tool = _as_inputs(tool_xyz, camera_xyz, tool)
        return _pinhole_predict(self.params, tool_xyz, camera_xyz, tool)

    def camera_parameters(self) -> dict:
        """The fitted calibration, for inspection: intrinsics, distortion, stereo and hand-eye."""
        tools, (Rh, th_), kl, kr, (Rlr, tlr) = _unpack(self.params)
        names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
        return {
            "left": dict(zip(names, map(float, kl))), "right": dict(zip(names, map(float, kr))),
            "baseline_mm": float(np.linalg.norm(tlr)),
            "R_left_to_right_deg": float(np.degrees(np.linalg.norm(Rotation.from_matrix(Rlr).as_rotvec()))),
            "latency_frames": self.latency_frames,
        }

    def get_state(self):
        return ({"fit_latency": self.fit_latency, "latency_frames": self.latency_frames, "info": self.info},
                {"pinhole_params": self.params})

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

class NumpyMLP:
    """A ReLU multilayer perceptron trained with Adam on MSE (float32 numpy).

    Parameters
    ----------
    sizes : sequence of int
        Layer widths, input first, output last (the paper: 6, 1024, 1024, 1024, 1024, 4).
    seed : int
    """

    def __init__(self, sizes, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.sizes = tuple(int(s) for s in sizes)
        self.W = [(rng.standard_normal((a, b)) * np.sqrt(2.0 / a)).astype(np.float32)
                  for a, b in zip(self.sizes[:-1], self.sizes[1:])]
        self.b = [np.zeros(b, np.float32) for b in self.sizes[1:]]

    def forward(self, x):
        h = np.asarray(x, dtype=np.float32)
        for i, (W, b) in enumerate(zip(self.W, self.b)):
            h = h @ W + b
            if i < len(self.W) - 1:
                np.maximum(h, 0, out=h)
        return h

    def fit(self, X, Y, Xval=None, Yval=None, *, epochs=200, batch_size=64, lr=3e-4, dropout=0.0,
            patience=25, seed=0, time_limit_s=None):
        """Train; keeps the weights of the best validation epoch.  Returns a history dict."""
        rng = np.random.default_rng(seed)
        X = np.asarray(X, np.float32)
        Y = np.asarray(Y, np.float32)
        params = self.W + self.b
        m = [np.zeros_like(p) for p in params]
        v = [np.zeros_like(p) for p in params]
        beta1, beta2, eps = 0.9, 0.999, 1e-8
        step = 0
        best = (np.inf, 0, [p.copy() for p in params])
        hist = {"train_loss": [], "val_loss": []}
        t0 = time.perf_counter()
        L = len(self.W)
        for epoch in range(1, epochs + 1):
            order = rng.permutation(len(X))
            tot = 0.0
            for start in range(0, len(X), batch_size):
                bi = order[start:start + batch_size]
                acts, masks = [X[bi]], []
                h = acts[0]
                for i in range(L):
                    h = h @ self.W[i] + self.b[i]
                    if i < L - 1:
                        np.maximum(h, 0, out=h)
                        if dropout > 0:
                            keep = (rng.random(h.shape) >= dropout).astype(np.float32) / (1 - dropout)
                            h = h * keep
                            masks.append(keep)
                        else:
                            masks.append(None)
                    acts.append(h)
                diff = acts[-1] - Y[bi]
                tot += float((diff ** 2).sum())
                g = 2.0 * diff / diff.size
                grads_W, grads_b = [None] * L, [None] * L
                for i in range(L - 1, -1, -1):
                    grads_W[i] = acts[i].T @ g
                    grads_b[i] = g.sum(0)
                    if i > 0:
                        g = g @ self.W[i].T
                        if masks[i - 1] is not None:
                            g *= masks[i - 1]
                        g *= acts[i] > 0
                step += 1
                lr_t = lr * np.sqrt(1 - beta2 ** step) / (1 - beta1 ** step)
                for j, (p, gr) in enumerate(zip(params, grads_W + grads_b)):
                    m[j] *= beta1
                    m[j] += (1 - beta1) * gr
                    v[j] *= beta2
                    v[j] += (1 - beta2) * gr * gr
                    p -= lr_t * m[j] / (np.sqrt(v[j]) + eps)
            hist["train_loss"].append(tot / Y.size)
            if Xval is not None and len(Xval):
                val = float(((self.forward(Xval) - Yval) ** 2).mean())
            else:
                val = hist["train_loss"][-1]
            hist["val_loss"].append(val)
            if val < best[0]:
                best = (val, epoch, [p.copy() for p in params])
            if epoch - best[1] >= patience:
                break
            if time_limit_s is not None and time.perf_counter() - t0 > time_limit_s:
                log.warning("network training stopped at the %.0f s limit (epoch %d)", time_limit_s, epoch)
                break
        for p, bp in zip(params, best[2]):
            p[...] = bp
        hist.update(epochs_run=epoch, best_epoch=best[1], best_val_loss=best[0])
        return hist

    def arrays(self, prefix):
        out = {}
        for i, (W, b) in enumerate(zip(self.W, self.b)):
            out[f"{prefix}W{i}"], out[f"{prefix}b{i}"] = W, b
        return out

    @classmethod
    def from_arrays(cls, arrays, prefix):
        n = sum(1 for k in arrays if k.startswith(f"{prefix}W"))
        if n == 0:
            raise RalpmrError(f"network weights {prefix}W* missing from the model file")
        net = cls.__new__(cls)
        net.W = [np.asarray(arrays[f"{prefix}W{i}"], np.float32) for i in range(n)]
        net.b = [np.asarray(arrays[f"{prefix}b{i}"], np.float32) for i in range(n)]
        net.sizes = (net.W[0].shape[0],) + tuple(W.shape[1] for W in net.W)
        return net


class MLPModel(ProjectionModel):
    """The paper's dense network, one per tool (6 inputs → hidden ReLU layers → 4 outputs).

    Parameters
    ----------
    hidden : tuple of int
        Hidden layer widths (paper: four of 1024).
    epochs, batch_size, lr, dropout, patience, time_limit_s :
        Adam training settings; training stops ``patience`` epochs after the
        best validation loss, or at the time limit (per tool network), and
        keeps the best-validation weights.
    validation : {"blocked", "random"}
        How the 10 % validation frames are drawn from the training frames:
        2 s runs (``blocked``) or at random (``random``, the paper's protocol;
        use it with the ``random`` split).
    latency_frames : float
        Feed the kinematics this many frames before each image (``mlp-sync``).
    """

    method = "mlp"

    def __init__(self, hidden=(1024, 1024, 1024, 1024), epochs=300, batch_size=256, lr=1e-3, dropout=0.0,
                 patience=30, seed=0, latency_frames: float | None = 0.0, time_limit_s=240.0,
                 validation: str = "blocked"):
        super().__init__()
        self.hidden = tuple(int(h) for h in hidden)
        self.epochs, self.batch_size, self.lr = int(epochs), int(batch_size), float(lr)
        self.dropout, self.patience, self.seed = float(dropout), int(patience), int(seed)
        self.time_limit_s = time_limit_s
        if validation not in ("random", "blocked"):
            raise RalpmrError(f"validation must be 'random' or 'blocked', not {validation!r}")
        self.validation = validation
        self.latency_frames = 0.0 if latency_frames is None else float(latency_frames)
        self.nets: list[NumpyMLP] = []
        self.scalers: dict = {}
        if self.latency_frames:
            self.method = "mlp-sync"

    def fit(self, rec, frames):
        t0 = time.perf_counter()
        frames = np.sort(np.asarray(frames, dtype=int))
        # validation frames drawn like the test frames: a random 10 % (the paper's protocol) or
        # every tenth 2 s run (then they are not copies of their training neighbours)
        if self.validation == "random":
            val_frames = np.random.default_rng(self.seed).permutation(frames)[: len(frames) // 10]
        else:
            val_frames = frames[(frames // 20) % 10 == 3]
        s = aligned_samples(rec, frames, self.latency_frames)
        is_val = np.isin(s.frame, val_frames)
        self.nets, xm, xs, ym, ys = [], [], [], [], []
        hist_all = []
        with _blas_single_thread():
            for k in range(len(TOOLS)):
                mk = s.tool == k
                X = np.c_[s.tool_xyz[mk], s.camera_xyz[mk]]
                Y = s.pixels[mk].reshape(-1, 4)
                mu, sd = X.mean(0), X.std(0) + 1e-9
                my, sy = Y.mean(0), Y.std(0) + 1e-9
                net = NumpyMLP((6,) + self.hidden + (4,), seed=self.seed + k)
                v = is_val[mk]
                hist = net.fit((X[~v] - mu) / sd, (Y[~v] - my) / sy, (X[v] - mu) / sd, (Y[v] - my) / sy,
                               epochs=self.epochs, batch_size=self.batch_size, lr=self.lr, dropout=self.dropout,
                               patience=self.patience, seed=self.seed + k, time_limit_s=self.time_limit_s)
                hist_all.append(hist)
                self.nets.append(net)
                xm.append(mu), xs.append(sd), ym.append(my), ys.append(sy)
        self.scalers = {"x_mean": np.array(xm), "x_scale": np.array(xs), "y_mean": np.array(ym), "y_scale": np.array(ys)}
        self.info.update(epochs_run=[h["epochs_run"] for h in hist_all], best_epoch=[h["best_epoch"] for h in hist_all],
                         best_val_loss=[h["best_val_loss"] for h in hist_all], fit_s=time.perf_counter() - t0,
                         hidden=list(self.hidden), n_train=int((~is_val).sum()), n_val=int(is_val.sum()))
        return self

    def predict(self, tool_xyz, camera_xyz, tool):
        tool_xyz, camera_xyz, tool = _as_inputs(tool_xyz, camera_xyz, tool)
        out = np.empty((len(tool_xyz), 4))
        for k, net in enumerate(self.nets):
            m = tool == k
            if not m.any():
                continue
            X = (np.c_[tool_xyz[m], camera_xyz[m]] - self.scalers["x_mean"][k]) / self.scalers["x_scale"][k]
            out[m] = net.forward(X) * self.scalers["y_scale"][k] + self.scalers["y_mean"][k]
        return out.reshape(-1, 2, 2)

    def get_state(self):
        arrays = dict(self.scalers)
        for k, net in enumerate(self.nets):
            arrays.update(net.arrays(f"net{k}_"))
        meta = {"hidden": list(self.hidden), "latency_frames": self.latency_frames, "validation": self.validation,
                "info": self.info}
        return meta, arrays

    @classmethod
    def from_state(cls, meta, arrays):
        m = cls(hidden=meta.get("hidden", ()), latency_frames=meta.get("latency_frames", 0.0))
        m.scalers = {k: np.asarray(arrays[k], float) for k in ("x_mean", "x_scale", "y_mean", "y_scale")}
        m.nets = [NumpyMLP.from_arrays(arrays, f"net{k}_") for k in range(len(TOOLS))]
        m.info = meta.get("info", {})
        return m


# --------------------------------------------------------------------------- hybrid

def _rbf(A, B, gamma):
    d2 = (A * A).sum(1)[:, None] + (B * B).sum(1)[None, :] - 2 * A @ B.T
    return np.exp(-gamma * np.maximum(d2, 0))


class HybridModel(ProjectionModel):
    """``pinhole-sync`` plus a kernel ridge regression of its residual, per tool.

    The residual model's inputs are the standardised tool and camera
    positions; its width and ridge are chosen by blocked cross-validation on the
    training frames, so with too little evidence it shrinks to the physics.
    """

    method = "hybrid"
    GAMMAS = (0.05, 0.2, 0.8)
    ALPHAS = (0.1, 1.0, 10.0)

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
        resid = (s.pixels - pred).reshape(-1, 4)
        X = np.c_[s.tool_xyz, s.camera_xyz]
        arrays, chosen = {}, []
        with _blas_single_thread():
            for k in range(len(TOOLS)):
                mk = s.tool == k
                mu, sd = X[mk].mean(0), X[mk].std(0) + 1e-9
                Z, R, fr = (X[mk] - mu) / sd, resid[mk], s.frame[mk]
                # robustness: clip gross label errors before regressing
                R = np.clip(R, -40, 40)
                fold = (fr // 100) % 5
                best = None
                for g in self.GAMMAS:
                    for a in self.ALPHAS:
                        errs = []
                        for f in range(5):
                            te = fold == f
                            if te.sum() == 0 or (~te).sum() == 0:
                                continue
                            K = _rbf(Z[~te], Z[~te], g)
                            c = np.linalg.solve(K + a * np.eye(len(K)), R[~te])
                            e = s.pixels[mk][te].reshape(-1, 4) - pred[mk][te].reshape(-1, 4) - _rbf(Z[te], Z[~te], g) @ c
                            errs.append(np.linalg.norm(e.reshape(-1, 2, 2), axis=-1).ravel())
                        score = float(np.median(np.concatenate(errs)))
                        if best is None or score < best[0]:
                            best = (score, g, a)
                _, g, a = best
                K = _rbf(Z, Z, g)
                c = np.linalg.solve(K + a * np.eye(len(K)), R)
                arrays.update({f"kr{k}_Z": Z, f"kr{k}_coef": c, f"kr{k}_mean": mu, f"kr{k}_scale": sd,
                               f"kr{k}_gamma": np.array(g)})
                chosen.append({"gamma": g, "alpha": a, "cv_median_px": best[0]})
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
            out[m] += _rbf(Z, self.kr[f"kr{k}_Z"], float(self.kr[f"kr{k}_gamma"])) @ self.kr[f"kr{k}_coef"]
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

MODEL_CLASSES = {"mlp": MLPModel, "mlp-sync": MLPModel, "pinhole": PinholeModel,
                 "pinhole-sync": PinholeModel, "hybrid": HybridModel}


def make_model(method: str, *, small: bool = False, **options) -> ProjectionModel:
    """A fresh, unfitted model of *method* (``small`` → a quick configuration for tests/demos)."""
    if method not in METHODS:
        raise RalpmrError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
    if method in ("mlp", "mlp-sync"):
        if small:
            options = {"hidden": (64, 64), "epochs": 40, "batch_size": 64, "lr": 3e-3, "patience": 10, **options}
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


def fit_model(method: str, rec: ToolTipRecording, frames, *, small: bool = False, split: str | None = None,
              **options) -> ProjectionModel:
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
