"""Bias and variance of the tuner's gradient estimators, and their tuning curves beside the grid.

For a tune file (sweeps/tune_alpha_hysteresis.toml, sweeps/tune_weights.toml) at the paper's
defaults u0 (in units of each parameter's range, `tune.Scale`):

1. the reference: grad F_sigma(u0) of the Gaussian-smoothed *hard* objective
   F_sigma(u) = E f(u + sigma eps) by central differences, each side a many-sample mean over
   the same draws eps and training rollouts (common random numbers), with its standard error;
2. the smoothed estimator's per-pair samples (`tune.Smoothed`), the pathwise estimator's
   per-rollout gradients (`tune.Objective`, the relaxed loop; kinematic and, with --physics,
   MJX execution) and the blend of the two (`estimators.blend_weight`) at the same budget:
   per rollout budget B, each estimator's bias ||E g - reference||, standard deviation
   sqrt(tr Cov / samples(B)) and RMSE;
3. the tuning curve of each estimator from u0 (`tune.optimise`, the tune file's steps and
   learning rate), the grid's best on the training seeds (hard metric), and the held-out hard
   success of every final setting, the defaults and the grid's best (one batch).

A budget of B rollouts is B samples of the pathwise estimator, B / 2 antithetic pairs of the
smoothed one, and B / 2 of each for the blend. The pathwise estimator's backward pass costs
more than a forward rollout; wall times are reported beside the rollout counts.

    python -m benchmarks.estimators sweeps/tune_alpha_hysteresis.toml --out runs/estimators/alpha_hysteresis
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

import hvs_jax  # noqa: F401  (XLA flags before jax starts)
from hvs_jax import estimators, tune
from hvs_jax import spec as spec_lib
from hvs_jax._files import atomic_write_text
from hvs_jax.config import ConfigError

BUDGETS = (44, 88, 176, 352, 704, 1408)  # rollouts per gradient estimate
REFERENCE_DRAWS = 16  # reference: draws of eps per training rollout, per side of each difference
POOL_DRAWS = 8  # the smoothed estimator's pool: pairs per training rollout
FD_STEP_SIGMAS = 0.5  # the reference's central-difference step, in units of sigma


def reference_gradient(hard: tune.HardObjective, u0, sigma: float, draws: int, rng) -> dict:
    """grad F_sigma(u0) by central differences of many-sample means (module docstring, 1)."""
    k, n = len(u0), hard.n
    h = FD_STEP_SIGMAS * sigma
    cases = np.tile(np.arange(n), draws)
    eps = rng.standard_normal((cases.size, k))
    g, se = np.zeros(k), np.zeros(k)
    for i in range(k):
        e = np.zeros(k)
        e[i] = h
        pts = np.concatenate([u0 + e + sigma * eps, u0 - e + sigma * eps])
        f = hard.at(pts, np.concatenate([cases, cases]))
        d = (f[: cases.size] - f[cases.size :]) / (2 * h)
        g[i], se[i] = d.mean(), d.std(ddof=1) / np.sqrt(d.size)
    return {"grad": g, "stderr": se, "rollouts": 2 * k * cases.size, "fd_step": h, "draws": int(cases.size)}


def _row(bias: float, var: float) -> dict:
    return {"bias": bias, "std": float(np.sqrt(var)), "rmse": float(np.sqrt(bias**2 + var))}


def budget_rows(ref, samples: dict, gamma: float) -> list[dict]:
    """Bias, standard deviation and RMSE per budget for each estimator's per-sample gradients."""
    g_ref = ref["grad"]
    stat = {}
    for name, s in samples.items():
        mean = s.mean(axis=0)
        stat[name] = (mean, float(np.sum(s.var(axis=0, ddof=1))), s.shape[0])
    rows = []
    for b in BUDGETS:
        per = {"pathwise": b, "smoothed": b // 2}
        out = {"budget": b}
        for name in ("pathwise", "smoothed"):
            if name not in stat:
                continue
            mean, tr, m = stat[name]
            var = tr / per[name]
            bias = float(np.linalg.norm(mean - g_ref))
            out[name] = _row(bias, var)
            out[name]["bias_stderr"] = float(np.sqrt(tr / m))  # the bias estimate's own noise
        if "pathwise" in stat and "smoothed" in stat:
            (gp, trp, _), (gs, trs, _) = stat["pathwise"], stat["smoothed"]
            vp, vs = trp / (b // 2), trs / (b // 4)  # half the budget each
            mean, var, w = estimators.blend(gp, vp, gs, vs, gamma)
            bias = float(np.linalg.norm(mean - g_ref))
            out["blend"] = {
                "bias": bias,
                "std": float(np.sqrt(var)),
                "rmse": float(np.sqrt(bias**2 + var)),
                "weight": w,
            }
        rows.append(out)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tune_file")
    ap.add_argument("--out", required=True)
    ap.add_argument("--physics", action="store_true", help="also the pathwise estimator through MJX physics")
    ap.add_argument("--no-tuning", action="store_true", help="bias and variance only")
    ap.add_argument("--estimators", default="pathwise,smoothed,blend", help="tuning curves of these")
    ap.add_argument("--reference-draws", type=int, default=REFERENCE_DRAWS, help="per training rollout and side")
    ap.add_argument("--pool-draws", type=int, default=POOL_DRAWS, help="smoothed pairs per training rollout")
    a = ap.parse_args(argv)
    try:
        spec = tune.load_spec(a.tune_file)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    say = lambda m: print(m, flush=True)  # noqa: E731
    rng = np.random.default_rng(spec.sample_seed + 1)
    scale = tune.Scale.of(spec.params)
    defaults = {k: float(tune.config_lib.get(spec.base, k)) for k in spec.params}
    u0 = scale.units([defaults[k] for k in spec.params]).astype(np.float64)
    hard = tune.HardObjective(spec)
    result = {"tune_file": a.tune_file, "params": list(spec.params), "defaults": defaults, "u0": u0.tolist()}
    result |= {"sigma": spec.sigma, "training_rollouts": hard.n, "blend_gamma": spec.blend_gamma}
    wall = {}

    t = time.perf_counter()
    ref = reference_gradient(hard, u0, spec.sigma, a.reference_draws, rng)
    wall["reference"] = time.perf_counter() - t
    took = wall["reference"]
    say(f"reference grad F_sigma: {ref['grad']} +- {ref['stderr']} ({ref['rollouts']} rollouts, {took:.0f} s)")

    t = time.perf_counter()
    m = a.pool_draws * hard.n
    samples = {"smoothed": tune.Smoothed(hard, m, spec.sigma, rng).estimate(u0)["samples"]}
    wall["smoothed_pool"] = time.perf_counter() - t
    say(f"smoothed pool: mean {samples['smoothed'].mean(axis=0)} ({2 * m} rollouts, {wall['smoothed_pool']:.0f} s)")

    paths = {"pathwise": spec}
    if a.physics:
        paths["pathwise_physics"] = dataclasses.replace(spec, execution="physics")
    objs = {}
    for name, sp in paths.items():
        t = time.perf_counter()
        objs[name] = tune.Objective(sp)
        _, g, _ = objs[name].per_rollout(u0)
        samples[name] = g.astype(np.float64)
        wall[name] = time.perf_counter() - t
        say(f"{name}: mean {g.mean(axis=0)} ({g.shape[0]} rollouts, {wall[name]:.0f} s with its compile)")

    rows = budget_rows(ref, {"pathwise": samples["pathwise"], "smoothed": samples["smoothed"]}, spec.blend_gamma)
    if "pathwise_physics" in samples:
        for r, rp in zip(rows, budget_rows(ref, {"pathwise": samples["pathwise_physics"]}, spec.blend_gamma)):
            r["pathwise_physics"] = rp["pathwise"]
    result |= {
        "reference": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in ref.items()},
        "means": {k: s.mean(axis=0).tolist() for k, s in samples.items()},
        "budgets": rows,
    }

    if not a.no_tuning:
        curves, finals = {}, {}
        for est in a.estimators.split(","):
            sp = dataclasses.replace(spec, estimator=est)
            t = time.perf_counter()
            fn = tune.estimator_fn(sp, objs.get("pathwise"), hard)
            hist = tune.optimise(fn, sp.params, scale, u0, sp.steps, sp.learning_rate, say)
            wall[f"tune_{est}"] = time.perf_counter() - t
            curves[est] = hist
            finals[est] = {k: float(hist[-1][k]) for k in sp.params}
        t = time.perf_counter()
        grid = spec_lib.grid_settings(spec.grid)
        scored = tune.hard_success(hard, hard.scenarios, [{**defaults, **g} for g in grid])
        best = max(scored, key=lambda r: (r["success_rate"], -r["hard_objective"]))
        wall["grid"] = time.perf_counter() - t
        say(f"grid best {best['params']}: train {best['success_rate']:.3f} ({len(grid) * hard.n} rollouts)")
        settings = {**finals, "defaults": defaults, "grid_best": best["params"]}
        _, held_sc = tune._scenarios(spec, spec.heldout_seeds, relaxed=False)
        held = tune.hard_success(hard, held_sc, list(settings.values()))
        result["tuning"] = {
            "curves": curves,
            "grid": {
                "settings": len(grid),
                "rollouts": len(grid) * hard.n,
                "best": best,
                "scored": scored,
            },
            "held_out": {name: r for name, r in zip(settings, held)},
            "heldout_seeds": list(spec.heldout_seeds),
        }
        used = {name: h[-1]["rollouts"] for name, h in curves.items()} | {"grid_best": len(grid) * hard.n}
        for name, r in zip(settings, held):
            say(
                f"held out {name:<9} {r['success_rate']:.3f} [{r['ci95_lo']:.2f}, {r['ci95_hi']:.2f}] "
                f"({used.get(name, 0)} training rollouts) at {r['params']}"
            )
    result["wall_s"] = wall
    atomic_write_text(out / "estimators.json", json.dumps(result, indent=1, default=float) + "\n")
    say(f"wrote {out / 'estimators.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
