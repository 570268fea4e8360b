"""Stereo endoscope calibration from checkerboard views (Zhang's method), on images in memory.

1. :func:`find_board_corners` — ``cv2.findChessboardCornersSB`` on a copy scaled to at
   most ~1000 px (fast on HD frames), falling back to the classic detector, then
   ``cornerSubPix`` refinement at full resolution; :func:`detect_board_views` runs it on
   every stereo pair and puts the corners of both images in the same order.
2. :func:`calibrate_stereo_views` — Zhang mono calibration of each camera, rejection of
   views whose reprojection error is an outlier (robust z-score on the per-view RMS),
   then ``stereoCalibrate`` with the intrinsics fixed, and one more outlier round on the
   per-view stereo error.

Finding the views in a folder, reading them and writing ``calibration.json`` is the
``calibrate`` job's (:mod:`ralpmr.pipeline.calibrate`).

Units: board squares in mm, so ``T`` is in mm; ``x_right = R @ x_left + T``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputDataError, RalpmrError
from ..io.calibration import CameraIntrinsics, StereoCalibration
from ..log import get_logger

log = get_logger("stereo.calibrate")

MIN_PAIRS = 5


@dataclass
class StereoView:
    """One detected stereo view of the board: corner pixels (N×2) in each image."""

    name: str
    left_path: Path
    right_path: Path
    left_corners: np.ndarray
    right_corners: np.ndarray
    #: the same corners after ``cornerSubPix``; used only when they calibrate better
    left_refined: np.ndarray | None = None
    right_refined: np.ndarray | None = None


@dataclass
class DetectionResult:
    """Views where the board was found in both images, and the rest with a reason."""

    views: list[StereoView]
    rejected: list[dict] = field(default_factory=list)
    image_size: tuple[int, int] | None = None


def board_object_points(board: tuple[int, int], square_mm: float) -> np.ndarray:
    """Inner-corner positions (N×3, mm, z = 0) in the row-major order OpenCV detects them."""
    cols, rows = board
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float32)
    return np.hstack([grid * float(square_mm), np.zeros((len(grid), 1), np.float32)])


def find_board_corners(
    gray: np.ndarray, board: tuple[int, int], max_side: int = 2048
) -> tuple[np.ndarray, np.ndarray] | None:
    """Inner corners of a *board* = (cols, rows) chessboard, row-major, N×2 float32.

    ``cv2.findChessboardCornersSB`` (sector based, its own sub-pixel estimate) runs on
    the image scaled down to at most *max_side* pixels, trying plain, normalised and
    exhaustive modes (normalisation makes it miss boards on some well-exposed sets),
    then the classic detector.  Returns ``(corners, refined)`` where *refined* is
    *corners* after ``cornerSubPix`` on the full image — it is the better estimate
    on sharp images but worse on blurred, vignetted endoscope frames, so
    :func:`calibrate_stereo_views` picks whichever calibrates better.  ``None`` when
    the whole board is not found.
    """
    import cv2

    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    scale = min(1.0, max_side / max(gray.shape))
    small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    pattern = (int(board[0]), int(board[1]))
    corners = None
    for flags in (0, cv2.CALIB_CB_NORMALIZE_IMAGE, cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE):
        ok, c = cv2.findChessboardCornersSB(small, pattern, flags=flags)
        if ok:
            corners = c
            break
    if corners is None:
        ok, c = cv2.findChessboardCorners(
            small, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not ok:
            return None
        corners = c
    corners = corners.reshape(-1, 2).astype(np.float32)
    if scale != 1.0:
        corners = (corners + 0.5) / scale - 0.5
    grid = corners.reshape(pattern[1], pattern[0], 2)
    spacing = min(
        np.median(np.linalg.norm(np.diff(grid, axis=1), axis=2)),
        np.median(np.linalg.norm(np.diff(grid, axis=0), axis=2)),
    )
    win = int(np.clip(round(0.3 * spacing), 2, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.01)
    refined = cv2.cornerSubPix(gray, corners.reshape(-1, 1, 2).copy(), (win, win), (-1, -1), criteria)
    return corners, refined.reshape(-1, 2).astype(np.float32)


def _canonical_order(corners: np.ndarray, board: tuple[int, int]) -> np.ndarray:
    """Reverse the corner order (a 180° board turn) so rows run left→right in the image.

    A board with an even×even (or odd×odd) corner grid looks the same turned by
    180°, so the detector may start from either end; the stereo step needs the
    same order in every view.
    """
    cols = board[0]
    row = corners[cols - 1] - corners[0]
    flip = row[0] < 0 if abs(row[0]) >= abs(row[1]) else row[1] < 0
    return corners[::-1].copy() if flip else corners


def _match_order(right: np.ndarray, left: np.ndarray) -> np.ndarray:
    """Order the right corners like the left ones: the offset between true partners is nearly constant."""
    spread = lambda r: float(np.sum(np.var(r - left, axis=0)))  # noqa: E731
    rev = right[::-1]
    return rev.copy() if spread(rev) < spread(right) else right


def detect_board_views(
    pairs: Iterable[tuple[str, Path, Path, np.ndarray, np.ndarray]], board: tuple[int, int], max_side: int = 2048
) -> DetectionResult:
    """Find the board in every stereo pair; pairs where either image fails are rejected with the reason.

    Parameters
    ----------
    pairs : ``(name, left_path, right_path, left_gray, right_gray)`` per view; the paths only
        name the images (in :class:`StereoView` and in the size errors), nothing is read here
    board : (cols, rows) inner corners
    max_side : detection image size limit (px), see :func:`find_board_corners`

    Raises
    ------
    InputDataError naming the image when the two sides, or the views, differ in size.
    """
    views, rejected, size = [], [], None
    for name, lp, rp, *images in pairs:
        shape_l, shape_r = images[0].shape[::-1], images[1].shape[::-1]
        if shape_l != shape_r:
            raise InputDataError(
                f"left image {lp.name} is {shape_l[0]}x{shape_l[1]} but right is {shape_r[0]}x{shape_r[1]}", path=rp
            )
        if size is None:
            size = shape_l
        elif shape_l != size:
            raise InputDataError(f"image is {shape_l[0]}x{shape_l[1]}, earlier views are {size[0]}x{size[1]}", path=lp)
        cl = find_board_corners(images[0], board, max_side)
        cr = find_board_corners(images[1], board, max_side) if cl is not None else None
        if cl is None or cr is None:
            side = "left" if cl is None else "right"
            rejected.append({"view": name, "reason": f"board {board[0]}x{board[1]} not found in the {side} image"})
            log.info("view %s: board not found in the %s image", name, side)
            continue
        flip_l = not np.array_equal(_canonical_order(cl[0], board), cl[0])
        order_l = slice(None, None, -1) if flip_l else slice(None)
        left, left_ref = cl[0][order_l], cl[1][order_l]
        flip_r = not np.array_equal(_match_order(cr[0], left), cr[0])
        order_r = slice(None, None, -1) if flip_r else slice(None)
        views.append(StereoView(name, lp, rp, left, cr[0][order_r], left_ref, cr[1][order_r]))
    return DetectionResult(views, rejected, size)


def _outliers(errors: np.ndarray, sigma: float, floor_px: float) -> np.ndarray:
    """Views whose error is far above the rest (median + sigma·1.4826·MAD, and above *floor_px* and 2× median)."""
    med = float(np.median(errors))
    mad = 1.4826 * float(np.median(np.abs(errors - med)))
    limit = max(med + sigma * mad, 2.0 * med, floor_px)
    return errors > limit


def _mono(obj, img, size, flags):
    import cv2

    rms, K, dist, _, _, _, _, per_view = cv2.calibrateCameraExtended(obj, img, size, None, None, flags=flags)
    return float(rms), K, dist.ravel(), np.asarray(per_view).ravel()


@dataclass
class _Rounds:
    """What the outlier rounds share: the views still in, the rejections and per-view errors so far."""

    active: list[StereoView]
    obj_one: np.ndarray
    image_size: tuple[int, int]
    mono_flags: int
    outlier_sigma: float
    outlier_floor_px: float
    min_pairs: int
    rejected: list[dict] = field(default_factory=list)
    per_view: dict[str, dict] = field(default_factory=dict)

    def need(self, n: int) -> None:
        if n < self.min_pairs:
            reasons = "; ".join(f"{r['view']}: {r['reason']}" for r in self.rejected) or "none rejected"
            raise RalpmrError(f"only {n} usable stereo view pairs, need at least {self.min_pairs} ({reasons})")

    def mono(self, attr: str):
        obj = [self.obj_one] * len(self.active)
        return _mono(obj, [getattr(v, attr) for v in self.active], self.image_size, self.mono_flags)

    def drop(self, bad: np.ndarray) -> None:
        self.active = [v for v, b in zip(self.active, bad) if not b]
        self.need(len(self.active))


def _pick_refinement(r: _Rounds) -> str:
    """Use the cornerSubPix corners when they give both cameras a lower mono RMS than the detector's."""
    if len(r.active) < r.min_pairs or not all(v.left_refined is not None for v in r.active):
        return "detector"

    def both(attr_l, attr_r):
        return r.mono(attr_l)[0] + r.mono(attr_r)[0]

    if both("left_refined", "right_refined") < both("left_corners", "right_corners"):
        r.active = [
            StereoView(v.name, v.left_path, v.right_path, v.left_refined, v.right_refined)  # type: ignore[arg-type]
            for v in r.active
        ]  # checked above: every view has refined corners
        return "cornerSubPix"
    return "detector"


