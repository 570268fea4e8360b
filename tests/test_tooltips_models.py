"""Splits, projection models, model files and evaluation on the real ds28 recording (small configs)."""

import json

import numpy as np
import pytest

from conftest import shared
from ralpmr.errors import InputDataError, RalpmrError
from ralpmr.tooltips.data import load_recording
from ralpmr.tooltips.evaluate import evaluate, format_table
from ralpmr.tooltips.models import HybridModel, make_model
from ralpmr.tooltips.projector import Projector, load_model, save_model
from ralpmr.tooltips.splits import split_frames, held_out_mask

N = 600  # the first minute of the recording keeps the fits quick


@pytest.fixture(scope="module")
def rec():
    return load_recording(shared("davinci-ar-ds28")).subset(np.arange(N))


@pytest.fixture(scope="module")
def frames():
    train, test = split_frames(N, "blocked")
    return train, test


@pytest.fixture(scope="module")
def pinhole_sync(rec, frames):
    return make_model("pinhole-sync", small=True, max_nfev=30).fit(rec, frames[0])


@pytest.fixture(scope="module")
def hybrid(rec, frames, pinhole_sync):
    return HybridModel(base=pinhole_sync).fit(rec, frames[0])


@pytest.fixture(scope="module")
def mlp(rec, frames):
    return make_model("mlp", small=True).fit(rec, frames[0])


def median_errors(model, rec, test):
    s, p = model.predict_frames(rec, test)
    return np.median(np.linalg.norm(p - s.pixels, axis=-1), axis=0)


def test_splits_are_deterministic_disjoint_and_sized():
    for split in ("random", "blocked", "tail"):
        a, b = held_out_mask(1798, split), held_out_mask(1798, split)
        assert np.array_equal(a, b)
    assert held_out_mask(1798, "random").sum() == 360
    tail = held_out_mask(1798, "tail")
    assert tail.sum() == 360 and tail[-360:].all() and not tail[:-360].any()
    blocked = held_out_mask(1798, "blocked")
    assert blocked.sum() == 300 and blocked[400:500].all() and not blocked[:400].any()
    train, test = split_frames(1798, "blocked")
    assert len(np.intersect1d(train, test)) == 0 and len(train) + len(test) == 1798
    with pytest.raises(RalpmrError, match="unknown split"):
        held_out_mask(10, "sideways")


def test_pinhole_sync_finds_the_video_latency(pinhole_sync, rec, frames):
    # the images trail the kinematics by about 0.38 s at 10 Hz
    assert 3.3 < pinhole_sync.latency_frames < 4.3
    scan = pinhole_sync.info["latency_scan"]
    assert scan["0"] > 2.5 * min(scan.values())
    left, right = median_errors(pinhole_sync, rec, frames[1])
    assert left < 10 and right < 10
    cam = pinhole_sync.camera_parameters()
    assert 300 < cam["left"]["fx"] < 1500 and 1 < cam["baseline_mm"] < 15


def test_hybrid_learns_what_the_physics_misses(hybrid, pinhole_sync, rec, frames):
    base = median_errors(pinhole_sync, rec, frames[1])
    both = median_errors(hybrid, rec, frames[1])
    assert np.all(both <= base + 0.5)
    assert hybrid.latency_frames == pinhole_sync.latency_frames


def test_small_network_beats_the_mean_pixel(mlp, rec, frames):
    s, p = mlp.predict_frames(rec, frames[1])
    mean_px = np.median(np.linalg.norm(s.pixels - s.pixels.mean(0), axis=-1), axis=0)
    assert np.all(median_errors(mlp, rec, frames[1]) < 0.8 * mean_px)
    assert mlp.info["epochs_run"][0] >= mlp.info["best_epoch"][0] >= 1


@pytest.mark.parametrize("which", ["mlp", "pinhole_sync", "hybrid"])
def test_model_file_round_trip_and_projector(which, request, tmp_path, rec, frames):
    model = request.getfixturevalue(which)
    path = save_model(tmp_path / "m.npz", model, extra={"split": "blocked"})
    proj = Projector.load(path, method=model.method)
    s, want = model.predict_frames(rec, frames[1][:30])
    got = proj.project(s.tool_xyz, s.camera_xyz, tool=s.tool)
    assert np.allclose(got, want, atol=1e-4)
    one = proj.project(s.tool_xyz[0], s.camera_xyz[0], tool=["psm1", "psm2"][s.tool[0]])
    assert one.shape == (2, 2) and np.allclose(one, want[0], atol=1e-4)
    assert proj.latency_s == pytest.approx(model.latency_frames / 10)
    with np.load(path, allow_pickle=False) as z:  # no pickled objects inside
        assert all(z[k].dtype != object for k in z.files)


def test_model_file_errors(tmp_path, mlp):
    path = save_model(tmp_path / "m.npz", mlp)
    with pytest.raises(InputDataError, match="is a 'mlp' model, expected 'hybrid'"):
        load_model(path, method="hybrid")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["__meta__"]))
    meta["format_version"] = 99
    arrays["__meta__"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "v99.npz", **arrays)
    with pytest.raises(InputDataError, match="format version 99"):
        load_model(tmp_path / "v99.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(InputDataError, match="junk.npz: not a tool-tip model file"):
        load_model(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(InputDataError, match="no metadata"):
        load_model(tmp_path / "other.npz")
    with pytest.raises(RalpmrError, match="unknown tool"):
        Projector(mlp).project([0, 0, -150], [0, 0, -5], tool="psm3")


def test_evaluate_report(hybrid, rec):
    r = evaluate(hybrid, rec, "blocked")
    assert r["method"] == "hybrid" and r["split"] == "blocked"
    assert r["n_test_frames"] == 100 and 0 < r["n_test"] <= 200
    for cam in ("left", "right"):
        d = r[cam]
        assert 0 < d["median_px"] <= d["p95_px"] and d["mean_px"] > 0
    assert r["latency_ms"] > 0  # the figure itself is a benchmark number (benchmarks/tooltips.py)
    assert "hybrid" in format_table([r])
    json.dumps(r)


@pytest.mark.parametrize("method, units", [("pinhole-sync", 4 + 1 + 1), ("hybrid", 4 + 1 + 1 + 2), ("mlp", 2 * 40)])
def test_training_shows_the_progress_bar_every_long_command_has(method, units, rec, frames, capsys, monkeypatch):
    # before: `ralpmr tooltips train` said nothing for minutes (the paper's network: 500 epochs a tool)
    from ralpmr import progress
    from ralpmr.tooltips.models import fit_model

    monkeypatch.setattr(progress, "SHOW_AFTER_S", 0.0)  # the bar waits 1 s; these small fits may not
    progress.set_enabled(True)  # as when stderr is a terminal
    try:
        fit_model(method, rec, frames[0], small=True, split="blocked")
    finally:
        progress.set_enabled(None)
    err = capsys.readouterr().err
    assert f"training {method}:" in err and f"/{units} [" in err  # redrawn every 0.1 s: the last count may not be
    progress.set_enabled(None)
    fit_model("pinhole", rec, frames[0], small=True)  # outside a terminal (a pipe, a log): no bar
    assert capsys.readouterr().err == ""
