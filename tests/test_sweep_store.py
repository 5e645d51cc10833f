"""The sweep store: SIGKILL at any point loses no finished chunk and repeats no row; a changed
spec and a second writer are refused with one line (exit 2)."""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hvs_jax import cli, sweep

ROOT = Path(__file__).resolve().parents[1]
KILLER = Path(__file__).with_name("_sweep_killer.py")  # `hvs sweep`, signalled at one point of the store's writes
sys.path.insert(0, str(KILLER.parent))
from _store import stored_in  # noqa: E402


@pytest.fixture(scope="module")
def spec_dir(sweep_spec_path):
    """The tiny sweep of conftest.py: 48 rollouts in 3 chunks of 16."""
    return sweep_spec_path.parent


@pytest.fixture(scope="module")
def uninterrupted(sweep_one_shot):
    return sweep_one_shot


def _start(spec_dir, out, at):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, str(KILLER), at, "sweep", str(spec_dir / "s.toml"), "--out", str(out)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _killed_at(spec_dir, out, at):
    p = _start(spec_dir, out, at)
    _, err = p.communicate()
    assert p.returncode == -signal.SIGKILL, err[-2000:]


def _csv_rows(path):
    with open(path) as f:
        return [tuple(r.values()) for r in csv.DictReader(f)]


@pytest.mark.e2e
def test_sigkill_anywhere_then_resume(spec_dir, uninterrupted, tmp_path, capsys):
    out = tmp_path / "out"
    _killed_at(spec_dir, out, "compute:0")  # chunk 0 computed, not written
    assert stored_in(out) == ([], [])
    _killed_at(spec_dir, out, "write:0")  # half of chunk 0's rows inserted, not committed
    assert stored_in(out) == ([], [])

    p = _start(spec_dir, out, "between:0:STOP")  # chunk 0 committed; the owner stops, holding the folder
    assert os.WIFSTOPPED(os.waitpid(p.pid, os.WUNTRACED)[1])
    try:
        chunks, rows = stored_in(out)
        assert len(chunks) == 1 and len(rows) == 16
        assert cli.main(["sweep", str(spec_dir / "s.toml"), "--out", str(out)]) == 2  # a second writer
        err = capsys.readouterr().err.strip()
        assert f"in use by another hvs sweep (pid {p.pid})" in err and len(err.splitlines()) == 1
    finally:
        p.kill()
        p.communicate()

    assert cli.main(["sweep", str(spec_dir / "s.toml"), "--out", str(out)]) == 0  # resumes: chunks 1 and 2
    chunks, rows = stored_in(out)
    assert len(chunks) == 3 and len(rows) == 48 == len(set(rows))
    ref_out, ref_summary = uninterrupted
    mine = _csv_rows(out / "results.csv")
    assert len(mine) == 48 == len(set(mine))
    assert (out / "results.csv").read_bytes() == (ref_out / "results.csv").read_bytes()
    stored = json.loads((out / "summary.json").read_text())
    stored.pop("provenance")  # how each run was made: its command line and times differ by design
    body = {k: v for k, v in ref_summary.items() if k != "executor"}  # the run's executor: not in the body
    assert stored == json.loads(json.dumps(body))
    names = sorted(x.name for x in out.iterdir())
    assert names == ["hvs_owner.json", "results.csv", "summary.json", "sweep.lock", "sweep.sqlite"]


@pytest.mark.parametrize(
    "change, names",
    [
        (('"goal.alpha" = [0.6, 0.9]', '"goal.alpha" = [0.5, 0.9]'), "settings[0].goal.alpha: stored 0.6, now 0.5"),
        (("chunk = 16", "chunk = 8"), "chunk: stored 16, now 8"),
        (("seeds = [0]", "seeds = [0, 1]"), "seeds: stored [0] (1 entries), now [0, 1] (2)"),
        (("horizon_s = 6.0", "horizon_s = 5.0"), "config.experiment.horizon_s: stored 6.0, now 5.0"),
    ],
)
@pytest.mark.e2e
def test_changed_spec_is_refused(spec_dir, uninterrupted, tmp_path, change, names, capsys):
    for name in ("s.toml", "base.toml"):
        (tmp_path / name).write_text((spec_dir / name).read_text().replace(*change))
    before = (uninterrupted[0] / "results.csv").read_bytes()
    assert cli.main(["sweep", str(tmp_path / "s.toml"), "--out", str(uninterrupted[0])]) == 2
    err = capsys.readouterr().err.strip()
    assert names in err and "--fresh" in err and len(err.splitlines()) == 1
    assert (uninterrupted[0] / "results.csv").read_bytes() == before  # untouched


@pytest.mark.e2e
def test_fresh_starts_over_and_old_folders_are_refused(spec_dir, uninterrupted, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.csv").write_text((uninterrupted[0] / "results.csv").read_text())  # an older sweep's folder
    for fresh in ([], ["--fresh"]):  # exports without a store are not recognised: never deleted
        assert cli.main(["sweep", str(spec_dir / "s.toml"), "--out", str(out), *fresh]) == 2
        assert "no sweep.sqlite" in capsys.readouterr().err
    assert (out / "results.csv").read_text() == (uninterrupted[0] / "results.csv").read_text()
    spec = sweep.load_spec(spec_dir / "s.toml")
    shutil.copy(uninterrupted[0] / sweep.STORE, out / sweep.STORE)  # a whole sweep's store: cleared by fresh
    s = sweep.run(spec, out, fresh=True, max_chunks=0)
    assert s["rollouts"] == {"done": 0, "total": 48} and not s["complete"]
    assert stored_in(out) == ([], []) and len(_csv_rows(out / "results.csv")) == 0


def test_a_chunk_beyond_memory_is_refused_before_compiling(spec_dir, tmp_path, capsys):
    (tmp_path / "base.toml").write_text((spec_dir / "base.toml").read_text().replace("6.0", "600.0"))
    (tmp_path / "s.toml").write_text((spec_dir / "s.toml").read_text().replace("chunk = 16", "chunk = 1048576"))
    assert cli.main(["sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "sweep.chunk = 1048576 (bullseye): 1048576 rollouts need at least" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.e2e
def test_export_is_whole_or_not_at_all(uninterrupted, tmp_path):
    """A crash halfway through writing results.csv leaves the previous file, and no temporary one."""
    path = tmp_path / "results.csv"
    path.write_text("previous\n")

    def crash():  # with half of the text written to the temporary file
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # the writer sweep.run exports results.csv and summary.json with
        sweep.atomic_write_text(path, (uninterrupted[0] / "results.csv").read_text(), halfway=crash)
    assert path.read_text() == "previous\n" and [p.name for p in tmp_path.iterdir()] == ["results.csv"]
