"""``ralpmr tooltips train`` / ``evaluate`` end to end (small network, real recording)."""

import json

from conftest import shared
from ralpmr.cli.main import main


def test_train_then_evaluate_json(tmp_path, capsys):
    data = shared("davinci-ar-ds28")
    model = tmp_path / "mlp.npz"
    assert main(["tooltips", "train", "--data", str(data), "--method", "mlp", "--small", "--split", "tail",
                 "-o", str(model)]) == 0
    out = tmp_path / "eval.json"
    assert main(["tooltips", "evaluate", "--model", str(model), "--data", str(data), "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "mlp" in table and "tail" in table
    r = json.loads(out.read_text())
    assert r["method"] == "mlp" and r["split"] == "tail" and r["n_test"] > 600
    assert set(r["left"]) == {"median_px", "mean_px", "p95_px"} and set(r["right"]) == set(r["left"])
    # -o writes the same JSON, as every command's output option (evaluate had only --json)
    out_o = tmp_path / "eval_o.json"
    assert main(["tooltips", "evaluate", "--model", str(model), "--data", str(data), "-o", str(out_o)]) == 0
    timed = {"latency_ms", "batch_latency_ms"}  # measured afresh each run
    again = json.loads(out_o.read_text())
    assert {k: v for k, v in again.items() if k not in timed} == {k: v for k, v in r.items() if k not in timed}
    assert r["latency_ms"] > 0


def test_bad_input_is_one_line_error(tmp_path, capsys):
    (tmp_path / "dataset28.csv").write_text("1,2,3\n")
    rc = main(["tooltips", "train", "--data", str(tmp_path), "--method", "pinhole", "-o", str(tmp_path / "m.npz")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err and "dataset28.csv: row 1" in err
    rc = main(["tooltips", "evaluate", "--model", str(tmp_path / "missing.npz"), "--data", str(tmp_path)])
    assert rc == 1 and "model file not found" in capsys.readouterr().err


def test_evaluating_on_frames_the_model_was_trained_on_is_warned_about(tmp_path, capsys):
    """A random-split model scored on the blocked split: 239 of its 300 test frames were training frames.

    Before: the table only (a hybrid gave 2.9 px there against its honest 5.1 px), nothing said.
    """
    from ralpmr.tooltips.splits import frames_seen_in_training

    data = shared("davinci-ar-ds28")
    model = tmp_path / "pinhole.npz"
    assert main(["tooltips", "train", "--data", str(data), "--method", "pinhole", "--split", "random",
                 "-o", str(model)]) == 0
    capsys.readouterr()
    out = tmp_path / "eval.json"
    assert main(["tooltips", "evaluate", "--model", str(model), "--data", str(data), "--split", "blocked",
                 "--json", str(out)]) == 0
    err = capsys.readouterr().err
    assert "trained on the random split, so 239 of the 300 blocked test frames were among its training frames" in err
    assert json.loads(out.read_text())["test_frames_seen_in_training"] == 239
    assert main(["tooltips", "evaluate", "--model", str(model), "--data", str(data)]) == 0  # its own split
    assert "warning" not in capsys.readouterr().err
    assert frames_seen_in_training(1798, "all", "tail") == (360, 360)  # a model of every frame saw them all
