"""Test driver of tests/test_sweep_store.py: `hvs sweep` in this process, stopped or killed at one
point of the store's writes.

    python tests/_sweep_killer.py POINT:K[:STOP] sweep SWEEP.toml --out OUT

sends this process SIGKILL (SIGSTOP with :STOP) at POINT of the K-th chunk this run computes
(0-based): compute (computed, not yet written), write (half its rows inserted, not committed),
between (committed). The sweep calls `sweep.write_chunk` once per computed chunk, so the points
are reached by replacing that function here, from the test side: before the real one (compute),
with a connection that signals before the middle row's INSERT (write), after it (between).

`kill_worker_at` is run in each Dask worker of a test's cluster (`Client.run`): the first worker
to compute a given chunk SIGKILLs itself mid-chunk (tests/test_dask_sweep.py).
"""

import os
import signal
import sys

from hvs_jax import cli, sweep

POINTS = ("compute", "write", "between")


class _SignalAtRow:
    """The store's connection, signalling before its `at`-th INSERT into rows (0-based)."""

    def __init__(self, con, at, fire):
        self._con, self._at, self._fire, self._n = con, at, fire, 0

    def execute(self, sql, *args):
        if sql.startswith("INSERT INTO rows"):
            if self._n == self._at:
                self._fire()
            self._n += 1
        return self._con.execute(sql, *args)

    def __getattr__(self, name):
        return getattr(self._con, name)


def install(at: str) -> None:
    """Replace sweep.write_chunk so that this process is signalled at `at` ("POINT:K[:STOP]")."""
    point, k, *stop = at.split(":")
    if point not in POINTS or stop not in ([], ["STOP"]):
        raise SystemExit(f"_sweep_killer: bad point {at!r}: POINT:K[:STOP], POINT one of {POINTS}")
    sig = signal.SIGSTOP if stop else signal.SIGKILL
    fire = lambda: os.kill(os.getpid(), sig)
    real, calls = sweep.write_chunk, [0]

    def write_chunk(con, cid, records):
        mine = calls[0] == int(k)
        calls[0] += 1
        if mine and point == "compute":
            fire()
        if mine and point == "write":
            con = _SignalAtRow(con, len(records) // 2, fire)
        real(con, cid, records)
        if mine and point == "between":
            fire()

    sweep.write_chunk = write_chunk


def kill_worker_at(cid: str, marker: str) -> None:
    """In a Dask worker: SIGKILL this process once it has computed chunk `cid`, before the rows
    go back to the driver, if `marker` does not exist yet (created first, naming the pid: one
    kill in all)."""
    real = sweep.compute_chunk

    def compute_chunk(spec, chunk_id, *args):
        records = real(spec, chunk_id, *args)
        if chunk_id == cid:
            try:
                fd = os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
            except FileExistsError:
                return records
            os.write(fd, f"{os.getpid()}\n".encode())
            os.close(fd)
            os.kill(os.getpid(), signal.SIGKILL)
        return records

    sweep.compute_chunk = compute_chunk


if __name__ == "__main__":
    install(sys.argv[1])
    sys.exit(cli.main(sys.argv[2:]))
