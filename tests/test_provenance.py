"""Every summary.json carries its provenance block (`_files.provenance`): the code, the lock, the
devices, the command line and its times."""

import json

from hvs_jax import _files


def test_every_summary_carries_its_provenance(tmp_path):
    from hvs_jax import _lock

    _files.begin(["run", "ball", "--out", "x"])
    _files.write_summary(tmp_path / "summary.json", {"seed": 1}, executor="local")
    p = json.loads((tmp_path / "summary.json").read_text())["provenance"]
    assert p["argv"] == ["hvs", "run", "ball", "--out", "x"] and p["executor"] == "local"
    assert p["code"] == _files.code_identity() and p["lock_matches"] is _lock.lock_status()["matches"]
    assert p["lock_sha256"] == _files.file_sha256(_lock.LOCK_FILE) and len(p["lock_sha256"]) == 64
    assert p["jax_devices"] and p["started_utc"] <= p["finished_utc"] and p["wall_s"] >= 0


def test_a_sweeps_provenance_names_its_executor(sweep_spec_path, tmp_path, monkeypatch):
    import sys
    from pathlib import Path

    from hvs_jax import cli, loop

    sys.path.insert(0, str(Path(__file__).parent))
    from _fake_batch import fake_run_batch

    monkeypatch.setattr(loop, "run_batch", fake_run_batch)
    assert cli.main(["sweep", str(sweep_spec_path), "--out", str(tmp_path / "s"), "--quiet"]) == 0
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["provenance"]["executor"]["name"] == "local" and "executor" not in summary
