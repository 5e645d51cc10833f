"""Gradient tuning of the loop's hand-set parameters with optax (`hvs tune`).

The paper sets alpha = 0.8, the 5 cm hysteresis, the 2 cm rule and W1, W2, C by hand
(Sec. 2.1, 2.3). Here they are tuned by gradient through the loop's relaxation
(`loop.Relaxation`): the Master's choice a probability that blends EtoH and EinH
(master.switch_soft), the 2 cm rule a sigmoid (goal.discount_soft), the arm following its
reference exactly (kinematic execution), and success and time to goal replaced by their
smooth surrogates accumulated in the carry (`loop.soft_progress`: a soft minimum of the tip's
distance to the ball's surface, its sigmoid against the 5 mm tolerance, and the soft time
spent before it):

    J(theta) = mean over rollouts of [ -soft_success + w_time * soft_time_s / horizon_s ]

Noise is reparameterised: every draw is a fixed function of the scenario's key and the
parameters, and the keys stay the same at every step (common random numbers), so J is a
deterministic function of theta. Parameters are optimised in units of their config range,
u in [0, 1] (projected after each Adam step): theta = lo + u (hi - lo), or lo (hi / lo)^u for
a range of more than two decades (the IK weights' scales). The gradient is
checked against central finite differences at the start; the tuned values are then judged
by the hard metric -- the paper's loop with its hard rules and the configured execution
(MJX physics by default) -- on held-out seeds, beside the paper's defaults and the best
point of a small grid scored on the training seeds.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hvs_jax import config as config_lib
from hvs_jax import loop, parallel, stats
from hvs_jax import spec as spec_lib
from hvs_jax._files import atomic_write_text
from hvs_jax.config import ConfigError
from hvs_jax.experiments import servo

# The keys config.py declares TUNABLE: traced, with a derivation that takes a traced value
# (loop.default_params(cfg, overrides)).
TUNABLE = config_lib.tunable_keys()
# Experiments whose surrogate matches the hard criterion: touching, success iff the distance to
# the ball's surface comes within the tolerance (metrics.criterion). The others' criteria (aim,
# mouth, deliver) are not a distance against a tolerance.
SUCCESS_EXPERIMENTS = ("ball", "free")
LOG_SCALE_DECADES = 2.0  # a range wider than this (hi / lo > 100) is optimised in log(theta)
SEED_MAX = spec_lib.SEED_MAX
GRAD_CHECK_RTOL = 0.1  # |autodiff - central FD| / max(|FD|, |autodiff|, floor), per parameter (gradient_check)
GRAD_CHECK_FLOOR = 1e-3  # dJ/du below this (J over a parameter's whole range) counts as zero
FD_STEP = 3e-5  # central-difference step in units of the range: most rollouts keep their discrete path


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """A tuning run, read from TOML by `load_spec` (see sweeps/tune_alpha_hysteresis.toml)."""

    experiment: str
    mode: str
    params: tuple  # dotted keys, each in TUNABLE
    train_seeds: tuple
    heldout_seeds: tuple
    cases: tuple | None  # indices of the experiment's rollouts to use (None: all)
    steps: int
    learning_rate: float  # Adam step, in units of each parameter's config range
    horizon_s: float | None  # None: the experiment's own
    time_weight: float
    fd_step: float  # central-difference step, in units of the config range
    relax: loop.Relaxation
    grid: dict  # dotted key -> list of values; {} for no grid
    base: config_lib.Config


def bounds(key: str) -> tuple[float, float]:
    """(lo, hi) of a numeric config key, from its metadata."""
    meta = config_lib.field_meta(key)
    if meta["lo"] is None or meta["hi"] is None:
        raise ConfigError(f"config key '{key}' has no range to tune in")
    return float(meta["lo"]), float(meta["hi"])


def load_spec(path: str | Path, sets=()) -> TuneSpec:
    """Read and check a tune file (`sets`: --set items on its base config); ConfigError names what is wrong."""
    path = Path(path)
    t = spec_lib.read(path, "tune", {"tune", "relax", "grid"})
    s = spec_lib.check_table(
        t.get("tune", {}),
        "tune",
        {
            "experiment",
            "mode",
            "params",
            "train_seeds",
            "heldout_seeds",
            "cases",
            "steps",
            "learning_rate",
            "horizon_s",
            "time_weight",
            "fd_step",
            "config",
        },
    )
    exp = s.get("experiment", "ball")
    if exp not in SUCCESS_EXPERIMENTS:
        raise ConfigError(f"tune.experiment: {exp!r} is not one of {', '.join(SUCCESS_EXPERIMENTS)}")
    mode = s.get("mode", "hybrid")
    if mode not in servo.MODES:
        raise ConfigError(f"tune.mode: unknown mode {mode!r} (known: {', '.join(servo.MODES)})")
    params = s.get("params", ["goal.alpha", "master.hysteresis_m"])
    if not isinstance(params, list) or not params or not all(isinstance(k, str) for k in params):
        raise ConfigError("tune.params must be a non-empty list of config keys")
    for k in params:
        if k not in TUNABLE:
            raise ConfigError(f"tune.params: {k!r} cannot be tuned (tunable: {', '.join(TUNABLE)})")
    if len(set(params)) != len(params):
        raise ConfigError("tune.params names a key twice")
    train = spec_lib.integers(s, "train_seeds", [0], 0, SEED_MAX, "seeds")
    held = spec_lib.integers(s, "heldout_seeds", [1, 2, 3], 0, SEED_MAX, "seeds")
    if set(train) & set(held):
        raise ConfigError("tune.train_seeds and tune.heldout_seeds must not overlap")
    cases = None if s.get("cases") is None else spec_lib.integers(s, "cases", None, 0, 10_000, "rollout indices")
    horizon = s.get("horizon_s")
    horizon = None if horizon is None else spec_lib.number(s, "horizon_s", None, 0.5, 600.0)
    r = spec_lib.check_table(t.get("relax", {}), "relax", {f.name for f in dataclasses.fields(loop.Relaxation)})
    relax = loop.Relaxation(
        **{
            k: spec_lib.flag(r, k, "relax")
            if isinstance(getattr(loop.Relaxation, k), bool)
            else spec_lib.number(r, k, None, 1e-5, 1.0, "relax")
            for k in r
        }
    )
    base = spec_lib.base_config(s, path, sets)
    if horizon is not None and horizon < base.sim.tick_s:
        raise ConfigError(f"tune.horizon_s = {horizon} is below one tick (sim.tick_s = {base.sim.tick_s})")
    grid = spec_lib.check_table(t.get("grid", {}), "grid", params)
    for setting in spec_lib.grid_settings(grid):
        config_lib.replace(base, setting)  # checks type and range
    spec = TuneSpec(
        experiment=exp,
        mode=mode,
        params=tuple(params),
        train_seeds=train,
        heldout_seeds=held,
        cases=cases,
        steps=spec_lib.integer(s, "steps", 30, 0, 10_000),
        learning_rate=spec_lib.number(s, "learning_rate", 0.05, 1e-6, 1.0),
        horizon_s=horizon,
        time_weight=spec_lib.number(s, "time_weight", 0.5, 0.0, 100.0),
        fd_step=spec_lib.number(s, "fd_step", FD_STEP, 1e-6, 0.5),
        relax=relax,
        grid=dict(grid),
        base=base,
    )
    n = len(servo.build(exp, base, seed=train[0], horizon_s=horizon).labels)
    if spec.cases and max(spec.cases) >= n:
        raise ConfigError(f"tune.cases: index {max(spec.cases)} is out of range ({exp} has {n} rollouts)")
    return spec


# ----------------------------------------------------------------------- the relaxed objective


def _build(spec: TuneSpec, seed: int, relaxed: bool) -> servo.Experiment:
    """The experiment for one seed: relaxed (kinematic, soft rules) for training, else the hard loop."""
    cfg = spec.base
    if relaxed:
        exp = servo.build(spec.experiment, cfg, seed=seed, horizon_s=spec.horizon_s, execution="kinematic")
        exp = dataclasses.replace(exp, task=dataclasses.replace(exp.task, relax=spec.relax))
    else:
        exp = servo.build(spec.experiment, cfg, seed=seed, horizon_s=spec.horizon_s)
    if spec.cases is not None:
        idx = np.asarray(spec.cases)
        exp = dataclasses.replace(
            exp, scenarios=jax.tree.map(lambda x: x[idx], exp.scenarios), labels=[exp.labels[i] for i in spec.cases]
        )
    return exp


def _scenarios(spec: TuneSpec, seeds, relaxed: bool):
    """(task, the scenarios of every seed concatenated)."""
    exps = [_build(spec, s, relaxed) for s in seeds]
    return exps[0].task, jax.tree.map(lambda *x: jnp.concatenate(x), *(e.scenarios for e in exps))


def with_values(cfg: config_lib.Config, mode: str, keys, values) -> loop.LoopParams:
    """LoopParams of `cfg` in `mode` with each tunable dotted key set to its (traced) value."""
    overrides = {k: jnp.asarray(v, jnp.float32) for k, v in zip(keys, values)}
    return loop.with_mode(loop.default_params(cfg, overrides), mode)


def surrogate(metrics: loop.Metrics, horizon_s: float, time_weight: float) -> jax.Array:
    """Each rollout's term of J (module docstring): -soft success + time_weight * soft time / horizon."""
    return -metrics.soft_success + time_weight * metrics.soft_time_s / horizon_s


