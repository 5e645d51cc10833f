"""`hvs sweep --executor dask`: a sweep's chunks computed on Dask workers, the store written here.

The driver (the `hvs sweep` process) plans the chunks, owns the `--out` folder and alone
writes its store (`hvs_jax.sweep`), one transaction per chunk as each chunk's rows come back,
so resume, the fingerprint and the single-writer lock mean what they mean for a local sweep.
A worker runs `compute`: one chunk, a pure function of its arguments (the spec, the static
group, the chunk's rows), returning the chunk's records. Rows are stored by their plan
position, so results.csv and summary.json do not depend on which worker computed a chunk or
when it finished.

- `DaskExecutor(workers=N)` starts a `distributed.LocalCluster` of N worker processes, one
  thread each (a chunk at a time, over the process's devices), and stops it at the end.
  Spawned workers inherit this process's environment: XLA_FLAGS (so each exposes as many CPU
  devices as the driver, and a chunk is the same compiled program as the local executor's:
  the same rows, bit for bit) and the persistent compilation cache's folder.
  `DaskExecutor(scheduler=ADDRESS)` uses a running cluster (`dask scheduler` and
  `dask worker`, dask-jobqueue on Slurm; docs/distributed.md).
- At most `IN_FLIGHT_PER_WORKER` chunks per worker are submitted at a time; the next is
  submitted as one completes. A worker lost mid-chunk (killed, out of memory) has its chunk
  rerun elsewhere by the scheduler; a chunk that arrives twice is stored once (`sweep._run`).
- Each task carries the driver's identity (`identity`: the hash of the package's source and
  the installed version of every locked package). A worker whose own differs computes
  nothing and is named in one line (`WorkerRefused`, exit 2): its rows would mix two models.
- A worker keeps what it built (the experiments of a static group, and so the compiled loop
  of `loop.batched_rollout`) across chunks, in this module (`_BUILDS`): one build and one
  compile per worker per static group.

Nothing here is imported by a local sweep: `import hvs_jax.sweep` does not import dask.
"""

from __future__ import annotations

import collections
import functools
import json
import logging
import os
import time
import uuid

from hvs_jax import _files, _lock, parallel, progress, sweep
from hvs_jax import config as config_lib
from hvs_jax.config import ConfigError

IN_FLIGHT_PER_WORKER = 2  # chunks submitted per worker at once: one running, one queued behind it
RETRIES = 2  # reruns of a chunk whose task raised (a lost worker is the scheduler's allowed-failures)
MAX_GROUPS = 4  # static groups a worker keeps built (`_BUILDS`), the least recently used dropped
CONNECT_TIMEOUT_S = 30


class WorkerRefused(ConfigError):
    """A worker runs other code or other packages than the driver: one line, exit 2."""


class ExecutorError(ConfigError):
    """The Dask executor cannot run (not installed, no scheduler, a chunk killing its workers): one line, exit 2."""


def identity(names=None) -> dict:
    """What a worker must share with the driver for its rows to be the driver's: the hash of the
    package's source (`_files.code_identity`) and the installed version (None: not installed)
    of each package `names` lists (default: every package of requirements.lock; none without it)."""
    if names is None:
        names = sorted(_lock.read_lock()) if _lock.LOCK_FILE.is_file() else []
    return {"code": _files.code_identity()["source_sha256"], "packages": _installed(tuple(names))}


@functools.cache
def _installed(names: tuple) -> dict:
    return {name: _lock.installed(name) for name in names}


