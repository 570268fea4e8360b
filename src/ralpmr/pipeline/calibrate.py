"""The ``calibrate`` job: a folder of checkerboard views in, ``calibration.json`` + ROS YAMLs out.

:func:`calibrate_stereo_from_folder` pairs the views (:func:`pair_stereo_images`), finds the
board in each (:func:`detect_stereo_views`) and fits the pair
(:func:`ralpmr.stereo.calibrate.calibrate_stereo_views`); :func:`calibrate_and_save` writes it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from ..errors import InputDataError, RalpmrError
from ..io.calibration import StereoCalibration
from ..stereo.calibrate import MIN_PAIRS, DetectionResult, calibrate_stereo_views, detect_board_views, parse_board

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
_SIDE = re.compile(r"(left|right)", re.IGNORECASE)


def _pair_key(path: Path) -> str:
    return _SIDE.sub("", path.stem, count=1).strip("-_. ").lower()


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def pair_stereo_images(folder: str | os.PathLike) -> tuple[list[tuple[str, Path, Path]], list[dict]]:
    """Pair the left and right checkerboard views in *folder*.

    Two layouts are accepted: ``left*`` and ``right*`` image files side by side, or
    two sub-folders whose names start with ``left`` and ``right``.  Views pair up
    when their names agree once the ``left``/``right`` word is removed
    (``left-798.png`` ↔ ``right-798.png``, ``left/0001.png`` ↔ ``right/0001.png``).

    Returns
    -------
    pairs : list of (name, left_path, right_path), sorted by name
    unpaired : list of ``{"view", "reason"}`` for images without a partner
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputDataError("calibration image folder not found", path=folder)
    subdirs = {d.name.lower(): d for d in folder.iterdir() if d.is_dir()}
    left_dir = next((d for n, d in sorted(subdirs.items()) if n.startswith("left")), None)
    right_dir = next((d for n, d in sorted(subdirs.items()) if n.startswith("right")), None)
    if left_dir is not None and right_dir is not None:
        lefts, rights = _images_in(left_dir), _images_in(right_dir)
    else:
        images = _images_in(folder)
        lefts = [p for p in images if p.name.lower().startswith("left")]
        rights = [p for p in images if p.name.lower().startswith("right")]
    if not lefts and not rights:
        raise InputDataError(
            "no left*/right* images found (expected left*.png + right*.png, or left/ and right/ sub-folders)",
            path=folder,
        )
    lmap = {_pair_key(p): p for p in lefts}
    rmap = {_pair_key(p): p for p in rights}
    pairs = [(k or lmap[k].stem, lmap[k], rmap[k]) for k in sorted(lmap.keys() & rmap.keys())]
    unpaired = [
        {"view": str(one[k].name), "reason": f"no {side} image with the same name"}
        for one, other, side in ((lmap, rmap, "right"), (rmap, lmap, "left"))
        for k in sorted(one.keys() - other.keys())
    ]
    return pairs, unpaired


def detect_stereo_views(
    pairs: list[tuple[str, Path, Path]], board: tuple[int, int], max_side: int = 2048
) -> DetectionResult:
    """Find the board in every pair of image files, read in grey one pair at a time.

    A pair where either image shows no board is rejected with the reason; an unreadable file is
    an InputDataError naming it.
    """
    from ..io.images import read_image_gray
    from ..progress import progress

    views = (
        (n, lp, rp, read_image_gray(lp), read_image_gray(rp)) for n, lp, rp in progress(pairs, desc="detecting board")
    )
    return detect_board_views(views, board, max_side)


#: a stereo RMS above this is no calibration: the corners fit no one board geometry (real ones: 0.17-0.74 px)
MAX_STEREO_RMS_PX = 3.0


