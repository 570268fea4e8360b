"""Rigid and similarity transforms as 4x4 homogeneous matrices.

A transform is named ``T_<from>_to_<to>`` and maps column vectors:
``x_to = T_from_to_to @ [x_from, 1]``.  Points are ``(N, 3)`` arrays in mm.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

#: The RALP view prior, patient LPS → left camera (OpenCV): the camera looks
#: posteriorly (camera +z = patient posterior +P), the apex (inferior) is at the top of
#: the image (camera +y, image down = patient superior +S), and camera +x = patient right (−L).
R_LPS_TO_CAMERA_PRIOR = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


def make_transform(R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Build a 4x4 transform ``x' = scale * R @ x + t``."""
    T = np.eye(4)
    T[:3, :3] = scale * np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to ``(N, 3)`` points (or a single ``(3,)`` point)."""
    pts = np.asarray(points, dtype=float)
    out = pts.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    return out.reshape(pts.shape)


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid or similarity 4x4 transform."""
    A = T[:3, :3]
    s2 = np.mean(np.sum(A * A, axis=0))
    Ainv = A.T / s2
    out = np.eye(4)
    out[:3, :3] = Ainv
    out[:3, 3] = -Ainv @ T[:3, 3]
    return out


def rotation_from_euler_deg(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation matrix from extrinsic x-y-z Euler angles in degrees."""
    return Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()


def transform_scale(T: np.ndarray) -> float:
    """Isotropic scale of a similarity transform (1 for a rigid one)."""
    return float(np.cbrt(abs(np.linalg.det(np.asarray(T)[:3, :3]))))


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray | None = None) -> float:
    """Angle (degrees) of the rotation ``R_a`` or of ``R_a @ R_b.T``."""
    R = np.asarray(R_a, dtype=float)[:3, :3]
    if R_b is not None:
        R = R @ np.asarray(R_b, dtype=float)[:3, :3].T
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def transform_to_list(T: np.ndarray) -> list[list[float]]:
    """4x4 as nested lists for JSON."""
    return [[float(v) for v in row] for row in np.asarray(T, dtype=float)]


def transform_from_list(rows, name: str = "transform") -> np.ndarray:
    """Parse a 4x4 transform from nested lists, checking shape and last row."""
    try:
        T = np.asarray(rows, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite 4x4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1]")
    return T


#: how far a rigid transform's rotation may be from orthonormal (largest entry of |RᵀR − I|):
#: what a matrix sent as float32 or written with 6 digits keeps
RIGID_ATOL = 1e-4


def rigid_transform_from_list(rows, name: str = "transform") -> np.ndarray:
    """:func:`transform_from_list` that also checks the rotation is orthonormal (no scale, no mirror)."""
    T = transform_from_list(rows, name)
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > RIGID_ATOL or np.linalg.det(R) < 0:
        raise ValueError(
            f"{name} is not a rigid transform (rotation not orthonormal within {RIGID_ATOL:g}, or mirrored)"
        )
    return T
