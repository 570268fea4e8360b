"""Point CSVs: numeric columns by name, with row numbers for messages (``docs/landmarks.md``).

The landmark and the robot-calibration CSVs share this format; row numbers are the file's line
numbers (header = 1), as a spreadsheet shows them.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputDataError

CAMERA_COLUMNS = ("cam_x", "cam_y", "cam_z")
PIXEL_COLUMNS = ("left_u", "left_v", "right_u", "right_v")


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
