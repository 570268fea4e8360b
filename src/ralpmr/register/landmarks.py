"""Landmark registration: MRI points paired with points picked on the stereo endoscope.

Each landmark is picked on the MRI (LPS mm) and on the endoscope, as a left-camera point or as a
left and a right pixel (triangulated with the stereo calibration); the pairs go through
:func:`ralpmr.register.points.register_points`.  The CSV format is in ``docs/landmarks.md``; row
numbers are the CSV's line numbers (header = 1), as a spreadsheet shows them.
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputDataError
from ..io.calibration import StereoCalibration, load_calibration
from ..log import get_logger
from ..transforms import apply_transform, transform_to_list
from .points import check_configuration, check_units, expected_tre, register_points
from ..stereo.triangulation import epipolar_distance_px, triangulate_pixels

log = get_logger("register.landmarks")

MRI_COLUMNS = ("mri_x", "mri_y", "mri_z")
CAMERA_COLUMNS = ("cam_x", "cam_y", "cam_z")
PIXEL_COLUMNS = ("left_u", "left_v", "right_u", "right_v")
#: A left/right pick reprojecting farther than this (px) from either pick is not one point.
MAX_REPROJECTION_PX = 4.0
#: A camera point nearer than this (mm) is not physical: it is what metres look like as mm.
MIN_DEPTH_MM = 1.0


@dataclass
class PointTable:
    """Numeric columns of a point CSV: per data row its line number (``rows``), ``label`` ('' when
    absent) and, by lower-case column name, a float (NaN where blank).
    """

    path: Path
    rows: np.ndarray
    labels: list[str]
    columns: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.rows)

    def has(self, names) -> bool:
        return all(n in self.columns for n in names)

    def filled(self, names) -> np.ndarray:
        """``(N,)`` True where every column in *names* has a value."""
        if not self.has(names):
            return np.zeros(len(self), bool)
        return np.all(np.isfinite(self.stack(names)), axis=1)

    def stack(self, names) -> np.ndarray:
        """``(N, len(names))`` array of the named columns."""
        return np.stack([self.columns[n] for n in names], axis=1)

    def row_name(self, i: int) -> str:
        lab = self.labels[i]
        return f"row {int(self.rows[i])}" + (f" ({lab})" if lab else "")


def read_point_table(path: str | os.PathLike, *, required=(), optional=()) -> PointTable:
    """Read a CSV of numeric point columns (header row, ``#`` comments; ``;``-separated when the
    header has semicolons and no commas).

    *required* columns must be in the header; *optional* ones are read when present; others, but
    ``label``, are ignored.  Raises :class:`InputDataError` naming the row: unreadable file, missing
    columns, or a cell that is not a number.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputDataError("CSV file not found", path=path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputDataError(f"cannot read CSV ({exc})", path=path) from None
    lines = [
        (i + 1, line) for i, line in enumerate(text.splitlines()) if line.strip() and not line.lstrip().startswith("#")
    ]
    if not lines:
        raise InputDataError("CSV is empty (expected a header row and one row per point)", path=path)
    # Spreadsheets in comma-decimal locales save semicolon-separated "CSV".
    delimiter = ";" if ";" in lines[0][1] and "," not in lines[0][1] else ","
    try:
        parsed = list(csv.reader([line for _, line in lines], delimiter=delimiter, skipinitialspace=True))
    except csv.Error as exc:
        raise InputDataError(f"not a valid CSV ({exc})", path=path) from None
    header = [h.strip().lower() for h in parsed[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise InputDataError(
            f"CSV header (row {lines[0][0]}) lacks column(s) {', '.join(missing)}; "
            f"it has {', '.join(header) or 'nothing'}",
            path=path,
        )
    wanted = [c for c in dict.fromkeys([*required, *optional]) if c in header]
    col_index = {c: header.index(c) for c in wanted}
    label_index = header.index("label") if "label" in header else None
    rows, labels = [], []
    values: dict[str, list] = {c: [] for c in wanted}
    for (line_no, _), cells in zip(lines[1:], parsed[1:]):
        rows.append(line_no)
        cells = [c.strip() for c in cells]
        if len(cells) > len(header):
            raise InputDataError(f"row {line_no} has {len(cells)} cells but the header has {len(header)}", path=path)
        cells += [""] * (len(header) - len(cells))
        labels.append(cells[label_index] if label_index is not None else "")
        for c, j in col_index.items():
            cell = cells[j]
            if cell == "":
                values[c].append(np.nan)
                continue
            try:
                v = float(cell)
            except ValueError:
                raise InputDataError(f"row {line_no}: {c} = {cell!r} is not a number", path=path) from None
            if not np.isfinite(v):
                raise InputDataError(f"row {line_no}: {c} = {cell!r} is not a finite number", path=path)
            values[c].append(v)
    return PointTable(path, np.asarray(rows, dtype=int), labels, {c: np.asarray(v, float) for c, v in values.items()})


def require_complete(table: PointTable, names, what: str) -> np.ndarray:
    """The ``(N, k)`` columns *names*, refusing a row where any of them is blank."""
    if not table.has(names):
        raise InputDataError(f"CSV lacks the {what} columns {', '.join(names)}", path=table.path)
    arr = table.stack(names)
    bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
    if len(bad):
        i = int(bad[0])
        blank = [n for n, v in zip(names, arr[i]) if not np.isfinite(v)]
        raise InputDataError(f"{table.row_name(i)}: {what} column(s) {', '.join(blank)} are blank", path=table.path)
    return arr


def camera_or_pixel_rows(table: PointTable) -> tuple[np.ndarray, np.ndarray]:
    """Boolean ``(N,)`` masks of the rows giving a camera point and of those giving a pixel pair.

    Raises :class:`InputDataError` for a row with neither, both, or only part of one.
    """
    cam_any = np.zeros(len(table), bool)
    pix_any = np.zeros(len(table), bool)
    for names, mask in ((CAMERA_COLUMNS, cam_any), (PIXEL_COLUMNS, pix_any)):
        for n in names:
            if n in table.columns:
                mask |= np.isfinite(table.columns[n])
    cam_full, pix_full = table.filled(CAMERA_COLUMNS), table.filled(PIXEL_COLUMNS)
    for i in range(len(table)):
        if cam_any[i] and pix_any[i]:
            raise InputDataError(
                f"{table.row_name(i)} gives both a camera point and pixels; give one of them", path=table.path
            )
        if cam_any[i] and not cam_full[i]:
            raise InputDataError(f"{table.row_name(i)}: give all of {', '.join(CAMERA_COLUMNS)}", path=table.path)
        if pix_any[i] and not pix_full[i]:
            raise InputDataError(f"{table.row_name(i)}: give all of {', '.join(PIXEL_COLUMNS)}", path=table.path)
        if not (cam_any[i] or pix_any[i]):
            raise InputDataError(
                f"{table.row_name(i)} has neither a camera point ({', '.join(CAMERA_COLUMNS)}) "
                f"nor a pixel pair ({', '.join(PIXEL_COLUMNS)})",
                path=table.path,
            )
    return cam_full, pix_full


def pixel_pairs_to_camera(
    calib: StereoCalibration,
    pixels: np.ndarray,
    table: PointTable,
    index: np.ndarray,
    *,
    max_reprojection_px: float = MAX_REPROJECTION_PX,
):
    """Triangulate the pixel pairs ``(M, 4)`` of *table* rows *index*, refusing inconsistent picks.

    Returns :func:`triangulate_pixels`'s points and reprojection errors.  Raises
    :class:`InputDataError`, naming the row, for a pixel outside the image, a pair reprojecting
    farther than *max_reprojection_px* (far from its epipolar line) or triangulating behind the camera.
    """
    w, h = calib.image_size
    for j, i in enumerate(index):
        for side, (u, v) in (("left", pixels[j, :2]), ("right", pixels[j, 2:])):
            if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
                raise InputDataError(
                    f"{table.row_name(i)}: {side} pixel ({u:g}, {v:g}) is outside the {w}x{h} image "
                    "(u is the column, v the row, from the top-left corner)",
                    path=table.path,
                )
    pts, reproj = triangulate_pixels(calib, pixels[:, :2], pixels[:, 2:])
    epi = epipolar_distance_px(calib, pixels[:, :2], pixels[:, 2:])
    for j, i in enumerate(index):
        if reproj[j].max() > max_reprojection_px:
            raise InputDataError(
                f"{table.row_name(i)}: the left and right pixels are not the same point for this calibration "
                f"(the right pick is {epi[j]:.1f} px from the left pick's epipolar line; reprojection error "
                f"{reproj[j].max():.1f} px > {max_reprojection_px:g} px)",
                path=table.path,
            )
        if not pts[j, 2] > MIN_DEPTH_MM:
            raise InputDataError(
                f"{table.row_name(i)}: the left and right pixels triangulate behind the camera "
                f"(z = {pts[j, 2]:.1f} mm); are the left and right columns swapped?",
                path=table.path,
            )
    return pts, reproj


@dataclass
class LandmarkPairs:
    """MRI landmarks paired with left-camera points from a CSV (``reprojection_px`` NaN for camera rows)."""

    table: PointTable
    mri: np.ndarray
    camera: np.ndarray
    reprojection_px: np.ndarray


def read_landmarks(
    csv_path: str | os.PathLike,
    calib: StereoCalibration | str | os.PathLike | None = None,
    *,
    max_reprojection_px: float = MAX_REPROJECTION_PX,
) -> LandmarkPairs:
    """Read landmark pairs and bring every endoscope point into the left camera frame.

    *csv_path* gives ``mri_x, mri_y, mri_z`` and per row ``cam_x, cam_y, cam_z`` or ``left_u, left_v,
    right_u, right_v``; *calib* (object or file) is needed only for pixel rows.  Raises
    :class:`InputDataError` for bad CSV content, a missing calibration, inconsistent picks, camera
    depths in metres, or metres against mm between the two sides.
    """
    table = read_point_table(csv_path, required=MRI_COLUMNS, optional=CAMERA_COLUMNS + PIXEL_COLUMNS)
    if len(table) == 0:
        raise InputDataError("CSV has a header but no landmark rows", path=table.path)
    mri = require_complete(table, MRI_COLUMNS, "MRI")
    cam_rows, pix_rows = camera_or_pixel_rows(table)
    camera = np.full((len(table), 3), np.nan)
    reproj = np.full((len(table), 2), np.nan)
    if cam_rows.any():
        camera[cam_rows] = table.stack(CAMERA_COLUMNS)[cam_rows]
        for i in np.flatnonzero(cam_rows):
            if camera[i, 2] < MIN_DEPTH_MM:
                hint = " (metres instead of mm?)" if 0 < camera[i, 2] < MIN_DEPTH_MM else " (the camera looks along +z)"
                raise InputDataError(
                    f"{table.row_name(int(i))}: cam_z = {camera[i, 2]:g} mm is not in front of the endoscope{hint}",
                    path=table.path,
                )
    if pix_rows.any():
        if calib is None:
            raise InputDataError("rows give left/right pixels, so a stereo calibration is needed", path=table.path)
        if not isinstance(calib, StereoCalibration):
            calib = load_calibration(calib)
        index = np.flatnonzero(pix_rows)
        pts, rp = pixel_pairs_to_camera(
            calib, table.stack(PIXEL_COLUMNS)[pix_rows], table, index, max_reprojection_px=max_reprojection_px
        )
        camera[pix_rows] = pts
        reproj[pix_rows] = rp
    check_configuration(mri, "MRI landmarks", path=table.path)
    check_configuration(camera, "camera landmarks", path=table.path)
    check_units(mri, camera, "MRI", "camera", path=table.path)
    return LandmarkPairs(table, mri, camera, reproj)


def _none_if_nan(x):
    return None if x is None or not np.isfinite(x) else float(x)


def register_landmarks(
    pairs: LandmarkPairs, *, similarity: bool = False, tumor_centroid_mri=None, outliers: str = "ransac"
) -> dict:
    """Fit ``T_mri_to_camera`` to landmark pairs; the ``registration.json`` content.

    ``"failed"`` when fewer than half of the pairs (or fewer than 3) agree.  The expected TRE at the
    tumour uses the FLE estimated from the inlier FRE.
    """
    t0 = time.perf_counter()
    reg = register_points(pairs.mri, pairs.camera, similarity=similarity, outliers=outliers)
    rows = [int(r) for r in pairs.table.rows]
    n = len(rows)
    status, reason = "ok", ""
    if reg.inliers.sum() < 3 or reg.inlier_fraction < 0.5:
        status = "failed"
        reason = (
            f"only {int(reg.inliers.sum())} of {n} landmark pairs agree with each other; "
            "check the picks of the rows listed in outliers"
        )
    tre = None
    tumor_camera = None
    if tumor_centroid_mri is not None:
        tumor = np.asarray(tumor_centroid_mri, dtype=float).reshape(3)
        tre = _none_if_nan(expected_tre(pairs.mri[reg.inliers], tumor, reg.fle_mm))
        tumor_camera = apply_transform(reg.T, tumor).tolist()
    result = {
        "status": status,
        "reason": reason,
        "method": "landmarks",
        "T_mri_to_camera": transform_to_list(reg.T),
        "similarity": bool(similarity),
        "scale": float(reg.scale),
        "n_pairs": n,
        "n_inliers": int(reg.inliers.sum()),
        "rows": rows,
        "labels": list(pairs.table.labels),
        "mean_residual_mm": reg.mean_residual_mm,
        "fre_mm": [float(v) for v in reg.residuals_mm],
        "fre_rms_mm": reg.fre_rms_mm,
        "fle_estimate_mm": _none_if_nan(reg.fle_mm),
        "expected_tre_mm_at_tumor": tre,
        "tumor_centroid_camera": tumor_camera,
        "outliers": [rows[i] for i in reg.outliers],
        "inlier_fraction": reg.inlier_fraction,
        "outlier_method": reg.method,
        "reprojection_px": [
            None if not np.isfinite(r[0]) else [float(r[0]), float(r[1])] for r in pairs.reprojection_px
        ],
        "camera_points_mm": pairs.camera.tolist(),
        "notes": list(reg.notes),
        "seconds": time.perf_counter() - t0,
    }
    if reg.outliers.size:
        log.warning("landmark rows %s disagree with the others and were left out", result["outliers"])
    return result


def read_tumor_centroid(preop_dir: Path):
    """``tumor_centroid_mri`` from ``preop/preop.json``, or None when absent."""
    pj = Path(preop_dir) / "preop.json"
    if not pj.is_file():
        return None
    try:
        d = json.loads(pj.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputDataError(f"not readable JSON ({exc})", path=pj) from None
    c = d.get("tumor_centroid_mri") if isinstance(d, dict) else None
    if c is None:
        return None
    arr = np.asarray(c, dtype=float).ravel()
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InputDataError(f"tumor_centroid_mri must be 3 finite numbers, got {c!r}", path=pj)
    return arr


def register_case_from_landmarks(
    case,
    csv_path,
    calib_path,
    similarity: bool = False,
    *,
    outliers: str = "ransac",
    max_reprojection_px: float = MAX_REPROJECTION_PX,
) -> dict:
    """Landmark registration of a *case* (or its folder): the ``registration.json`` content.

    Its ``preop/preop.json`` gives the tumour for the expected TRE; *calib_path* serves pixel rows;
    *outliers* and *max_reprojection_px* as for :func:`register_points` and :func:`pixel_pairs_to_camera`.
    """
    t0 = time.perf_counter()
    if not hasattr(case, "preop_dir"):
        from ..case import open_case

        case = open_case(case)
    pairs = read_landmarks(csv_path, calib_path, max_reprojection_px=max_reprojection_px)
    result = register_landmarks(
        pairs, similarity=similarity, tumor_centroid_mri=read_tumor_centroid(case.preop_dir), outliers=outliers
    )
    result["landmarks_csv"] = Path(csv_path).name
    result["seconds"] = time.perf_counter() - t0
    return result
