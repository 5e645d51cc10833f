"""`hvs sweep --executor dask` on a real local cluster (two worker processes, started and stopped
here) running the loop: rows byte-identical to the local executor's; a worker SIGKILLed
mid-chunk, its chunk recomputed elsewhere; the driver SIGKILLed, and its rerun resuming from the
store. Each chunk is stored exactly once.

The sweep is conftest.py's tiny one (48 bulls-eye rollouts in 3 chunks of 16): the workers
expose as many devices as this process, so each chunk is the program the local sweep compiled,
loaded from the shared persistent compilation cache.
"""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hvs_jax import cli, sweep

TESTS = Path(__file__).parent
ROOT = TESTS.parent
KILLER = TESTS / "_sweep_killer.py"  # `hvs sweep`, SIGKILLed at one point of the store's writes
sys.path.insert(0, str(TESTS))
import _sweep_killer  # noqa: E402
from _store import stored_in  # noqa: E402

from benchmarks.dask_scaling import summary_body  # noqa: E402  (summary.json less its provenance)


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, memory_limit=0) as c:
        yield c


def _argv(spec_path, out, cluster):
    return ["sweep", str(spec_path), "--out", str(out), "--executor", "dask", "--scheduler", cluster.scheduler_address]


def _complete_and_same(out, sweep_one_shot):
    """Every chunk once, every row once, and the local executor's results.csv and summary.json."""
    chunks, rows = stored_in(out)
    assert len(chunks) == 3 == len(set(chunks)) and len(rows) == 48 == len(set(rows))
    ref = sweep_one_shot[0]
    assert (out / "results.csv").read_bytes() == (ref / "results.csv").read_bytes()
    assert summary_body(out / "summary.json") == summary_body(ref / "summary.json")


@pytest.mark.e2e
def test_rows_are_the_local_executors(sweep_spec_path, sweep_one_shot, cluster, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(_argv(sweep_spec_path, out, cluster)) == 0, capsys.readouterr().err[-2000:]
    _complete_and_same(out, sweep_one_shot)


@pytest.mark.e2e
def test_a_killed_driver_resumes_from_the_store(sweep_spec_path, sweep_one_shot, cluster, tmp_path, capsys):
    """The driver SIGKILLed once chunk 0 is committed (its workers still computing the others);
    the rerun computes chunks 1 and 2 only."""
    out = tmp_path / "out"
    cmd = [sys.executable, str(KILLER), "between:0", *_argv(sweep_spec_path, out, cluster)]
    p = subprocess.run(cmd, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=600)
    assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]
    chunks, rows = stored_in(out)
    assert len(chunks) == 1 and len(rows) == 16
    assert cli.main(_argv(sweep_spec_path, out, cluster)) == 0, capsys.readouterr().err[-2000:]
    _complete_and_same(out, sweep_one_shot)


@pytest.mark.e2e
def test_a_worker_killed_mid_chunk_loses_and_repeats_nothing(sweep_spec_path, sweep_one_shot, cluster, tmp_path):
    """The first worker to compute chunk 1 SIGKILLs itself with the chunk computed, before its rows
    go back: the scheduler reruns the chunk on another worker; the sweep completes."""
    from distributed import Client

    marker = tmp_path / "killed"
    cid = sweep.jobs(sweep.load_spec(sweep_spec_path))[1][0]
    with Client(cluster) as client:
        client.run(_sweep_killer.kill_worker_at, cid, str(marker))
    out = tmp_path / "out"
    assert cli.main(_argv(sweep_spec_path, out, cluster)) == 0
    killed = int(marker.read_text())  # the pid of the worker that killed itself
    with Client(cluster) as client:
        assert killed not in client.run(os.getpid).values()
    _complete_and_same(out, sweep_one_shot)