def _mono_rounds(r: _Rounds) -> tuple:
    """Mono calibrations of both cameras, dropping outlier views (up to 3 rounds)."""
    for _ in range(3):
        rms_l, K_l, d_l, e_l = r.mono("left_corners")
        rms_r, K_r, d_r, e_r = r.mono("right_corners")
        worst = np.maximum(e_l, e_r)
        bad = _outliers(worst, r.outlier_sigma, r.outlier_floor_px)
        for v, el, er in zip(r.active, e_l, e_r):
            r.per_view[v.name] = {"left": float(el), "right": float(er)}
        if not bad.any():
            break
        for v, el, er, b in zip(r.active, e_l, e_r, bad):
            if b:
                side = "left" if el >= er else "right"
                reason = (
                    f"{side} reprojection error {max(el, er):.2f} px is an outlier (median {np.median(worst):.2f} px)"
                )
                r.rejected.append({"view": v.name, "reason": reason})
        r.drop(bad)
    return (rms_l, K_l, d_l), (rms_r, K_r, d_r)


def _stereo_rounds(r: _Rounds, left: tuple, right: tuple) -> tuple:
    """Stereo extrinsics with fixed intrinsics, dropping one round of outlier views (then refitting the intrinsics)."""
    import cv2

    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    for round_ in range(2):
        obj = [r.obj_one] * len(r.active)
        out = cv2.stereoCalibrateExtended(  # type: ignore[call-overload]  # stubs reject None for R, T
            obj,
            [v.left_corners for v in r.active],
            [v.right_corners for v in r.active],
            left[1],
            left[2],
            right[1],
            right[2],
            r.image_size,
            None,
            None,
            flags=cv2.CALIB_FIX_INTRINSIC,
            criteria=criteria,
        )
        rms_s, R, T, e_s = float(out[0]), out[5], out[6], np.asarray(out[-1])
        stereo_err = np.sqrt(np.mean(e_s.reshape(len(r.active), -1) ** 2, axis=1))
        for v, e in zip(r.active, stereo_err):
            r.per_view[v.name]["stereo"] = float(e)
        bad = _outliers(stereo_err, r.outlier_sigma, r.outlier_floor_px)
        if round_ == 1 or not bad.any():
            break
        for v, e, b in zip(r.active, stereo_err, bad):
            if b:
                reason = f"stereo reprojection error {e:.2f} px is an outlier (median {np.median(stereo_err):.2f} px)"
                r.rejected.append({"view": v.name, "reason": reason})
        r.drop(bad)
        # Intrinsics were fitted with the rejected view; refit them without it.
        left, right = r.mono("left_corners")[:3], r.mono("right_corners")[:3]
    return rms_s, R, T, left, right


