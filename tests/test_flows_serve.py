"""``ralpmr_flows.serve``: what ``ralpmr serve`` says when an MRI arrives."""

from __future__ import annotations

import types

import prefect.deployments


def test_a_new_mri_is_a_status_line_not_a_warning(tmp_path, monkeypatch, capsys):
    # a case arriving is what serve waits for: it logged "ralpmr: WARNING: MRI in ... changed" on stderr
    from ralpmr_flows import serve

    started = []

    def run_deployment(name, parameters, timeout, as_subflow):  # the server's side: a flow run is created
        started.append((name, parameters, timeout, as_subflow))
        return types.SimpleNamespace(name="marigold-sloth")

    monkeypatch.setattr(prefect.deployments, "run_deployment", run_deployment)
    serve.trigger_preop(tmp_path / "new")
    out, err = capsys.readouterr()
    assert started == [("preop/ralpmr", {"case": str((tmp_path / "new").resolve())}, 0, False)]
    assert out == f"ralpmr serve: new or changed MRI in {tmp_path / 'new'}: started pre-op flow run marigold-sloth\n"
    assert "WARNING" not in err
