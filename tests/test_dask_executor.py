"""`hvs sweep --executor dask`'s driver, on a real local cluster of two worker processes with the
fake batch of tests/_fake_batch.py (no loop compiled): the rows a local sweep stores, whatever
order the chunks arrive in; a worker of other code or other packages refused in one line (exit
2); the local executor imports no Dask."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hvs_jax import cli, dask_executor, loop, sweep

TESTS = Path(__file__).parent
FAKE = TESTS / "_fake_batch.py"
sys.path.insert(0, str(TESTS))
from _fake_batch import fake_run_batch  # noqa: E402
from _store import stored_in  # noqa: E402

from benchmarks.dask_scaling import summary_body  # noqa: E402  (summary.json less its provenance)


@pytest.fixture(scope="module")
def fake_local(sweep_spec_path, tmp_path_factory):
    """The tiny sweep (conftest.py: 48 rollouts, 3 chunks) with the fake batch, local executor."""
    out = tmp_path_factory.mktemp("fake_local") / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop, "run_batch", fake_run_batch)
        sweep.run(sweep.load_spec(sweep_spec_path), out)
    return out


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes, each computing with the fake batch (its preload) if it computes at all."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, preload=[str(FAKE)]
    ) as c:
        yield c


def _error_lines(capsys) -> list[str]:
    """stderr's lines past the progress lines (hvs_jax.progress): the error, one line, last."""
    err = capsys.readouterr().err.splitlines()
    mine = [x for x in err if x.startswith("hvs:")]
    assert err[-1:] == mine[-1:], err
    return mine


def _same_results(out, ref):
    assert (out / "results.csv").read_bytes() == (ref / "results.csv").read_bytes()
    assert summary_body(out / "summary.json") == summary_body(ref / "summary.json")


class _Shuffled(sweep.LocalExecutor):
    """Every chunk, the last first and twice, then the rest in reverse: as a cluster may return them."""

    def chunks(self, spec, todo):
        got = list(super().chunks(spec, todo))
        yield from [got[-1], *reversed(got)]


def test_chunks_in_any_order_and_twice_store_the_same_rows_once(sweep_spec_path, fake_local, tmp_path, monkeypatch):
    monkeypatch.setattr(loop, "run_batch", fake_run_batch)
    spec = sweep.load_spec(sweep_spec_path)
    s = sweep.run(spec, tmp_path / "out", executor=_Shuffled())
    assert s["complete"] and s["rollouts"] == {"done": 48, "total": 48}
    chunks, rows = stored_in(tmp_path / "out")
    assert sorted(chunks) == sorted(j[0] for j in sweep.jobs(spec)) and len(rows) == 48 == len(set(rows))
    _same_results(tmp_path / "out", fake_local)


@pytest.mark.parametrize(
    "change, says",
    [
        (
            lambda i: {**i, "code": "0" * 64},
            lambda i: f"runs other hvs_jax code (source {i['code'][:12]}, the driver's 000000000000)",
        ),
        (
            lambda i: {**i, "packages": {**i["packages"], "jax": "0.0.1"}},
            lambda i: f"runs other packages: jax {i['packages']['jax']}, the driver's 0.0.1:",
        ),
    ],
    ids=["code", "packages"],
)
def test_a_worker_of_other_code_or_packages_is_refused(
    sweep_spec_path, cluster, tmp_path, capsys, monkeypatch, change, says
):
    """The driver's identity travels with each task; a worker whose own differs computes nothing."""
    real = dask_executor.identity()
    monkeypatch.setattr(dask_executor, "identity", lambda: change(real))
    out = tmp_path / "out"
    argv = ["sweep", str(sweep_spec_path), "--out", str(out), "--executor", "dask"]
    assert cli.main([*argv, "--scheduler", cluster.scheduler_address]) == 2
    err = _error_lines(capsys)
    assert len(err) == 1 and err[0].startswith("hvs: error: dask worker tcp://"), err
    assert says(real) in err[0] and err[0].endswith("restart the workers"), err
    assert stored_in(out) == ([], [])


@pytest.mark.parametrize(
    "opts, says",
    [
        (["--workers", "2"], "--workers needs --executor dask"),
        (["--scheduler", "tcp://127.0.0.1:8786"], "--scheduler needs --executor dask"),
        (["--executor", "dask"], "needs one of --scheduler ADDRESS"),
        (["--executor", "dask", "--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], "needs one of"),
    ],
)
def test_executor_options_are_checked_before_the_folder(sweep_spec_path, tmp_path, capsys, opts, says):
    assert cli.main(["sweep", str(sweep_spec_path), "--out", str(tmp_path / "out"), *opts]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_no_scheduler_at_the_address_is_one_line(sweep_spec_path, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(dask_executor, "CONNECT_TIMEOUT_S", 1)
    argv = ["sweep", str(sweep_spec_path), "--out", str(tmp_path / "out"), "--executor", "dask"]
    assert cli.main([*argv, "--scheduler", "tcp://127.0.0.1:9"]) == 2
    err = _error_lines(capsys)
    assert len(err) == 1 and "--scheduler tcp://127.0.0.1:9: cannot reach a Dask scheduler there" in err[0], err


_LOCAL_THEN_WORKERS = """
import sys
sys.path.insert(0, {tests!r})
import hvs_jax
from hvs_jax import cli, loop
from _fake_batch import fake_run_batch
loop.run_batch = fake_run_batch
assert cli.main(["sweep", {spec!r}, "--out", {local!r}]) == 0
print("imported:", sorted(m for m in sys.modules if m.split(".")[0] in ("dask", "distributed")), flush=True)
sys.exit(cli.main(["sweep", {spec!r}, "--out", {dask!r}, "--executor", "dask", "--workers", "2"]))
"""


def test_workers_start_a_local_cluster_and_a_local_sweep_imports_no_dask(sweep_spec_path, fake_local, tmp_path):
    """`--workers 2` in a fresh process (its workers preload the fake batch): the local
    executor's rows, after a local sweep in that process that imported neither dask nor distributed."""
    code = _LOCAL_THEN_WORKERS.format(
        tests=str(TESTS), spec=str(sweep_spec_path), local=str(tmp_path / "local"), dask=str(tmp_path / "dask")
    )
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__PRELOAD=json.dumps([str(FAKE)]))
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "imported: []" in r.stdout.splitlines(), r.stdout
    for out in ("local", "dask"):
        _same_results(tmp_path / out, fake_local)