def calibrate_stereo_from_folder(
    folder: str | os.PathLike,
    board: tuple[int, int] | str,
    square_mm: float,
    *,
    max_side: int = 2048,
    max_rms_px: float = MAX_STEREO_RMS_PX,
    **options,
) -> tuple[StereoCalibration, dict]:
    """Calibrate a stereo endoscope from the checkerboard views in *folder* (:func:`pair_stereo_images`).

    Parameters
    ----------
    board : (cols, rows) inner corners, e.g. ``(14, 10)``, or ``"14x10"``
    max_side : detection image size limit (px); corners are refined at full size
    max_rms_px : a stereo RMS reprojection error above this is refused (nothing is returned to write)
    **options : passed to :func:`~ralpmr.stereo.calibrate.calibrate_stereo_views`

    Returns
    -------
    (StereoCalibration, report) — see :func:`~ralpmr.stereo.calibrate.calibrate_stereo_views`;
    the report's ``views_rejected`` also lists unpaired images and views where the board was not found.
    RalpmrError when fewer than 5 usable pairs remain, or the stereo RMS is above *max_rms_px*.
    """
    if square_mm <= 0:
        raise RalpmrError(f"square size must be positive, got {square_mm} mm")
    board = parse_board(board)
    pairs, unpaired = pair_stereo_images(folder)
    det = detect_stereo_views(pairs, board, max_side)
    pre_rejected = unpaired + det.rejected
    if len(det.views) < options.get("min_pairs", MIN_PAIRS):
        reasons = "; ".join(f"{r['view']}: {r['reason']}" for r in pre_rejected[:6])
        raise RalpmrError(
            f"{folder}: only {len(det.views)} stereo pairs with the {board[0]}x{board[1]} board found in both images, "
            f"need at least {options.get('min_pairs', MIN_PAIRS)}"
            + (f" ({reasons})" if reasons else "")
            + _board_size_hint(board, len(pairs), det.rejected)
        )
    if det.image_size is None:
        raise RalpmrError(f"{folder}: no stereo pair with the {board[0]}x{board[1]} board found in both images")
    calib, report = calibrate_stereo_views(det.views, det.image_size, board, square_mm, **options)
    if not calib.rms_px <= max_rms_px:  # a wrong board size finds sub-boards that fit no one geometry
        raise RalpmrError(
            f"{folder}: stereo RMS reprojection error {calib.rms_px:.1f} px is above {max_rms_px:g} px: the corners "
            f"found fit no one board ({len(report['views_used'])} of {len(pairs)} pairs showed a "
            f"{board[0]}x{board[1]} board); nothing written"
            + (_board_size_hint(board, len(pairs), det.rejected) or "; is the board size right?")
        )
    report["views_rejected"] = pre_rejected + report["views_rejected"]
    report["folder"] = str(folder)
    return calib, report


def _board_size_hint(board: tuple[int, int], n_pairs: int, rejected: list[dict]) -> str:
    """A hint on the board size when most pairs show no board of that size (a wrong size finds none or few)."""
    not_found = sum("not found" in r["reason"] for r in rejected)
    if n_pairs == 0 or not_found <= n_pairs / 2:
        return ""
    return (
        f"; is the board {board[0]}x{board[1]}? The size counts inner corners (where four squares meet), "
        f"one less than the squares each way: a board of {board[0] + 1}x{board[1] + 1} squares is {board[0]}x{board[1]}"
    )


def calibrate_and_save(
    images: str | os.PathLike,
    board,
    square_mm: float,
    output: str | os.PathLike,
    *,
    replace: bool = False,
    how: str = "--force",
    **options,
) -> tuple[StereoCalibration, dict]:
    """:func:`calibrate_stereo_from_folder`, written to *output* (``calibration.json``) and ROS YAMLs beside it.

    An existing *output* (or ``left.yaml`` / ``right.yaml`` beside it) is an OutputError before any
    work unless *replace*: it is the calibration earlier captures were made with. *how* names the
    way to replace it in the message (the CLI's ``--force``).
    """
    from ..io.atomic import refuse_existing
    from ..io.calibration import check_calibration_geometry, save_calibration, write_ros_camera_info

    out = Path(output)
    refuse_existing(out, out.parent / "left.yaml", out.parent / "right.yaml", replace=replace, how=how)
    calib, report = calibrate_stereo_from_folder(images, board, square_mm, **options)
    report["warnings"] = check_calibration_geometry(calib, out)  # e.g. a baseline no endoscope has
    save_calibration(out, calib)
    write_ros_camera_info(out.parent, calib)
    report["output"] = str(out)
    return calib, report