def refusal(driver: dict, mine: dict | None = None) -> str | None:
    """Why a worker of identity `mine` (default: this process's, over the driver's packages)
    must not compute the driver's chunks, in words; None when it may."""
    mine = identity(driver["packages"]) if mine is None else mine
    if mine["code"] != driver["code"]:
        return (
            f"runs other hvs_jax code (source {str(mine['code'])[:12]}, the driver's {str(driver['code'])[:12]}): "
            "install the driver's checkout on every worker and restart the workers"
        )
    want = driver["packages"]
    differ = [n for n in want if mine["packages"].get(n) != want[n]]
    if differ:
        n = differ[0]
        more = f" (and {len(differ) - 1} more)" if len(differ) > 1 else ""
        return (
            f"runs other packages: {n} {mine['packages'].get(n) or 'not installed'}, the driver's "
            f"{want[n] or 'not installed'}{more}: install requirements.lock on every worker and restart the workers"
        )
    return None


# ------------------------------------------------------------------------- the worker's side

_BUILDS: collections.OrderedDict = collections.OrderedDict()  # (experiment, static config, seeds) -> builds


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"


def compute(job: dict) -> dict:
    """One chunk on a worker: {"cid", "records", "seconds", "build_s", "devices", "worker"}, or
    {"cid", "refused", "worker"} when this worker's identity is not the driver's."""
    why = refusal(job["identity"])
    if why:
        return {"cid": job["cid"], "refused": why, "worker": _worker_name()}
    t0 = time.perf_counter()
    spec, exp_name, cfg_static = job["spec"], job["experiment"], job["config"]
    key = (exp_name, json.dumps(config_lib.to_dict(cfg_static), sort_keys=True), tuple(spec.seeds))
    builds = _BUILDS.pop(key, None)
    if builds is None:  # this group's first chunk on this worker: its builds (its compile follows)
        builds = sweep.builds_of(spec, exp_name, cfg_static)
    build_s = time.perf_counter() - t0
    _BUILDS[key] = builds  # the most recently used last
    while len(_BUILDS) > MAX_GROUPS:
        _BUILDS.popitem(last=False)
    records = sweep.compute_chunk(spec, job["cid"], exp_name, cfg_static, builds, job["rows"])
    return {
        "cid": job["cid"],
        "records": records,
        "seconds": time.perf_counter() - t0,
        "build_s": build_s,
        "devices": parallel.n_devices(),
        "worker": _worker_name(),
    }


# ------------------------------------------------------------------------- the driver's side


def available() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("dask", "distributed"))