@dataclasses.dataclass(frozen=True)
class Scale:
    """theta <-> u in [0, 1] over each parameter's config range: linear, or logarithmic where
    the range spans more than LOG_SCALE_DECADES decades (theta = lo (hi / lo)^u)."""

    lo: np.ndarray  # (k,) float64
    hi: np.ndarray
    log: np.ndarray  # (k,) bool

    @classmethod
    def of(cls, keys) -> Scale:
        lo, hi = (np.array(x, np.float64) for x in zip(*(bounds(k) for k in keys)))
        with np.errstate(divide="ignore"):
            log = (lo > 0) & (np.log10(hi / np.where(lo > 0, lo, 1.0)) > LOG_SCALE_DECADES)
        return cls(lo, hi, log)

    def traced_values(self, u) -> jax.Array:
        """theta(u) inside jit, float32 (u clipped to [0, 1], so the gradient is 0 outside)."""
        u = jnp.clip(u, 0.0, 1.0)
        lo, hi = jnp.asarray(self.lo, jnp.float32), jnp.asarray(self.hi, jnp.float32)
        ratio = jnp.asarray(np.where(self.log, self.hi / np.where(self.lo > 0, self.lo, 1.0), 1.0), jnp.float32)
        return jnp.where(jnp.asarray(self.log), lo * ratio**u, lo + u * (hi - lo))

    def values(self, u) -> np.ndarray:
        """theta(u) on the host, float64, clipped into the config range (so a config accepts it)."""
        u = np.clip(np.asarray(u, np.float64), 0.0, 1.0)
        safe_lo = np.where(self.lo > 0, self.lo, 1.0)
        theta = np.where(self.log, safe_lo * (self.hi / safe_lo) ** u, self.lo + u * (self.hi - self.lo))
        return np.where(u >= 1.0, self.hi, np.clip(theta, self.lo, self.hi))  # the ends exactly

    def units(self, values) -> np.ndarray:
        """u(theta), float32."""
        v = np.clip(np.asarray(values, np.float64), self.lo, self.hi)
        safe_lo = np.where(self.lo > 0, self.lo, 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(
                self.log,
                np.log(np.maximum(v, safe_lo) / safe_lo) / np.log(self.hi / safe_lo),
                (v - self.lo) / (self.hi - self.lo),
            )
        return u.astype(np.float32)


class Objective:
    """J(u) on the training rollouts, u the parameters in units of their range (`Scale`); jitted."""

    def __init__(self, spec: TuneSpec):
        task, sc = _scenarios(spec, spec.train_seeds, relaxed=True)
        self.spec, self.scale = spec, Scale.of(spec.params)
        n = jax.tree.leaves(sc)[0].shape[0]
        size = parallel.padded_size(n)
        weight = jnp.arange(size) < n  # padding rollouts (repeats of the last) do not count
        self._args = parallel.shard_batch(parallel.pad_batch((sc, weight.astype(jnp.float32)), size))
        horizon_s = task.n_ticks * spec.base.sim.tick_s

        def j(u, sc, w):
            """The weighted mean of the rollouts' terms; aux: each term and its discrete-path checksum."""
            p = with_values(spec.base, spec.mode, spec.params, self.scale.traced_values(u))
            metrics = jax.vmap(lambda s: loop.rollout(task, p, s))(sc)
            terms = surrogate(metrics, horizon_s, spec.time_weight)
            return jnp.sum(terms * w) / jnp.sum(w), (terms, metrics.events)

        self.n = n
        # One compiled function for everything (values for finite differences included): a
        # second, forward-only compile of the loop would cost more than it saves.
        self._value_and_grad = jax.jit(jax.value_and_grad(j, has_aux=True))

    def evaluate(self, u, mask=None):
        """(J, dJ/du, each training rollout's term, its discrete-path checksum) in one pass.

        `mask` (n,) bool restricts J and its gradient to some rollouts (the terms are all of them).
        """
        w = self._args[1]
        if mask is not None:
            w = parallel.shard_batch(parallel.pad_batch(jnp.asarray(mask, jnp.float32), w.shape[0]) * w)
        (v, (terms, events)), g = self._value_and_grad(jnp.asarray(u, jnp.float32), self._args[0], w)
        return float(v), np.asarray(g), parallel.to_host(terms)[: self.n], parallel.to_host(events)[: self.n]

    def terms(self, u):
        """Each training rollout's term of J and its discrete-path checksum (numpy, real rollouts)."""
        return self.evaluate(u)[2:]

    def value(self, u) -> float:
        return self.evaluate(u)[0]

    def value_and_grad(self, u, mask=None):
        """J and dJ/du by reverse mode; `mask` (n,) bool restricts the mean to some rollouts."""
        return self.evaluate(u, mask)[:2]


def gradient_check(obj: Objective, u, step: float) -> dict:
    """Reverse-mode dJ/du against central differences, per parameter.

    The relaxed loop is piecewise smooth: segment boundaries fall on ticks, detections are
    ray counts, so J jumps where a discrete outcome flips. Autodiff is the derivative within
    the piece; a finite difference across a jump is not. So, per parameter, the check takes
    the rollouts whose discrete path (`Metrics.events`: boundaries, plans, detections, the
    rays each sensor kept) is the same at u - h e_i, u and u + h e_i and compares, on them,
    (J(u + h e_i) - J(u - h e_i)) / 2h with the autodiff gradient of their mean; it passes
    when every relative error is within GRAD_CHECK_RTOL and at least half the rollouts were
    compared. The finite difference of the whole batch, jumps included, is reported beside it.

    The step is small (FD_STEP of the range) because the pieces are: at 1e-3 only 5 and 1 of
    the 22 ball rollouts kept their path for alpha and the hysteresis. Measured on
    sweeps/tune_alpha_hysteresis.toml at the defaults: step 3e-5, 20 and 18 of 22 rollouts
    compared, alpha within 5.9%, the hysteresis within 0.7%; step 1e-5, 6.2% and 3.5%
    (float32 rounding starts to show).
    """
    u = np.asarray(u, np.float32)
    _, g_all, _, ev0 = obj.evaluate(u)
    rows = []
    for i, k in enumerate(obj.spec.params):
        e = np.zeros_like(u)
        e[i] = step
        up, dn = np.minimum(u + e, 1.0), np.maximum(u - e, 0.0)
        (v_up, ev_up), (v_dn, ev_dn) = obj.terms(up), obj.terms(dn)
        du = float(up[i] - dn[i])
        same = (ev_up == ev0) & (ev_dn == ev0)
        fd_all = float(np.mean(v_up - v_dn)) / du
        fd, ad, rel = None, None, None
        if same.any():
            fd = float(np.mean((v_up - v_dn)[same])) / du
            ad = float(obj.value_and_grad(u, mask=same)[1][i])
            rel = abs(ad - fd) / max(abs(fd), abs(ad), GRAD_CHECK_FLOOR)
        ok = rel is not None and rel <= GRAD_CHECK_RTOL and same.mean() >= 0.5
        rows.append(
            {
                "param": k,
                "autodiff": ad,
                "finite_difference": fd,
                "relative_error": rel,
                "rollouts_compared": int(same.sum()),
                "rollouts": int(same.size),
                "ok": bool(ok),
                "autodiff_all": float(g_all[i]),
                "finite_difference_all": fd_all,
            }
        )
    return {"step": step, "rtol": GRAD_CHECK_RTOL, "params": rows, "passed": all(r["ok"] for r in rows)}


def optimise(obj: Objective, u0, steps: int, learning_rate: float, progress=None) -> list[dict]:
    """Adam on J(u), projected onto [0, 1]^k; one history row per step (step 0 = the start)."""
    opt = optax.adam(learning_rate)
    u = jnp.asarray(u0, jnp.float32)
    state = opt.init(u)
    history = []
    t0 = time.perf_counter()
    for step in range(steps + 1):
        value, g = obj.value_and_grad(u)
        values = dict(zip(obj.spec.params, obj.scale.values(u).tolist()))
        history.append({"step": step, "objective": value, **values})
        if progress:
            vals = ", ".join(f"{k}={v:.4g}" for k, v in values.items())
            progress(f"step {step}/{steps}  J={value:.4f}  {vals}  ({time.perf_counter() - t0:.0f} s)")
        if step == steps:
            break
        g = jnp.where(jnp.isfinite(g), g, 0.0)  # a non-finite gradient is no step, never a NaN parameter
        updates, state = opt.update(g, state, u)
        u = jnp.clip(optax.apply_updates(u, updates), 0.0, 1.0)
    return history


# ----------------------------------------------------------------------- hard-metric evaluation


def hard_success(spec: TuneSpec, task: loop.Task, scenarios: loop.Scenario, settings: list[dict]) -> list[dict]:
    """The hard success rate (the paper's rules, the configured execution) of each setting (dotted
    key -> value) on `scenarios`, as one batch through `task`'s one compiled function."""
    n = jax.tree.leaves(scenarios)[0].shape[0]
    ps = [loop.with_mode(loop.default_params(config_lib.replace(spec.base, st)), spec.mode) for st in settings]
    m = loop.run_batch(task, *loop.cross(ps, scenarios))
    ok = (m["success"] & ~m["failed"]).reshape(len(settings), n)
    out = []
    for st, o in zip(settings, ok):
        lo, hi = stats.wilson(int(o.sum()), o.size)
        out.append(
            {"params": st, "success_rate": float(o.mean()), "ci95_lo": lo, "ci95_hi": hi, "rollouts": int(o.size)}
        )
    return out


def _g(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def run(spec: TuneSpec, out: Path, progress=None) -> dict:
    """Gradient check, Adam, the grid's best, held-out hard metrics; writes history.csv and summary.json."""
    say = progress or (lambda m: None)
    out.mkdir(parents=True, exist_ok=True)
    defaults = {k: float(config_lib.get(spec.base, k)) for k in spec.params}
    obj = Objective(spec)
    u0 = obj.scale.units([defaults[k] for k in spec.params])
    say(f"gradient check at the defaults ({len(spec.params)} parameters, step {spec.fd_step} of each range)")
    check = gradient_check(obj, u0, spec.fd_step)
    for r in check["params"]:
        say(
            f"  {r['param']}: on {r['rollouts_compared']}/{r['rollouts']} rollouts of unchanged path: autodiff "
            f"{_g(r['autodiff'])}, finite difference {_g(r['finite_difference'])}, relative error "
            f"{_g(r['relative_error'])} ({'ok' if r['ok'] else 'FAIL'}); whole batch, jumps included: "
            f"{_g(r['finite_difference_all'])}"
        )
    history = optimise(obj, u0, spec.steps, spec.learning_rate, say)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["step", "objective", *spec.params])
    w.writeheader()
    w.writerows(history)
    atomic_write_text(out / "history.csv", buf.getvalue())
    best_step = min(history, key=lambda h: h["objective"])
    tuned = {k: float(best_step[k]) for k in spec.params}

    hard_task, train_sc = _scenarios(spec, spec.train_seeds, relaxed=False)
    grid_best = None
    grid = spec_lib.grid_settings(spec.grid) if spec.grid else []
    if grid:
        say(f"grid: {len(grid)} settings, hard metric on training seeds {list(spec.train_seeds)}")
        scored = hard_success(spec, hard_task, train_sc, [{**defaults, **g} for g in grid])
        best = max(scored, key=lambda r: r["success_rate"])
        u = obj.scale.units([best["params"][k] for k in spec.params])
        grid_best = {**best["params"], "objective": obj.value(u), "train_success_rate": best["success_rate"]}
    settings = {"tuned": tuned, "defaults": defaults}
    if grid_best:
        settings["grid_best"] = {k: grid_best[k] for k in spec.params}
    say(f"held-out seeds {list(spec.heldout_seeds)}: hard metric of {', '.join(settings)}")
    _, held_sc = _scenarios(spec, spec.heldout_seeds, relaxed=False)
    held = hard_success(spec, hard_task, held_sc, list(settings.values()))
    summary = {
        "experiment": spec.experiment,
        "mode": spec.mode,
        "params": list(spec.params),
        "tuned": tuned,
        "tuned_step": int(best_step["step"]),
        "defaults": defaults,
        "grid_best": grid_best,
        "held_out": [
            {"setting": name, **{k: v for k, v in r.items() if k != "params"}, "params": r["params"]}
            for name, r in zip(settings, held)
        ],
        "gradient_check": check,
        "objective": {
            "start": history[0]["objective"],
            "tuned": best_step["objective"],
            "formula": "mean(-soft_success + time_weight * soft_time_s / horizon_s)",
            "time_weight": spec.time_weight,
        },
        "relax": dataclasses.asdict(spec.relax),
        "train_seeds": list(spec.train_seeds),
        "heldout_seeds": list(spec.heldout_seeds),
        "cases": None if spec.cases is None else list(spec.cases),
        "steps": spec.steps,
        "learning_rate": spec.learning_rate,
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary
