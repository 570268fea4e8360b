"""Approximate time synchronisation of recorded streams (100 Hz kinematics ↔ 10 Hz images).

Like ROS ``message_filters.ApproximateTimeSynchronizer`` with two topics and
a ``slop``: each image is paired with the kinematics message closest to it in
time if that one lies within the tolerance (default 10 ms, the paper's
setting); a message is used at most once and pairs keep time order (once a
pair is emitted, older messages are dropped).  Images without a partner are
counted, not paired.

A recorded stream is a CSV file with a header; one column holds the time in
seconds (``time`` by default), the others are kept as they are.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputDataError

DEFAULT_TOLERANCE_S = 0.010


@dataclass(frozen=True)
class SyncResult:
    """Index pairs into the two streams and what could not be paired."""

    index_a: np.ndarray
    index_b: np.ndarray
    offset_s: np.ndarray  # time_a - time_b of each pair
    n_unpaired_b: int

    def __len__(self) -> int:
        return int(self.index_a.shape[0])


def approximate_sync(times_a, times_b, tolerance_s: float = DEFAULT_TOLERANCE_S) -> SyncResult:
    """Pair every message of stream *b* (images) with the nearest message of *a* (kinematics).

    Parameters
    ----------
    times_a, times_b : array_like of float
        Time stamps in seconds (any order; indices refer to the given order).
    tolerance_s : float
        Largest accepted ``|t_a - t_b|``.

    Returns
    -------
    SyncResult
    """
    ta, tb = np.asarray(times_a, dtype=float), np.asarray(times_b, dtype=float)
    if tolerance_s < 0:
        raise ValueError("tolerance must be >= 0")
    oa, ob = np.argsort(ta, kind="stable"), np.argsort(tb, kind="stable")
    sa, sb = ta[oa], tb[ob]
    ia, ib = [], []
    first_free = 0  # messages of a before this one are used or dropped
    for j, t in enumerate(sb):
        k = int(np.searchsorted(sa, t))
        best, best_d = -1, np.inf
        for c in (max(k - 1, first_free), max(k, first_free)):
            if c < len(sa):
                d = abs(sa[c] - t)
                if d < best_d:
                    best, best_d = c, d
        if best >= 0 and best_d <= tolerance_s:
            ia.append(oa[best])
            ib.append(ob[j])
            first_free = best + 1
    pair_a, pair_b = np.asarray(ia, dtype=int), np.asarray(ib, dtype=int)
    dt = ta[pair_a] - tb[pair_b] if len(pair_a) else np.zeros(0)
    return SyncResult(pair_a, pair_b, dt, int(len(tb) - len(pair_b)))


def read_stream_csv(path, time_column: str = "time") -> tuple[np.ndarray, dict]:
    """Read a recorded stream: ``(times_s, {column: values})``.

    Columns whose every value parses as a number become float arrays, the
    others stay strings.  A missing time column or a time that is not a
    number raises :class:`InputDataError` naming the file, row and column.
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise InputDataError("stream file not found", path=path) from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputDataError(f"cannot read CSV: {exc}", path=path) from None
    if not rows:
        raise InputDataError("empty file (expected a header row)", path=path)
    header = [h.strip() for h in rows[0]]
    if time_column not in header:
        raise InputDataError(f"missing column {time_column!r} (columns: {', '.join(header)})", path=path)
    body = [r for r in rows[1:] if any(c.strip() for c in r)]
    cols: dict = {h: [] for h in header}
    for i, r in enumerate(body, start=2):
        if len(r) != len(header):
            raise InputDataError(f"row {i}: {len(r)} values, expected {len(header)}", path=path)
        for h, v in zip(header, r):
            cols[h].append(v.strip())
    out = {}
    for h, vals in cols.items():
        try:
            out[h] = np.array([float(v) for v in vals])
        except ValueError:
            out[h] = np.array(vals, dtype=object)
    t = out[time_column]
    if t.dtype == object or not np.all(np.isfinite(t)):
        bad = next(i for i, v in enumerate(cols[time_column]) if not _is_number(v))
        raise InputDataError(
            f"row {bad + 2}, column {time_column!r}: not a number: {cols[time_column][bad]!r}", path=path
        )
    return t.astype(float), out


def _is_number(v: str) -> bool:
    try:
        return bool(np.isfinite(float(v)))
    except ValueError:
        return False


def sync_csv_streams(
    kinematics_csv, images_csv, tolerance_s: float = DEFAULT_TOLERANCE_S, time_column: str = "time"
) -> tuple[dict, SyncResult]:
    """Pair a recorded kinematics stream with an image stream.

    Returns
    -------
    table : dict
        ``image_time``, ``kinematics_time`` and every other column of both
        streams (image columns prefixed ``image_`` when the names collide) for
        the paired rows, in image time order.
    result : SyncResult
    """
    tk, kin = read_stream_csv(kinematics_csv, time_column)
    ti, img = read_stream_csv(images_csv, time_column)
    res = approximate_sync(tk, ti, tolerance_s)
    table = {"image_time": ti[res.index_b], "kinematics_time": tk[res.index_a]}
    for h, v in kin.items():
        if h != time_column:
            table[h] = v[res.index_a]
    for h, v in img.items():
        if h != time_column:
            table[h if h not in table else f"image_{h}"] = v[res.index_b]
    return table, res