def calibrate_stereo_views(
    views: list[StereoView],
    image_size: tuple[int, int],
    board: tuple[int, int],
    square_mm: float,
    *,
    outlier_sigma: float = 4.0,
    outlier_floor_px: float = 1.0,
    mono_flags: int = 0,
    min_pairs: int = MIN_PAIRS,
) -> tuple[StereoCalibration, dict]:
    """Zhang mono calibration of both cameras, then the stereo extrinsics, rejecting outlier views.

    Parameters
    ----------
    views : detected views (:func:`detect_board_views`)
    image_size : (w, h) pixels
    board : (cols, rows) inner corners; square_mm : square size (mm)
    outlier_sigma : a view is an outlier when its RMS error exceeds
        ``median + outlier_sigma × 1.4826 × MAD`` of all views (and 2× the median and
        *outlier_floor_px*)
    mono_flags : ``cv2.calibrateCamera`` flags (default: 5-coefficient model)
    min_pairs : fewer usable pairs than this raises :class:`~ralpmr.errors.RalpmrError`

    Returns
    -------
    calib : StereoCalibration (``rms_px`` = stereo RMS reprojection error)
    report : dict with the RMS values, ``views_used``, ``views_rejected`` (with reasons)
        and ``per_view_error_px``
    """
    r = _Rounds(
        list(views),
        board_object_points(board, square_mm),
        image_size,
        mono_flags,
        outlier_sigma,
        outlier_floor_px,
        min_pairs,
    )
    refinement = _pick_refinement(r)
    r.need(len(r.active))
    left, right = _mono_rounds(r)
    rms_s, R, T, (rms_l, K_l, d_l), (rms_r, K_r, d_r) = _stereo_rounds(r, left, right)
    calib = StereoCalibration(image_size, CameraIntrinsics(K_l, d_l), CameraIntrinsics(K_r, d_r), R, np.ravel(T), rms_s)
    report = {
        "image_size": list(image_size),
        "board": {"inner_corners": [int(board[0]), int(board[1])], "square_mm": float(square_mm)},
        "rms_px": rms_s,
        "left_rms_px": rms_l,
        "right_rms_px": rms_r,
        "baseline_mm": calib.baseline_mm,
        "corner_refinement": refinement,
        "views_used": [v.name for v in r.active],
        "views_rejected": r.rejected,
        "per_view_error_px": r.per_view,
    }
    return calib, report


def parse_board(board) -> tuple[int, int]:
    """``"14x10"`` or ``(14, 10)`` → ``(14, 10)`` inner corners (cols, rows)."""
    if isinstance(board, str):
        m = re.fullmatch(r"\s*(\d+)\s*[xX×,]\s*(\d+)\s*", board)
        if not m:
            raise InputDataError(f"board must be COLSxROWS inner corners, e.g. 14x10 (got {board!r})")
        cols, rows = int(m.group(1)), int(m.group(2))
    else:
        cols, rows = (int(v) for v in board)
    if cols < 2 or rows < 2:
        raise InputDataError(f"board needs at least 2x2 inner corners (got {cols}x{rows})")
    return cols, rows
