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
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hvs_jax import config as config_lib
from hvs_jax import loop, stats
from hvs_jax import spec as spec_lib
from hvs_jax.config import ConfigError
from hvs_jax.experiments import servo

METRIC_OF = {
    "ball": "success_rate",
    "bullseye": "accuracy_mm",
    "straw": "success_rate",
    "hand": "success_rate",
    "free": "success_rate",
}
COLUMNS = [
    "chunk",
    "experiment",
    "setting",
    "mode",
    "seed",
    "case",
    "success",
    "failed",
    "time_to_goal_s",
    "iterations",
    "accuracy_mm",
    "min_distance_mm",
    "einh_ticks",
    "lost_ticks",
]


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    experiments: tuple
    modes: tuple
    seeds: tuple
    settings: tuple  # tuple of dicts: dotted key -> value
    chunk: int
    base: config_lib.Config


def _is_static(key: str) -> bool:
    """Keys that change the compiled task (shapes, schedules, the model): a group each (config roles)."""
    return config_lib.role(key) == config_lib.STATIC


def load_spec(path: str | Path, sets=()) -> SweepSpec:
    """Read and check a sweep file (`sets`: --set items on its base config); ConfigError names what is wrong."""
    path = Path(path)
    t = spec_lib.read(path, "sweep", {"sweep", "grid", "random"})
    s = spec_lib.check_table(
        t.get("sweep", {}), "sweep", {"experiments", "modes", "seeds", "chunk", "config", "samples", "sample_seed"}
    )
    experiments = spec_lib.choices(s, "experiments", ["ball"], servo.EXPERIMENTS, "sweep", "experiment")
    modes = spec_lib.choices(s, "modes", ["hybrid"], servo.MODES, "sweep", "mode")
    seeds = spec_lib.integers(s, "seeds", [0], 0, spec_lib.SEED_MAX, "seeds", "sweep")
    chunk = spec_lib.integer(s, "chunk", 256, 1, 1 << 20, "sweep")
    base = spec_lib.base_config(s, path, sets)
    grid = spec_lib.check_table(t.get("grid", {}), "grid")
    rnd = spec_lib.check_table(t.get("random", {}), "random")
    if grid and rnd:
        raise ConfigError("a sweep has either [grid] or [random], not both")
    if grid:
        settings = spec_lib.grid_settings(grid)
    elif rnd:
        n = spec_lib.integer(s, "samples", 16, 1, 1 << 20, "sweep")
        rng = np.random.default_rng(spec_lib.integer(s, "sample_seed", 0, 0, spec_lib.SEED_MAX - 1, "sweep"))
        for k, v in rnd.items():
            if not (
                isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v) and v[0] <= v[1]
            ):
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
            jobs.append((cid, exp_name, cfg_static, rows[k : k + spec.chunk]))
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
            ps.append(loop.with_mode(loop.default_params(cfg), mode))
            scs.append(jax.tree.map(lambda x, c=c: x[c], builds[seed].scenarios))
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
                w.writerow(
                    [
                        cid,
                        exp_name,
                        si,
                        mode,
                        seed,
                        c,
                        int(m["success"][j]),
                        int(m["failed"][j]),
                        f"{m['time_to_goal_s'][j]:.3f}",
                        int(m["iterations"][j]),
                        f"{m['accuracy_m'][j] * 1e3:.3f}",
                        f"{m['min_distance_m'][j] * 1e3:.3f}",
                        int(m["einh_ticks"][j]),
                        int(m["lost_ticks"][j]),
                    ]
                    + [spec.settings[si].get(k, "") for k in keys]
                )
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
                lo, hi = stats.wilson(int(ok.sum()), len(ok))
            else:  # accuracy: median over successes, bootstrap 95% interval
                acc = np.array([float(r["accuracy_mm"]) for r, o in zip(sel, ok) if o])
                if acc.size == 0:
                    val, lo, hi = None, None, None
                else:
                    val = float(np.median(acc))
                    lo, hi = stats.bootstrap_median(acc)
            per.append({"setting": si, "params": st, metric: val, "ci95": [lo, hi], "rollouts": len(sel)})
        valid = [p for p in per if p[metric] is not None]
        best = None
        if valid:
            best = (max if metric == "success_rate" else min)(valid, key=lambda p: p[metric])
        out["experiments"][exp] = {"metric": metric, "settings": per, "best": best}
    return out