class DaskExecutor:
    """Chunks computed on a Dask cluster: a running one (`scheduler`, its address) or a local
    one of `workers` processes started for the sweep. `stats` holds what the last run measured."""

    def __init__(self, scheduler: str | None = None, workers: int | None = None):
        if (scheduler is None) == (workers is None):
            raise ValueError("DaskExecutor: give one of scheduler and workers")
        if not available():
            raise ExecutorError(
                "--executor dask needs dask and distributed: pip install 'hvs_jax[dask]' "
                "(or pip install -r requirements.lock)"
            )
        self.scheduler, self.workers = scheduler, workers
        self.concurrent = workers or 1  # a local cluster's chunks share this machine's memory (`sweep.jobs`)
        self.stats = self._no_stats()

    @staticmethod
    def _no_stats() -> dict:
        """What `chunks` measures, per run."""
        return {
            "chunks": 0,  # chunks received
            "compute_s": 0.0,  # the workers' time computing them (builds included)
            "build_s": 0.0,  # of which building the experiments (once per worker per static group)
            "write_s": 0.0,  # the driver's time taking each in (`sweep._run`: the store's transaction)
            "wall_s": 0.0,  # from the first connection to the cluster's close
            "first_s": None,  # until the first chunk came back: start-up, a build and a compile
            "first_rows": 0,
            "workers": {},  # worker -> chunks it computed
            "devices": {},  # worker -> its device count
        }

    def info(self) -> dict:
        out = {"name": "dask", "scheduler": self.scheduler or f"local cluster of {self.workers} workers"}
        if self.stats["workers"]:
            out["workers"] = len(self.stats["workers"])
            out["devices_per_worker"] = sorted(set(self.stats["devices"].values()))
        return out

    def _client(self):
        from distributed import Client, LocalCluster

        if self.workers is not None:
            progress.phase(f"starting a local Dask cluster of {self.workers} worker processes")
            cluster = LocalCluster(
                n_workers=self.workers,
                threads_per_worker=1,  # one chunk at a time per process, over all of its devices
                processes=True,
                dashboard_address=None,
                memory_limit=0,  # no nanny restarts on a threshold: `sweep.jobs` checked the chunks' memory
                silence_logs=logging.ERROR,  # not the nannies' notes on stopping the workers at the end
            )
            try:
                return Client(cluster), cluster
            except BaseException:
                cluster.close()
                raise
        progress.phase(f"connecting to the Dask scheduler at {self.scheduler}")
        try:
            return Client(self.scheduler, timeout=CONNECT_TIMEOUT_S), None
        except (OSError, ValueError, TypeError) as e:
            raise ExecutorError(
                f"--scheduler {self.scheduler}: cannot reach a Dask scheduler there ({type(e).__name__}: {e}): "
                "start one with `dask scheduler`, or check the address"
            ) from None

    def chunks(self, spec, todo: list):
        """Yield (chunk id, records) as the workers finish them; nothing is started for no work."""
        if not todo:
            return
        from distributed import KilledWorker, as_completed

        t0 = time.perf_counter()
        self.stats = self._no_stats()
        client, cluster = self._client()
        me, run = identity(), uuid.uuid4().hex[:8]
        plan = {cid: [r[0] for r in rows] for cid, _, _, rows in todo}
        pending = iter(todo)
        futures, submitted, cid_of = as_completed(), [], {}

        def top_up() -> None:
            """Submit chunks until IN_FLIGHT_PER_WORKER per worker thread are out (a worker that
            joins later, as on a Slurm queue, raises the bound at the next chunk's return)."""
            threads = sum(client.nthreads().values())
            while futures.count() < IN_FLIGHT_PER_WORKER * max(1, threads):
                job = next(pending, None)
                if job is None:
                    return
                cid, exp_name, cfg_static, rows = job
                payload = {
                    "identity": me,
                    "cid": cid,
                    "spec": spec,
                    "experiment": exp_name,
                    "config": cfg_static,
                    "rows": rows,
                }
                fut = client.submit(compute, payload, key=f"hvs-chunk-{run}-{cid}", pure=False, retries=RETRIES)
                submitted.append(fut)
                cid_of[fut.key] = cid
                futures.add(fut)

        try:
            top_up()
            for fut in futures:
                try:
                    res = fut.result()
                except KilledWorker as e:
                    raise ExecutorError(
                        f"chunk {cid_of[fut.key]}: each worker that ran it died ({e}); the store keeps every "
                        "chunk written before: rerun to resume, and see the workers' logs (out of memory?)"
                    ) from None
                fut.release()
                if "refused" in res:
                    raise WorkerRefused(f"dask worker {res['worker']} {res['refused']}")
                cid = res["cid"]
                if cid != cid_of[fut.key] or [r[0] for r in res["records"]] != plan[cid]:
                    raise ExecutorError(
                        f"dask worker {res['worker']} returned rows that are not chunk {cid_of[fut.key]}'s"
                    )
                if self.stats["first_s"] is None:
                    self.stats["first_s"], self.stats["first_rows"] = time.perf_counter() - t0, len(res["records"])
                self.stats["chunks"] += 1
                self.stats["compute_s"] += res["seconds"]
                self.stats["build_s"] += res["build_s"]
                self.stats["workers"][res["worker"]] = self.stats["workers"].get(res["worker"], 0) + 1
                self.stats["devices"][res["worker"]] = res["devices"]
                top_up()  # the next chunks go out before this one is written
                tw = time.perf_counter()
                yield cid, res["records"]
                self.stats["write_s"] += time.perf_counter() - tw
        finally:
            client.cancel([f for f in submitted if not f.done()])
            client.close()
            if cluster is not None:
                cluster.close()
            self.stats["wall_s"] += time.perf_counter() - t0
