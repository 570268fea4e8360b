"""Approximate time synchronisation on synthetic 100 Hz / 10 Hz streams with jitter and drops."""

import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.tooltips.sync import approximate_sync, read_stream_csv, sync_csv_streams


def streams(seed=0, drop_kin=0.0, jitter_s=0.002):
    rng = np.random.default_rng(seed)
    t_kin = np.arange(0, 30, 0.01) + rng.normal(0, jitter_s, 3000)
    keep = rng.random(3000) >= drop_kin
    t_img = 0.003 + np.arange(0, 30, 0.1) + rng.normal(0, jitter_s, 300)
    return t_kin[keep], t_img


def test_every_image_pairs_with_its_nearest_kinematics():
    t_kin, t_img = streams()
    res = approximate_sync(t_kin, t_img, 0.010)
    assert len(res) == len(t_img) and res.n_unpaired_b == 0
    nearest = np.abs(t_kin[None, :] - t_img[:, None]).argmin(1)
    assert np.array_equal(res.index_a, nearest[res.index_b])
    assert np.all(np.abs(res.offset_s) <= 0.010)


def test_drops_leave_images_unpaired_and_counted():
    t_kin, t_img = streams(seed=1, drop_kin=0.8)
    res = approximate_sync(t_kin, t_img, 0.004)
    assert 0 < res.n_unpaired_b < len(t_img)
    assert len(res) + res.n_unpaired_b == len(t_img)
    assert np.all(np.abs(res.offset_s) <= 0.004)
    # each kinematics message used once, in time order
    assert len(np.unique(res.index_a)) == len(res)
    assert np.all(np.diff(t_kin[res.index_a]) > 0)


def test_zero_tolerance_pairs_only_exact_stamps():
    res = approximate_sync([0.0, 0.01, 0.02], [0.01, 0.015], 0.0)
    assert res.index_a.tolist() == [1] and res.n_unpaired_b == 1


def test_csv_streams(tmp_path):
    t_kin, t_img = streams(seed=2)
    kin = tmp_path / "kin.csv"
    kin.write_text("time,psm1_x\n" + "".join(f"{t:.6f},{i * 0.1}\n" for i, t in enumerate(t_kin)))
    img = tmp_path / "img.csv"
    img.write_text("time,left\n" + "".join(f"{t:.6f},img{i}.png\n" for i, t in enumerate(t_img)))
    table, res = sync_csv_streams(kin, img)
    assert len(table["left"]) == len(res) == len(t_img)
    assert table["left"][5] == "img5.png"
    assert np.all(np.abs(table["image_time"] - table["kinematics_time"]) <= 0.010)


def test_csv_errors_name_file_row_and_column(tmp_path):
    p = tmp_path / "kin.csv"
    p.write_text("stamp,x\n0.0,1\n")
    with pytest.raises(InputDataError, match=r"kin\.csv.*missing column 'time'"):
        read_stream_csv(p)
    p.write_text("time,x\n0.0,1\nabc,2\n")
    with pytest.raises(InputDataError, match=r"row 3, column 'time'"):
        read_stream_csv(p)
