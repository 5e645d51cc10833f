"""`hvs sweep --executor dask` against the local executor: wall time, rows/s computed and written,
1 vs N workers, and whether results.csv and summary.json are the local executor's byte for byte.

    python -m benchmarks.dask_scaling SWEEP.toml [--set KEY=VALUE ...] [--workers 1,2] [--out DIR]

runs the sweep once with the local executor (first: it also fills the persistent compilation
cache the workers load from), then once per worker count on a local cluster
(`DaskExecutor(workers=N)`), each into a fresh folder under --out, and prints one JSON object.
Each worker exposes as many CPU devices as this process (HVS_JAX_HOST_DEVICES sets both: run the
script again with HVS_JAX_HOST_DEVICES=1 for one device per worker). Per run:

- wall_s: the sweep's whole time (the cluster's start and stop included);
- first_chunk_s: until the first chunk came back (start-up, each worker's build and compile);
- rows_per_s_computed: rollouts / wall_s, what the workers delivered; steady_rows_per_s: the
  same after the first chunk;
- rows_per_s_written: rollouts / the driver's time writing them (SQLite, one transaction per
  chunk); driver_busy: that time's share of the wall time: the driver is no bottleneck while it
  is small;
- compute_s_per_chunk: a worker's time per chunk (its first chunk's build and compile included);
  build_s_per_worker: of which building the experiments, once per worker;
- identical: results.csv bytes, and summary.json less "provenance" and "code", equal the local run's.

Timings go into docs/distributed.md with the machine and the command; this is not a test.
"""

from __future__ import annotations

import json
from pathlib import Path


def summary_body(path: Path) -> str:
    """summary.json as text without its top-level "provenance" and "code" (the command line,
    times, devices and commit, which differ from run to run by design): two sweeps of one spec
    must agree on the rest byte for byte."""
    body = json.loads(Path(path).read_text())
    for key in ("provenance", "code"):
        body.pop(key, None)
    return json.dumps(body, indent=2)


def _same(a: Path, b: Path) -> bool:
    return (a / "results.csv").read_bytes() == (b / "results.csv").read_bytes() and summary_body(
        a / "summary.json"
    ) == summary_body(b / "summary.json")


def _run(spec, out: Path, executor=None) -> dict:
    import time

    from hvs_jax import sweep

    t0 = time.perf_counter()
    s = sweep.run(spec, out, executor=executor)
    wall = time.perf_counter() - t0
    n = s["rollouts"]["done"]
    res = {"wall_s": round(wall, 2), "rollouts": n, "rows_per_s_computed": round(n / wall, 2)}
    if executor is not None:
        st = executor.stats
        res.update(
            executor=s["executor"],
            first_chunk_s=round(st["first_s"], 2),
            steady_rows_per_s=round((n - st["first_rows"]) / max(wall - st["first_s"], 1e-9), 2),
            rows_per_s_written=round(n / max(st["write_s"], 1e-9)),
            driver_busy=round(st["write_s"] / wall, 4),
            chunks_per_worker=sorted(st["workers"].values()),
            compute_s_per_chunk=round(st["compute_s"] / max(st["chunks"], 1), 2),
            build_s_per_worker=round(st["build_s"] / max(len(st["workers"]), 1), 2),
        )
    return res


def main(argv=None) -> int:
    import argparse
    import shutil
    import tempfile

    import hvs_jax  # noqa: F401  (XLA flags before jax starts)
    from hvs_jax import bench, dask_executor, parallel, sweep

    p = argparse.ArgumentParser(prog="python -m benchmarks.dask_scaling")
    p.add_argument("sweep")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--workers", default="1,2", help="worker counts, comma-separated (default 1,2)")
    p.add_argument("--out", help="folder for the runs (default: a temporary one, removed)")
    args = p.parse_args(argv)
    spec = sweep.load_spec(args.sweep, sets=args.set)
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="dask_scaling-"))
    try:
        report = {
            "sweep": args.sweep,
            "set": args.set,
            "devices_per_process": parallel.n_devices(),
            "machine": bench.machine(),
            "local": _run(spec, root / "local"),
        }
        for n in (int(x) for x in args.workers.split(",")):
            ex = dask_executor.DaskExecutor(workers=n)
            r = _run(spec, root / f"dask{n}", ex)
            r["identical"] = _same(root / "local", root / f"dask{n}")
            report[f"dask_{n}_workers"] = r
        print(json.dumps(report, indent=2))
    finally:
        if not args.out:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
