"""Sweeps: thousands of rollouts over loop parameters x experiments x seeds, chunk by chunk.

A sweep file names the parameters (dotted config keys) and their values (a grid, or ranges
sampled at random), the experiments, modes and seeds. Every rollout becomes one row; rows
are grouped by the settings of static keys (those that change shapes or the compiled
task: rates, tools, timing), and each group is cut into chunks of one compiled shape.
Finished chunks are appended to `results.csv` as they complete; a rerun skips them, so a
sweep killed midway resumes where it stopped, with nothing lost or repeated.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hvs_jax import config as config_lib
from hvs_jax import loop
from hvs_jax.config import ConfigError
from hvs_jax.experiments import servo, table1

# Keys that change the compiled task (shapes, schedules, the model): a new group each.
STATIC_PREFIXES = ("workcell.", "sim.", "arm.kp", "arm.kv", "arm.joint_", "arm.home", "kinect.rate_hz",
                   "kinect.latency_s", "stereo.rate_hz", "stereo.latency_s", "master.fusion", "planner.planning",
                   "planner.execution", "experiment.")
METRIC_OF = {"ball": "success_rate", "bullseye": "accuracy_mm", "straw": "success_rate", "hand": "success_rate",
             "free": "success_rate"}
COLUMNS = ["chunk", "experiment", "setting", "mode", "seed", "case", "success", "failed", "time_to_goal_s",
           "iterations", "accuracy_mm", "min_distance_mm", "einh_ticks", "lost_ticks"]


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    experiments: tuple
    modes: tuple
    seeds: tuple
    settings: tuple  # tuple of dicts: dotted key -> value
    chunk: int
    base: config_lib.Config


def _is_static(key: str) -> bool:
    return key.startswith(STATIC_PREFIXES)


def check_table(table, name: str, allowed=None) -> dict:
    """A spec file's section `name` as a dict, its keys all in `allowed` (None: any); else ConfigError."""
    if not isinstance(table, dict):
        raise ConfigError(f"'{name}' must be a table ([{name}])")
    for k in table:
        if allowed is not None and k not in allowed:
            raise ConfigError(f"unknown key '{name}.{k}' (known: {', '.join(sorted(allowed))})")
    return table


