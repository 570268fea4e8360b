"""``pinhole`` / ``pinhole-sync``: calibration + kinematics with an RCM-pivoting endoscope.

A rigid transform from each tool arm's base frame to the ECM base frame, the
endoscope pose from the ECM kinematics (the ECM arm pivots about its remote
centre of motion, so the camera looks along the RCM → ECM-tip axis with a fixed
hand-eye transform, roll included), pinhole intrinsics with radial/tangential
distortion per camera and the left→right stereo transform, all fitted jointly
by robust least squares on the training frames' 3D↔2D pairs.  ``pinhole-sync``
also fits the video latency (the image of row *i* shows the robot as it was
``latency`` frames earlier).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from ..errors import RalpmrError
from ..log import get_logger
from .base import ProjectionModel, aligned_samples, check_inputs, kinematics_at
from .data import TOOLS, Samples, samples

log = get_logger("tooltips")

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

    def _latency_scan(self) -> np.ndarray:
        return np.arange(0.0, self.max_latency_frames + 1e-9, self.latency_step) if self.fit_latency else np.zeros(0)

    def fit_units(self) -> int:
        return len(self._latency_scan()) + 1 + int(self.fit_latency)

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
                for lat in self._latency_scan():
                    s = aligned_samples(rec, frames, lat)
                    th = _pinhole_initial(s)
                    th = self._solve(th, s, max_nfev=15)
                    r = _pinhole_predict(th, s.tool_xyz, s.camera_xyz, s.tool) - s.pixels
                    scores[f"{lat:g}"] = float(np.median(np.linalg.norm(r, axis=-1)))
                    self._step(f"latency {lat:g} frames")
                lat0 = float(min(scores, key=scores.get))
                log.info("pinhole-sync latency scan (frames → median px): %s", scores)
                self.info["latency_scan"] = scores
            s = aligned_samples(rec, frames, lat0)
            th = _pinhole_initial(s)
            th = self._solve(th, s, max_nfev=self.max_nfev)
            self._step("pinhole fit")
            if self.fit_latency:
                th, lat = self._solve_with_latency(th, lat0, rec, base)
                self._step("pinhole + latency fit")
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
        tool_xyz, camera_xyz, tool = check_inputs(tool_xyz, camera_xyz, tool)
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
