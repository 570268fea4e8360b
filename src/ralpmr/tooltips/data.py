"""Loader and validation for the da Vinci tool-tip recording (the seed paper's ``ds28``).

The recording (``davinci-ar-ds28``) has one row per synchronised stereo frame,
captured at 10 Hz:

* ``dataset28.csv`` (no header, 11 columns): PSM1 tip x, y, z; PSM2 tip x, y, z;
  ECM (endoscope) tip x, y, z -- metres, the translation of the dVRK
  ``position_cartesian_current`` of each arm, each in the base (remote centre
  of motion) frame of its own arm -- then the left and right image paths.
* ``tool_img_pos_left.csv`` / ``tool_img_pos_right.csv`` (no header, rows in
  directory-listing order): ``frame, image_path, green_x, green_y, red_x,
  red_y`` in pixels (x = column, y = row, origin top-left, 640 x 480 images);
  ``-1, -1`` means the tip was not detected.

PSM1 carries the green tip, PSM2 the red one.  The loader joins the detections
to the kinematics by the frame number in the image file name, converts metres
to millimetres and keeps undetected tips as NaN (they are *not* interpolated
the way the upstream ``28_psm*_y.csv`` files are; a sample without a
measured label is skipped and counted by :func:`samples`).
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputDataError

#: Tool names in array order and the colour painted on each tip.
TOOLS = ("psm1", "psm2")
TIP_COLOURS = {"psm1": "green", "psm2": "red"}
CAMERAS = ("left", "right")
#: Image rate of the recording (the kinematics ran at 100 Hz and were paired to it).
FRAME_RATE_HZ = 10.0
IMAGE_SIZE = (640, 480)

KINEMATICS_FILE = "dataset28.csv"
DETECTION_FILES = {"left": "tool_img_pos_left.csv", "right": "tool_img_pos_right.csv"}
KINEMATICS_COLUMNS = (
    "psm1_x",
    "psm1_y",
    "psm1_z",
    "psm2_x",
    "psm2_y",
    "psm2_z",
    "ecm_x",
    "ecm_y",
    "ecm_z",
    "left_image",
    "right_image",
)
DETECTION_COLUMNS = ("frame", "image_path", "green_x", "green_y", "red_x", "red_y")

_FRAME_NUMBER = re.compile(r"(\d+)\.[A-Za-z]+$")


@dataclass(frozen=True)
class ToolTipRecording:
    """A synchronised recording of tool-tip kinematics and pixel labels.

    Attributes
    ----------
    tool_xyz_mm : ndarray, shape (F, 2, 3)
        PSM1 and PSM2 tip positions, mm, each in its own arm's base frame.
    camera_xyz_mm : ndarray, shape (F, 3)
        Endoscope (ECM) tip position, mm, in the ECM base frame.
    pixels : ndarray, shape (F, 2, 2, 2)
        ``pixels[frame, tool, camera] = (x, y)``; NaN where the tip was not detected.
    time_s : ndarray, shape (F,)
        Frame time from the start of the recording (frames are 1 / 10 Hz apart).
    frame_names : tuple of (str, str)
        Left and right image file names of each frame.
    source : str
        Folder the recording was read from.
    """

    tool_xyz_mm: np.ndarray
    camera_xyz_mm: np.ndarray
    pixels: np.ndarray
    time_s: np.ndarray
    frame_names: tuple = field(default=(), repr=False)
    source: str = ""

    @property
    def n_frames(self) -> int:
        return int(self.camera_xyz_mm.shape[0])

    def missing_counts(self) -> dict:
        """Undetected tips per tool and camera, e.g. ``{"psm1": {"left": 42, "right": 228}, ...}``."""
        miss = np.isnan(self.pixels).any(axis=-1)
        return {t: {c: int(miss[:, i, j].sum()) for j, c in enumerate(CAMERAS)} for i, t in enumerate(TOOLS)}

    def subset(self, frames: np.ndarray) -> ToolTipRecording:
        """The recording restricted to the given frame indices (time order kept as given)."""
        frames = np.asarray(frames, dtype=int)
        names = tuple(self.frame_names[i] for i in frames) if self.frame_names else ()
        return ToolTipRecording(
            self.tool_xyz_mm[frames],
            self.camera_xyz_mm[frames],
            self.pixels[frames],
            self.time_s[frames],
            names,
            self.source,
        )


@dataclass(frozen=True)
class Samples:
    """Labelled (frame, tool) samples flattened for fitting: one row per tool per frame.

    ``tool_xyz`` and ``camera_xyz`` are mm; ``pixels`` has shape (N, 2, 2) as
    ``[camera, xy]``; ``n_skipped`` counts (frame, tool) pairs dropped because a
    label was missing in either camera.
    """

    frame: np.ndarray
    tool: np.ndarray
    tool_xyz: np.ndarray
    camera_xyz: np.ndarray
    pixels: np.ndarray
    n_skipped: int = 0

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    def select(self, mask) -> Samples:
        mask = np.asarray(mask)
        return Samples(
            self.frame[mask],
            self.tool[mask],
            self.tool_xyz[mask],
            self.camera_xyz[mask],
            self.pixels[mask],
            self.n_skipped,
        )


def samples(rec: ToolTipRecording, frames=None) -> Samples:
    """Flatten a recording to labelled (frame, tool) samples, skipping unlabelled ones.

    Parameters
    ----------
    rec : ToolTipRecording
    frames : array of int, optional
        Frame indices to use (default: all).

    Returns
    -------
    Samples
        Rows ordered by frame, then tool; ``n_skipped`` counts the (frame, tool)
        pairs without a detection in the left or the right image.
    """
    frames = np.arange(rec.n_frames) if frames is None else np.sort(np.asarray(frames, dtype=int))
    f = np.repeat(frames, len(TOOLS))
    t = np.tile(np.arange(len(TOOLS)), len(frames))
    px = rec.pixels[f, t]
    ok = np.isfinite(px).all(axis=(1, 2))
    return Samples(
        f[ok], t[ok], rec.tool_xyz_mm[f, t][ok], rec.camera_xyz_mm[f][ok], px[ok], n_skipped=int((~ok).sum())
    )


def _read_rows(path: Path) -> list[list[str]]:
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            return [row for row in csv.reader(fh) if row and any(c.strip() for c in row)]
    except FileNotFoundError:
        raise InputDataError(
            "file not found (a tool-tip recording needs dataset28.csv, "
            "tool_img_pos_left.csv and tool_img_pos_right.csv)",
            path=path,
        ) from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputDataError(f"cannot read CSV: {exc}", path=path) from None


def _parse_numeric(rows, path: Path, columns: tuple, numeric: tuple[int, ...]) -> np.ndarray:
    out = np.empty((len(rows), len(numeric)), dtype=float)
    for r, row in enumerate(rows, start=1):
        if len(row) < len(columns):
            missing = ", ".join(columns[len(row) :])
            raise InputDataError(
                f"row {r}: {len(row)} columns, expected {len(columns)} (missing column(s) {missing})", path=path
            )
        for j, c in enumerate(numeric):
            try:
                v = float(row[c])
            except ValueError:
                v = float("nan")
            if not np.isfinite(v):
                raise InputDataError(
                    f"row {r}, column {c + 1} ({columns[c]}): not a finite number: {row[c].strip()!r}", path=path
                )
            out[r - 1, j] = v
    return out


def _frame_number(name: str, path: Path, row: int, column: str) -> int:
    m = _FRAME_NUMBER.search(name.strip())
    if not m:
        raise InputDataError(f"row {row}, column {column}: no frame number in image path {name.strip()!r}", path=path)
    return int(m.group(1))


def load_recording(folder) -> ToolTipRecording:
    """Read and validate a ds28-style recording folder.

    Parameters
    ----------
    folder : path
        Folder with ``dataset28.csv``, ``tool_img_pos_left.csv`` and
        ``tool_img_pos_right.csv``.

    Returns
    -------
    ToolTipRecording

    Raises
    ------
    InputDataError
        A file is missing, a row lacks columns, a value is not numeric (the
        message names the file, the row and the column), or a detection
        refers to a frame the kinematics do not have.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputDataError("not a folder (expected a tool-tip recording folder)", path=folder)
    kin_path = folder / KINEMATICS_FILE
    rows = _read_rows(kin_path)
    if not rows:
        raise InputDataError("no rows", path=kin_path)
    kin = _parse_numeric(rows, kin_path, KINEMATICS_COLUMNS, tuple(range(9)))
    names = tuple((Path(r[9].strip()).name, Path(r[10].strip()).name) for r in rows)
    n = len(rows)
    pixels = np.full((n, len(TOOLS), len(CAMERAS), 2), np.nan)
    for j, cam in enumerate(CAMERAS):
        index = {}
        for i, nm in enumerate(names):
            k = _frame_number(nm[j], kin_path, i + 1, KINEMATICS_COLUMNS[9 + j])
            if k in index:
                raise InputDataError(
                    f"row {i + 1}, column {KINEMATICS_COLUMNS[9 + j]}: frame {k} appears twice", path=kin_path
                )
            index[k] = i
        det_path = folder / DETECTION_FILES[cam]
        det_rows = _read_rows(det_path)
        det = _parse_numeric(det_rows, det_path, DETECTION_COLUMNS, (0, 2, 3, 4, 5))
        for r, (frame, gx, gy, rx, ry) in enumerate(det, start=1):
            row = index.get(int(frame))
            if row is None or int(frame) != frame:
                raise InputDataError(
                    f"row {r}, column 1 (frame): frame {det_rows[r - 1][0].strip()} is not in {KINEMATICS_FILE}",
                    path=det_path,
                )
            for t, (x, y) in enumerate(((gx, gy), (rx, ry))):
                if x >= 0 and y >= 0:  # -1, -1 marks "not detected"
                    pixels[row, t, j] = (x, y)
    return ToolTipRecording(
        tool_xyz_mm=kin[:, 0:6].reshape(n, 2, 3) * 1000.0,
        camera_xyz_mm=kin[:, 6:9] * 1000.0,
        pixels=pixels,
        time_s=np.arange(n) / FRAME_RATE_HZ,
        frame_names=names,
        source=str(folder),
    )