def grid_settings(grid: dict) -> list[dict]:
    """Every combination of a [grid] section's values (dotted key -> list), in file order."""
    keys = list(grid)
    for k in keys:
        if not isinstance(grid[k], list) or not grid[k]:
            raise ConfigError(f"grid.{k} must be a non-empty list of values")
    return [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep file; ConfigError names what is wrong."""
    path = Path(path)
    t = config_lib.read_toml(path, "sweep")
    known = {"sweep", "grid", "random"}
    for k in t:
        if k not in known:
            raise ConfigError(f"unknown sweep section '{k}' (known: {', '.join(sorted(known))})")
    s = check_table(t.get("sweep", {}), "sweep",
                    {"experiments", "modes", "seeds", "chunk", "config", "samples", "sample_seed"})
    experiments = tuple(s.get("experiments", ["ball"]))
    for e in experiments:
        if e not in servo.EXPERIMENTS:
            raise ConfigError(f"sweep.experiments: unknown experiment {e!r} (known: {', '.join(servo.EXPERIMENTS)})")
    modes = tuple(s.get("modes", ["hybrid"]))
    for m in modes:
        if m not in servo.MODES:
            raise ConfigError(f"sweep.modes: unknown mode {m!r} (known: {', '.join(servo.MODES)})")
    seeds = tuple(int(x) for x in s.get("seeds", [0]))
    chunk = int(s.get("chunk", 256))
    if chunk < 1:
        raise ConfigError("sweep.chunk must be at least 1")
    base = config_lib.load_named(s.get("config"), path)
    grid, rnd = check_table(t.get("grid", {}), "grid"), check_table(t.get("random", {}), "random")
    if grid and rnd:
        raise ConfigError("a sweep has either [grid] or [random], not both")
    if grid:
        settings = grid_settings(grid)
    elif rnd:
        n = int(s.get("samples", 16))
        rng = np.random.default_rng(int(s.get("sample_seed", 0)))
        for k, v in rnd.items():
            if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v) and v[0] <= v[1]):
                raise ConfigError(f"random.{k} must be [low, high]")
        settings = [{k: float(rng.uniform(*v)) for k, v in rnd.items()} for _ in range(n)]
    else:
        settings = [{}]
    for st in settings:  # every setting must make a valid config
        config_lib.replace(base, st)
    return SweepSpec(experiments, modes, seeds, tuple(settings), chunk, base)


def _rows_plan(spec: SweepSpec):
    """Work list per (experiment, static group): [(setting index, mode, seed)]."""
    plan = {}
    for exp in spec.experiments:
        for si, st in enumerate(spec.settings):
            static = tuple(sorted((k, json.dumps(v)) for k, v in st.items() if _is_static(k)))
            for mode in spec.modes:
                for seed in spec.seeds:
                    plan.setdefault((exp, static), []).append((si, mode, seed))
    return plan


def _done_chunks(results: Path) -> set:
    if not results.exists():
        return set()
    with open(results) as f:
        return {row["chunk"] for row in csv.DictReader(f)}


def run(spec: SweepSpec, out: Path, progress=None, max_chunks: int | None = None) -> dict:
    """Run (or resume) the sweep into `out`; returns the summary (also written)."""
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.csv"
    done = _done_chunks(results)
    plan = _rows_plan(spec)
    jobs = []  # (chunk id, experiment, static, items)
    for (exp_name, static), items in plan.items():
        cfg_static = config_lib.replace(spec.base, {k: json.loads(v) for k, v in static})
        e0 = servo.build(exp_name, cfg_static, seed=0)
        cases = len(e0.labels)
        rows = [(si, mode, seed, c) for si, mode, seed in items for c in range(cases)]
        for k in range(0, len(rows), spec.chunk):
            cid = f"{exp_name}|{'&'.join(f'{a}={b}' for a, b in static) or '-'}|{k // spec.chunk}"
            jobs.append((cid, exp_name, cfg_static, rows[k:k + spec.chunk]))
    total_rollouts = sum(len(j[3]) for j in jobs)
    todo = [j for j in jobs if j[0] not in done]
    t0, ran, n_done = time.perf_counter(), 0, total_rollouts - sum(len(j[3]) for j in todo)
    compiled = {}  # (experiment, static group) -> the built scenarios of each seed
    new_file = not results.exists()
    for cid, exp_name, cfg_static, rows in todo[:max_chunks]:
        key = (exp_name, id(cfg_static))
        if key not in compiled:
            compiled[key] = {seed: servo.build(exp_name, cfg_static, seed=seed) for seed in spec.seeds}
        builds = compiled[key]
        task = builds[spec.seeds[0]].task
        ps, scs = [], []
        for si, mode, seed, c in rows:
            cfg = config_lib.replace(cfg_static, spec.settings[si])
            ps.append(loop.default_params(cfg).replace(kinect_only=jnp.asarray(mode == "kinect_only")))
            scs.append(jax.tree.map(lambda x: x[c], builds[seed].scenarios))
        n = len(rows)
        stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
        m = loop.run_batch(task, stack(ps), stack(scs), pad_to=spec.chunk)
        with open(results, "a", newline="") as fh:
            w = csv.writer(fh)
            if new_file:
                w.writerow(COLUMNS + sorted({k for st in spec.settings for k in st}))
                new_file = False
            keys = sorted({k for st in spec.settings for k in st})
            for j, (si, mode, seed, c) in enumerate(rows):
                w.writerow([cid, exp_name, si, mode, seed, c, int(m["success"][j]), int(m["failed"][j]),
                            f"{m['time_to_goal_s'][j]:.3f}", int(m["iterations"][j]), f"{m['accuracy_m'][j] * 1e3:.3f}",
                            f"{m['min_distance_m'][j] * 1e3:.3f}", int(m["einh_ticks"][j]), int(m["lost_ticks"][j])]
                           + [spec.settings[si].get(k, "") for k in keys])
        ran += n
        n_done += n
        if progress:
            el = time.perf_counter() - t0
            rate = ran / el
            eta = (total_rollouts - n_done) / rate if rate > 0 else float("inf")
            bar = "#" * int(30 * n_done / total_rollouts)
            progress(f"[{bar:<30}] {n_done}/{total_rollouts} rollouts  {rate:.1f} rollouts/s  ETA {eta:.0f} s")
    summary = summarise(spec, results)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def summarise(spec: SweepSpec, results: Path) -> dict:
    """Per experiment: each setting's metric with a 95% interval, and the best setting."""
    rows = list(csv.DictReader(open(results))) if results.exists() else []
    out = {"experiments": {}, "settings": list(spec.settings), "complete": True}
    for exp in spec.experiments:
        metric = METRIC_OF[exp]
        per = []
        for si, st in enumerate(spec.settings):
            sel = [r for r in rows if r["experiment"] == exp and int(r["setting"]) == si]
            if not sel:
                out["complete"] = False
                continue
            ok = np.array([int(r["success"]) and not int(r["failed"]) for r in sel], bool)
            if metric == "success_rate":
                val = float(ok.mean())
                lo, hi = table1.wilson(int(ok.sum()), len(ok))
            else:  # accuracy: median over successes, bootstrap 95% interval
                acc = np.array([float(r["accuracy_mm"]) for r, o in zip(sel, ok) if o])
                if acc.size == 0:
                    val, lo, hi = None, None, None
                else:
                    val = float(np.median(acc))
                    b = np.random.default_rng(0).choice(acc, (1000, acc.size)).astype(float)
                    lo, hi = (float(x) for x in np.percentile(np.median(b, axis=1), [2.5, 97.5]))
            per.append({"setting": si, "params": st, metric: val, "ci95": [lo, hi], "rollouts": len(sel)})
        valid = [p for p in per if p[metric] is not None]
        best = None
        if valid:
            best = (max if metric == "success_rate" else min)(valid, key=lambda p: p[metric])
        out["experiments"][exp] = {"metric": metric, "settings": per, "best": best}
    return out
