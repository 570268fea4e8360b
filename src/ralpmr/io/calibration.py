"""Stereo calibration files: ralpmr's ``calibration.json`` and ROS ``camera_info`` YAML.

Conventions are OpenCV's, in millimetres: a point in the left camera frame maps to
the right camera frame as ``x_right = R @ x_left + T``.  JSON schema::

    {"image_size": [w, h],
     "left":  {"K": 3x3, "dist": [k1, k2, p1, p2, k3, ...]},
     "right": {"K": 3x3, "dist": [...]},
     "R": 3x3, "T": [3], "rms_px": float}
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputDataError
from ..log import get_logger
from .atomic import atomic_write_json, atomic_write_text
from .json import read_json_object

log = get_logger("calibration")

#: distortion vector lengths OpenCV accepts (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]])
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)
#: |R^T R - I| above this is not a rotation (sheared or scaled)
ORTHONORMAL_TOL = 1e-6
#: a stereo endoscope's baseline is 3–6 mm; outside this range a warning asks to check the board size
PLAUSIBLE_BASELINE_MM = (1.0, 20.0)


def check_calibration_geometry(cal: StereoCalibration, where) -> list[str]:
    """Validate a calibration as geometry, not only as JSON.

    Errors (raised): a distortion vector whose length OpenCV does not accept (4, 5, 8,
    12 or 14), a camera matrix that is not ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with
    ``fx, fy > 0``, an ``R`` that is not orthonormal within 1e-6 with det +1, and ``T = 0``.

    Parameters
    ----------
    cal
        The calibration.
    where
        The file it came from (named in every message).

    Returns
    -------
    list of str
        Warnings: a baseline ``|T|`` outside 1–20 mm (an endoscope's is 3–6 mm; a wrong
        ``--square-mm`` scales it).

    Raises
    ------
    InputDataError
        One line naming *where* and the problem.
    """
    for name, cam in (("left", cal.left), ("right", cal.right)):
        n = len(cam.dist)
        if n not in DISTORTION_LENGTHS:
            raise InputDataError(f"{name}.dist has {n} coefficients; OpenCV accepts 4, 5, 8, 12 or 14", path=where)
        if not np.all(np.isfinite(cam.dist)):
            raise InputDataError(f"{name}.dist has non-finite values", path=where)
        K = cam.K
        if not (K[0, 0] > 0 and K[1, 1] > 0) or np.abs(K[2] - [0, 0, 1]).max() > 1e-9 or K[1, 0] != 0:
            raise InputDataError(
                f"{name}.K is not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", path=where
            )
    err = float(np.abs(cal.R.T @ cal.R - np.eye(3)).max())
    if err > ORTHONORMAL_TOL:
        raise InputDataError(
            f"R is not a rotation: R^T R differs from I by {err:.2g} (sheared or scaled; "
            f"tolerance {ORTHONORMAL_TOL:g})",
            path=where,
        )
    if np.linalg.det(cal.R) < 0:
        raise InputDataError("R is a reflection (det -1), not a rotation", path=where)
    baseline = cal.baseline_mm
    if baseline <= 0:
        raise InputDataError("T is zero: the two cameras are at the same place (no stereo baseline)", path=where)
    lo, hi = PLAUSIBLE_BASELINE_MM
    if not lo <= baseline <= hi:
        return [
            f"stereo baseline |T| = {baseline:.2f} mm is outside the {lo:g}–{hi:g} mm of an endoscope "
            f"(3–6 mm is usual): check the checkerboard square size"
        ]
    return []


@dataclass
class CameraIntrinsics:
    """Pinhole intrinsics ``K`` (3×3, px) and OpenCV distortion coefficients."""

    K: np.ndarray
    dist: np.ndarray

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=float).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=float).ravel()


@dataclass
class StereoCalibration:
    """A calibrated stereo endoscope (left camera is the reference frame)."""

    image_size: tuple[int, int]
    left: CameraIntrinsics
    right: CameraIntrinsics
    R: np.ndarray
    T: np.ndarray
    rms_px: float = float("nan")
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        self.R = np.asarray(self.R, dtype=float).reshape(3, 3)
        self.T = np.asarray(self.T, dtype=float).reshape(3)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def T_left_to_right(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.T
        return T

    def to_dict(self) -> dict:
        d = {
            "image_size": list(self.image_size),
            "left": {"K": self.left.K.tolist(), "dist": self.left.dist.tolist()},
            "right": {"K": self.right.K.tolist(), "dist": self.right.dist.tolist()},
            "R": self.R.tolist(),
            "T": self.T.tolist(),
            "rms_px": None if not np.isfinite(self.rms_px) else float(self.rms_px),
        }
        d.update(self.extras)
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str | None = None) -> StereoCalibration:
        where = source or "calibration"
        try:
            size = d["image_size"]
            left = CameraIntrinsics(d["left"]["K"], d["left"]["dist"])
            right = CameraIntrinsics(d["right"]["K"], d["right"]["dist"])
            R, T = d["R"], d["T"]
            rms = d.get("rms_px")
        except KeyError as exc:
            raise InputDataError(f"calibration is missing key {exc}", path=where) from None
        except (TypeError, ValueError) as exc:
            raise InputDataError(f"calibration has a malformed matrix ({exc})", path=where) from None
        if len(size) != 2 or min(size) <= 0:
            raise InputDataError(f"image_size must be [w, h], got {size}", path=where)
        extras = {k: v for k, v in d.items() if k not in {"image_size", "left", "right", "R", "T", "rms_px"}}
        cal = cls(tuple(size), left, right, R, T, float("nan") if rms is None else float(rms), extras)
        for name, m in (("left.K", cal.left.K), ("right.K", cal.right.K), ("R", cal.R), ("T", cal.T)):
            if not np.all(np.isfinite(m)):
                raise InputDataError(f"{name} has non-finite values", path=where)
        for warning in check_calibration_geometry(cal, where):
            log.warning("%s: %s", where, warning)
        return cal

    def scaled_to(self, image_size: tuple[int, int]) -> StereoCalibration:
        """The same calibration for images resized to *image_size* (intrinsics scaled)."""
        sx = image_size[0] / self.image_size[0]
        sy = image_size[1] / self.image_size[1]
        S = np.diag([sx, sy, 1.0])
        return StereoCalibration(
            image_size,
            CameraIntrinsics(S @ self.left.K, self.left.dist),
            CameraIntrinsics(S @ self.right.K, self.right.dist),
            self.R,
            self.T,
            self.rms_px,
            dict(self.extras),
        )


def save_calibration(path: str | os.PathLike, calib: StereoCalibration) -> Path:
    """Write ``calibration.json`` atomically."""
    return atomic_write_json(path, calib.to_dict())


def load_calibration(path: str | os.PathLike) -> StereoCalibration:
    """Read a calibration from ``calibration.json`` or from a folder/pair of ROS YAMLs.

    *path* may be a JSON file, a ``left.yaml`` (``right.yaml`` beside it) or a
    folder holding ``left.yaml`` and ``right.yaml``.
    """
    path = Path(path)
    if path.is_dir():
        if (path / "calibration.json").is_file():
            return load_calibration(path / "calibration.json")
        left, right = path / "left.yaml", path / "right.yaml"
        if left.is_file() and right.is_file():
            return read_ros_camera_info(left, right)
        raise InputDataError("folder has neither calibration.json nor left.yaml + right.yaml", path=path)
    if not path.is_file():
        raise InputDataError("calibration file not found", path=path)
    if path.suffix.lower() in {".yaml", ".yml"}:
        other = Path(str(path).replace("left", "right")) if "left" in path.name else None
        if other is None or not other.is_file():
            raise InputDataError("a ROS camera_info YAML needs its right-camera partner (right*.yaml)", path=path)
        return read_ros_camera_info(path, other)
    return StereoCalibration.from_dict(read_json_object(path), source=str(path))


def stereo_rectify(calib: StereoCalibration, alpha: float = 0.0):
    """``cv2.stereoRectify`` on *calib*: returns ``R1, R2, P1, P2, Q, roi1, roi2``."""
    import cv2

    return cv2.stereoRectify(
        calib.left.K,
        calib.left.dist,
        calib.right.K,
        calib.right.dist,
        calib.image_size,
        calib.R,
        calib.T.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=alpha,
    )


def _ros_yaml(name: str, size, K, D, Rr, P) -> str:
    def block(rows, cols, data):
        vals = ", ".join(f"{float(v):.10g}" for v in np.asarray(data).ravel())
        return f"\n  rows: {rows}\n  cols: {cols}\n  data: [{vals}]"

    D = np.asarray(D).ravel()
    model = "plumb_bob" if len(D) <= 5 else "rational_polynomial"
    if len(D) < 5:
        D = np.concatenate([D, np.zeros(5 - len(D))])
    return (
        f"image_width: {size[0]}\nimage_height: {size[1]}\ncamera_name: {name}\n"
        f"camera_matrix:{block(3, 3, K)}\ndistortion_model: {model}\n"
        f"distortion_coefficients:{block(1, len(D), D)}\n"
        f"rectification_matrix:{block(3, 3, Rr)}\nprojection_matrix:{block(3, 4, P)}\n"
    )


def write_ros_camera_info(folder: str | os.PathLike, calib: StereoCalibration) -> tuple[Path, Path]:
    """Write ``left.yaml`` and ``right.yaml`` (ROS ``camera_info``, stereo-rectified R and P).

    ROS expresses the baseline in the right projection matrix, ``P[0,3] = -fx' * B``;
    its units follow ``T`` (mm here).
    """
    folder = Path(folder)
    R1, R2, P1, P2, *_ = stereo_rectify(calib)
    left = atomic_write_text(
        folder / "left.yaml", _ros_yaml("left", calib.image_size, calib.left.K, calib.left.dist, R1, P1)
    )
    right = atomic_write_text(
        folder / "right.yaml", _ros_yaml("right", calib.image_size, calib.right.K, calib.right.dist, R2, P2)
    )
    return left, right


def _read_ros_one(path: Path) -> dict:
    import yaml

    try:
        d = yaml.safe_load(path.read_text())
        size = (int(d["image_width"]), int(d["image_height"]))
        K = np.asarray(d["camera_matrix"]["data"], dtype=float).reshape(3, 3)
        D = np.asarray(d["distortion_coefficients"]["data"], dtype=float).ravel()
        Rr = np.asarray(d.get("rectification_matrix", {"data": np.eye(3).ravel()})["data"], dtype=float).reshape(3, 3)
        P = np.asarray(d["projection_matrix"]["data"], dtype=float).reshape(3, 4)
    except yaml.MarkedYAMLError as exc:  # its str() spans lines (the offending line and a caret under it)
        where = f" at line {exc.problem_mark.line + 1}" if exc.problem_mark else ""
        raise InputDataError(f"not a ROS camera_info YAML ({exc.problem}{where})", path=path) from None
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise InputDataError(f"not a ROS camera_info YAML ({type(exc).__name__}: {exc})", path=path) from None
    return {"size": size, "K": K, "D": D, "R": Rr, "P": P}


def read_ros_camera_info(left_yaml: str | os.PathLike, right_yaml: str | os.PathLike) -> StereoCalibration:
    """Build a :class:`StereoCalibration` from a left/right pair of ROS ``camera_info`` YAMLs.

    The extrinsics come from the rectification: ``R = R2ᵀ R1`` and
    ``T = R2ᵀ [P2[0,3] / P2[0,0], P2[1,3] / P2[1,1], 0]``.
    """
    lp, rp = Path(left_yaml), Path(right_yaml)
    left, right = _read_ros_one(lp), _read_ros_one(rp)
    if left["size"] != right["size"]:
        raise InputDataError(f"left is {left['size']} but right is {right['size']}", path=rp)
    P2 = right["P"]
    t_rect = np.array([P2[0, 3] / P2[0, 0], P2[1, 3] / P2[1, 1], 0.0])
    R = right["R"].T @ left["R"]
    T = right["R"].T @ t_rect
    if np.linalg.norm(T) == 0:
        raise InputDataError("right projection matrix has no baseline (P[0,3] == 0)", path=rp)
    cal = StereoCalibration(
        left["size"], CameraIntrinsics(left["K"], left["D"]), CameraIntrinsics(right["K"], right["D"]), R, T
    )
    for warning in check_calibration_geometry(cal, lp.parent):
        log.warning("%s: %s", lp.parent, warning)
    return cal
