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

Three gradient estimators (`--estimator`, hvs_jax/estimators.py, docs/estimators.md):

  pathwise  forward mode through the relaxed loop above, with kinematic execution or
            (tune.execution = "physics") through MJX physics, so the gradient sees tracking lag
  smoothed  the gradient of the Gaussian-smoothed *hard* objective (the paper's rules, the
            configured execution), F(u) = E f(u + sigma eps), from antithetic pairs of rollouts
            of one scenario each (common random numbers), one batch per step, where
            f = mean of [ -success + w_time * time_to_goal_s / horizon_s ]
  blend     w pathwise + (1 - w) smoothed, w from the two estimates' measured variances

Adam takes `steps` steps; the tuned setting is the last iterate (a noisy estimate of J is
no basis for picking the best step).

The baseline a user would pick instead, `--estimator optuna` (hvs_jax/tune_optuna.py): Optuna's
TPE on the hard objective f, ask/tell with one batch of the hard loop per generation, its study
in DIR/optuna.sqlite so that a rerun resumes; the tuned setting is its best trial.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hvs_jax import config as config_lib
from hvs_jax import estimators, loop, parallel, stats
from hvs_jax import progress as progress_lib
from hvs_jax import spec as spec_lib
from hvs_jax._files import atomic_write_text, write_summary
from hvs_jax.config import ConfigError
from hvs_jax.experiments import servo

# The keys config.py declares TUNABLE: traced, with a derivation that takes a traced value
# (loop.default_params(cfg, overrides)).
TUNABLE = config_lib.tunable_keys()
# Experiments whose surrogate matches the hard criterion: touching, success iff the distance to
# the ball's surface comes within the tolerance (metrics.criterion); on "moving" the ball never
# stops and its first touch ends the action. The others' criteria (aim, mouth, deliver) are not a
# distance against a tolerance.
SUCCESS_EXPERIMENTS = ("ball", "free", "moving")
LOG_SCALE_DECADES = 2.0  # a range wider than this (hi / lo > 100) is optimised in log(theta)
SEED_MAX = spec_lib.SEED_MAX
GRAD_CHECK_RTOL = 0.1  # |autodiff - central FD| / max(|FD|, |autodiff|, floor), per parameter (gradient_check)
GRAD_CHECK_FLOOR = 1e-3  # dJ/du below this (J over a parameter's whole range) counts as zero
FD_STEP = 3e-5  # central-difference step in units of the range: most rollouts keep their discrete path
# A rollout's |J(u + h) - 2 J(u) + J(u - h)| above this (J's units) is a jump within the step that
# its discrete path does not show (gradient_check). Measured at FD_STEP on
# sweeps/tune_alpha_hysteresis.toml at the defaults, 66 rollouts: on rollouts that keep their
# path, 95% under 2.1e-6 (alpha) and 0.9e-6 (hysteresis), the largest 3.5e-6 (float32 rounding
# of the loop); two one-sided jumps of 7.8e-6 and 1.4e-5.
GRAD_CHECK_JUMP = 6e-6
ESTIMATORS = ("pathwise", "smoothed", "blend", "optuna")  # hvs_jax/estimators.py; optuna: hvs_jax/tune_optuna.py
EXECUTIONS = ("kinematic", "physics")  # the pathwise estimator's relaxed loop
SIGMA = 0.05  # smoothing radius, in units of each parameter's range (alpha: 0.05; hysteresis: 2.5 cm)
BLEND_GAMMA = 0.1  # the blend's bias budget on ||g_pathwise - g_smoothed||, in dJ per unit of range
HARD_CHUNK = 264  # the hard loop's compiled batch (every hard evaluation runs in chunks of this size)
OPTUNA_TRIALS = 32  # --estimator optuna: complete trials the study runs to (tune.trials)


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
    estimator: str = "pathwise"  # ESTIMATORS
    execution: str = "kinematic"  # the pathwise estimator's execution (EXECUTIONS)
    sigma: float = SIGMA  # smoothing radius, units of the range
    pairs: int | None = None  # antithetic pairs per step (smoothed, blend); None: one per training rollout
    blend_gamma: float = BLEND_GAMMA
    sample_seed: int = 0  # the smoothed estimator's perturbations (numpy Generator seed)
    chunk: int = HARD_CHUNK
    trials: int = OPTUNA_TRIALS  # optuna: complete trials the study runs to
    trials_per_batch: int | None = None  # optuna: trials per generation; None: as many as fill one chunk


def bounds(key: str) -> tuple[float, float]:
    """(lo, hi) of a numeric config key, from its metadata."""
    meta = config_lib.field_meta(key)
    if meta["lo"] is None or meta["hi"] is None:
        raise ConfigError(f"config key '{key}' has no range to tune in")
    return float(meta["lo"]), float(meta["hi"])


def _one_of(table: dict, key: str, default: str, allowed) -> str:
    v = table.get(key, default)
    if v not in allowed:
        raise ConfigError(f"tune.{key}: unknown value {v!r} (known: {', '.join(allowed)})")
    return v


def load_spec(path: str | Path, sets=(), estimator: str | None = None) -> TuneSpec:
    """Read and check a tune file, a path or a shipped tune file's name (`config.resolve`; `sets`:
    --set items on its base config; `estimator`: the command line's, over the file's);
    ConfigError names what is wrong."""
    path = config_lib.resolve(path, "tune")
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
            "estimator",
            "execution",
            "sigma",
            "pairs",
            "blend_gamma",
            "sample_seed",
            "chunk",
            "trials",
            "trials_per_batch",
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
        estimator=_one_of({"estimator": estimator} if estimator else s, "estimator", "pathwise", ESTIMATORS),
        execution=_one_of(s, "execution", "kinematic", EXECUTIONS),
        sigma=spec_lib.number(s, "sigma", SIGMA, 1e-4, 0.5),
        pairs=None if s.get("pairs") is None else spec_lib.integer(s, "pairs", None, 1, 100_000),
        blend_gamma=spec_lib.number(s, "blend_gamma", BLEND_GAMMA, 0.0, 1e3),
        sample_seed=spec_lib.integer(s, "sample_seed", 0, 0, SEED_MAX),
        chunk=spec_lib.integer(s, "chunk", HARD_CHUNK, 1, 65_536),
        trials=spec_lib.integer(s, "trials", OPTUNA_TRIALS, 1, 100_000),
        trials_per_batch=None
        if s.get("trials_per_batch") is None
        else spec_lib.integer(s, "trials_per_batch", None, 1, 65_536),
    )
    if spec.estimator == "optuna":
        from hvs_jax import tune_optuna

        tune_optuna.import_optuna()  # a missing optuna is one line before any work
    n = len(servo.build(exp, base, seed=train[0], horizon_s=horizon).labels)
    if spec.cases and max(spec.cases) >= n:
        raise ConfigError(f"tune.cases: index {max(spec.cases)} is out of range ({exp} has {n} rollouts)")
    return spec


# ----------------------------------------------------------------------- the relaxed objective


def _build(spec: TuneSpec, seed: int, relaxed: bool) -> servo.Experiment:
    """The experiment for one seed: relaxed (soft rules, spec.execution) for pathwise, else the hard loop."""
    cfg = spec.base
    if relaxed:
        exp = servo.build(spec.experiment, cfg, seed=seed, horizon_s=spec.horizon_s, execution=spec.execution)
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
    """J(u) on the training rollouts through the relaxed loop, u the parameters in units of their
    range (`Scale`); jitted. Each rollout's term and its own gradient come out of one pass (a
    vmap of `value_and_grad_fwd`), so the pathwise estimate's variance is measured, not assumed."""

    def __init__(self, spec: TuneSpec):
        task, sc = _scenarios(spec, spec.train_seeds, relaxed=True)
        self.spec, self.scale = spec, Scale.of(spec.params)
        n = jax.tree.leaves(sc)[0].shape[0]
        self._sc = parallel.shard_batch(parallel.pad_batch(sc, parallel.padded_size(n)))
        horizon_s = task.n_ticks * spec.base.sim.tick_s

        def term(u, s):
            """One rollout's term of J; aux: its discrete-path checksum."""
            p = with_values(spec.base, spec.mode, spec.params, self.scale.traced_values(u))
            metrics = loop.rollout(task, p, s)
            return surrogate(metrics, horizon_s, spec.time_weight), metrics.events

        self.n = n
        # One compiled function for everything (values for finite differences included): a
        # second, forward-only compile of the loop would cost more than it saves.
        self._per_rollout = jax.jit(jax.vmap(functools.partial(value_and_grad_fwd, term), in_axes=(None, 0)))

    def per_rollout(self, u):
        """(each training rollout's term (n,), its gradient dterm/du (n, k), its checksum (n,)), numpy."""
        (terms, events), g = self._per_rollout(jnp.asarray(u, jnp.float32), self._sc)
        return tuple(parallel.to_host(x)[: self.n] for x in (terms, g, events))

    def terms(self, u):
        """Each training rollout's term of J and its discrete-path checksum (numpy, real rollouts)."""
        terms, _, events = self.per_rollout(u)
        return terms, events

    def value(self, u) -> float:
        return float(self.per_rollout(u)[0].mean())


def value_and_grad_fwd(f, u, *args):
    """(f(u, *args), aux) and df/du (k,) by forward mode: one tangent per parameter, pushed through
    f beside its value (`jax.jvp`, vmapped over the basis e_1..e_k; the value does not depend on
    the tangent, so it stays unbatched, `out_axes=None`, and is computed once). For f = one
    rollout of the relaxed loop and the few parameters a tune file names, forward mode compiles
    and runs faster than reverse mode: it neither transposes the loop nor keeps each tick's values
    for the way back (docs/estimators.md, "Forward mode"). f returns (a scalar, aux), as for
    `jax.value_and_grad(..., has_aux=True)`.
    """

    def along(e):
        return jax.jvp(lambda v: f(v, *args), (u,), (e,), has_aux=True)

    value, dvalue, aux = jax.vmap(along, out_axes=(None, 0, None))(jnp.eye(u.shape[0], dtype=u.dtype))
    return (value, aux), dvalue


def gradient_check(obj: Objective, u, step: float) -> dict:
    """Forward-mode dJ/du against central differences, per parameter.

    The relaxed loop is piecewise smooth: segment boundaries fall on ticks, detections are
    ray counts, so J jumps where a discrete outcome flips. Autodiff is the derivative within
    the piece; a finite difference across a jump is not. So, per parameter, the check takes
    the rollouts whose discrete path (`Metrics.events`: boundaries, plans, detections, the
    rays each sensor kept) is the same at u - h e_i, u and u + h e_i and compares, on them,
    (J(u + h e_i) - J(u - h e_i)) / 2h with the autodiff gradient of their mean; it passes
    when every relative error is within GRAD_CHECK_RTOL and at least half the rollouts were
    compared. A jump can also hide from the discrete path (seen once, below); a rollout's
    two one-sided differences then disagree, so a rollout whose
    |J(u + h e_i) - 2 J(u) + J(u - h e_i)| exceeds GRAD_CHECK_JUMP is not compared either
    (where neither side is cut at the range's ends). The finite difference of the whole batch,
    jumps included, is reported beside it.

    The step is small (FD_STEP of the range) because the pieces are: at a step of 1e-3 only 5
    and 1 of 22 ball rollouts keep their path for alpha and the hysteresis (on a previous model
    of the loop). On sweeps/tune_alpha_hysteresis.toml at the defaults (66 rollouts, 4 ms
    physics step) at FD_STEP, 61 and 64 rollouts keep their path; one of the hysteresis's 64
    jumps on one side only (its one-sided differences -0.26 and 0.00, its derivative -0.0004),
    which alone puts the mean's finite difference 28% off; with GRAD_CHECK_JUMP 60 and 63 are
    compared, alpha within 0.4%, the hysteresis within 4.4% (docs/estimators.md, "Forward mode").
    """
    u = np.asarray(u, np.float32)
    v0, g0, ev0 = obj.per_rollout(u)  # each rollout's own gradient: any subset's mean is a mean of these
    rows = []
    for i, k in enumerate(obj.spec.params):
        e = np.zeros_like(u)
        e[i] = step
        up, dn = np.minimum(u + e, 1.0), np.maximum(u - e, 0.0)
        (v_up, ev_up), (v_dn, ev_dn) = obj.terms(up), obj.terms(dn)
        du = float(up[i] - dn[i])
        same = (ev_up == ev0) & (ev_dn == ev0)
        if 0.0 <= u[i] - step and u[i] + step <= 1.0:  # neither side cut at the range's ends
            second = np.asarray(v_up, np.float64) - 2.0 * np.asarray(v0, np.float64) + np.asarray(v_dn, np.float64)
            same &= np.abs(second) <= GRAD_CHECK_JUMP
        fd_all = float(np.mean(v_up - v_dn)) / du
        fd, ad, rel = None, None, None
        if same.any():
            fd = float(np.mean((v_up - v_dn)[same])) / du
            ad = float(g0[same, i].mean())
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
                "autodiff_all": float(g0[:, i].mean()),
                "finite_difference_all": fd_all,
            }
        )
    return {"step": step, "rtol": GRAD_CHECK_RTOL, "params": rows, "passed": all(r["ok"] for r in rows)}


class HardObjective:
    """The hard objective: the paper's loop (hard rules, the configured execution) on the
    training rollouts, each rollout's term -success + time_weight * time_to_goal_s / horizon_s.

    Every hard evaluation of a tune run (the smoothed estimator's pairs, the grid, the held-out
    check) goes through this one task in chunks of `spec.chunk` rollouts: one compile.
    """

    def __init__(self, spec: TuneSpec):
        self.spec, self.scale = spec, Scale.of(spec.params)
        self.task, self.scenarios = _scenarios(spec, spec.train_seeds, relaxed=False)
        self.n = jax.tree.leaves(self.scenarios)[0].shape[0]
        self.horizon_s = self.task.n_ticks * spec.base.sim.tick_s
        keys, base, mode = spec.params, spec.base, spec.mode
        self._params = jax.jit(jax.vmap(lambda u: with_values(base, mode, keys, self.scale.traced_values(u))))

    def run(self, params: loop.LoopParams, scenarios: loop.Scenario) -> dict:
        """Metrics (numpy) of a batch of (params, scenario) rollouts, chunk by chunk."""
        n, c = jax.tree.leaves(scenarios)[0].shape[0], self.spec.chunk
        parts = []
        for i in range(0, n, c):
            piece = jax.tree.map(lambda x, i=i: x[i : i + c], (params, scenarios))
            parts.append(loop.run_batch(self.task, *piece, pad_to=c))
        return {k: np.concatenate([m[k] for m in parts]) for k in parts[0]}

    def terms(self, m: dict) -> np.ndarray:
        ok = m["success"] & ~m["failed"]
        return -ok.astype(np.float64) + self.spec.time_weight * m["time_to_goal_s"] / self.horizon_s

    def at(self, u_batch, cases) -> np.ndarray:
        """Each rollout's hard term at u_batch[j] (units of the range, clipped into [0, 1]) on
        training rollout cases[j]."""
        p = self._params(jnp.asarray(u_batch, jnp.float32))
        sc = jax.tree.map(lambda x: x[np.asarray(cases)], self.scenarios)
        return self.terms(self.run(p, sc))


@dataclasses.dataclass
class Smoothed:
    """The smoothed estimator's state between steps: its perturbations' generator and the next
    training rollout to pair (pairs cycle through the training rollouts in a fixed order)."""

    hard: HardObjective
    pairs: int
    sigma: float
    rng: np.random.Generator
    next_case: int = 0

    def estimate(self, u) -> dict:
        """The antithetic estimate of grad F_sigma(u) from `pairs` pairs: one batch of 2 pairs rollouts."""
        k, m, n = len(u), self.pairs, self.hard.n
        cases = (self.next_case + np.arange(m)) % n
        self.next_case = int((self.next_case + m) % n)
        eps = self.rng.standard_normal((m, k))
        u = np.asarray(u, np.float64)
        f = self.hard.at(np.concatenate([u + self.sigma * eps, u - self.sigma * eps]), np.concatenate([cases, cases]))
        samples = estimators.antithetic_samples(f[:m], f[m:], eps, self.sigma)
        g, v = estimators.mean_and_variance(samples)
        return {"value": float(f.mean()), "grad": g, "variance": v, "rollouts": 2 * m, "samples": samples}


def pathwise_estimate(obj: Objective, u) -> dict:
    """The pathwise estimate: the mean of the training rollouts' own gradients, and its variance."""
    terms, g, _ = obj.per_rollout(u)
    mean, v = estimators.mean_and_variance(g)
    return {"value": float(terms.mean()), "grad": mean, "variance": v, "rollouts": obj.n}


def estimator_fn(spec: TuneSpec, obj: Objective | None, hard: HardObjective | None):
    """u -> {value, grad, variance, rollouts[, weight]} for spec.estimator."""
    if spec.estimator == "pathwise":
        return lambda u: pathwise_estimate(obj, u)
    sm = Smoothed(hard, spec.pairs or hard.n, spec.sigma, np.random.default_rng(spec.sample_seed))
    if spec.estimator == "smoothed":
        return sm.estimate

    def blended(u):
        p, z = pathwise_estimate(obj, u), sm.estimate(u)
        g, v, w = estimators.blend(p["grad"], p["variance"], z["grad"], z["variance"], spec.blend_gamma)
        return {"value": z["value"], "grad": g, "variance": v, "rollouts": p["rollouts"] + z["rollouts"], "weight": w}

    return blended


def optimise(estimate, params, scale: Scale, u0, steps: int, learning_rate: float, progress=None) -> list[dict]:
    """Adam on J(u) from `estimate` (u -> {value, grad, variance, rollouts[, weight]}), projected
    onto [0, 1]^k; one history row per step (step 0 = the start), with the rollouts used so far."""
    opt = optax.adam(learning_rate)
    u = jnp.asarray(u0, jnp.float32)
    state = opt.init(u)
    history, used = [], 0
    t0 = time.perf_counter()
    with progress_lib.bar(steps + 1, "tune", "steps") as bar:
        for step in range(steps + 1):
            est = estimate(np.asarray(u))
            used += est["rollouts"]
            g = np.asarray(est["grad"], np.float64)
            values = dict(zip(params, scale.values(u).tolist()))
            row = {"step": step, "objective": est["value"], "rollouts": used, "grad_norm": float(np.linalg.norm(g))}
            row |= {"grad_std": float(np.sqrt(est["variance"])), "weight": est.get("weight", float("nan"))}
            history.append(row | values)
            if progress:
                vals = ", ".join(f"{k}={v:.4g}" for k, v in values.items())
                took = time.perf_counter() - t0
                progress(f"step {step}/{steps}  J={est['value']:.4f}  {vals}  ({used} rollouts, {took:.0f} s)")
            bar.update(1)
            if step == steps:
                break
            g = jnp.where(jnp.isfinite(g), g, 0.0).astype(jnp.float32)  # a non-finite gradient is no step, never a NaN
            updates, state = opt.update(g, state, u)
            u = jnp.clip(optax.apply_updates(u, updates), 0.0, 1.0)
    return history


# ----------------------------------------------------------------------- hard-metric evaluation


def hard_success(hard: HardObjective, scenarios: loop.Scenario, settings: list[dict]) -> list[dict]:
    """The hard success rate (the paper's rules, the configured execution) of each setting (dotted
    key -> value) on `scenarios`, through `hard`'s one compiled function."""
    spec = hard.spec
    n = jax.tree.leaves(scenarios)[0].shape[0]
    ps = [loop.with_mode(loop.default_params(config_lib.replace(spec.base, st)), spec.mode) for st in settings]
    m = hard.run(*loop.cross(ps, scenarios))
    ok = (m["success"] & ~m["failed"]).reshape(len(settings), n)
    t = hard.terms(m).reshape(len(settings), n)
    out = []
    for st, o, term in zip(settings, ok, t):
        lo, hi = stats.wilson(int(o.sum()), o.size)
        out.append(
            {
                "params": st,
                "success_rate": float(o.mean()),
                "ci95_lo": lo,
                "ci95_hi": hi,
                "rollouts": int(o.size),
                "hard_objective": float(term.mean()),
            }
        )
    return out


def _g(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def run(spec: TuneSpec, out: Path, progress=None) -> dict:
    """Gradient check (pathwise, blend), Adam with spec.estimator (or Optuna's study,
    `tune_optuna.tune`), the grid's best, held-out hard metrics; writes history.csv and summary.json."""
    say = progress or (lambda m: None)
    out.mkdir(parents=True, exist_ok=True)
    say(f"tune {spec.experiment} ({spec.mode}): building the rollouts of seeds {list(spec.train_seeds)} (training)")
    defaults = {k: float(config_lib.get(spec.base, k)) for k in spec.params}
    scale = Scale.of(spec.params)
    u0 = scale.units([defaults[k] for k in spec.params])
    obj = Objective(spec) if spec.estimator in ("pathwise", "blend") else None
    hard = HardObjective(spec)
    check = None
    if obj is not None:
        say(f"gradient check at the defaults ({len(spec.params)} parameters, step {spec.fd_step} of each range)")
        check = gradient_check(obj, u0, spec.fd_step)
        for r in check["params"]:
            say(
                f"  {r['param']}: on {r['rollouts_compared']}/{r['rollouts']} rollouts of unchanged path: autodiff "
                f"{_g(r['autodiff'])}, finite difference {_g(r['finite_difference'])}, relative error "
                f"{_g(r['relative_error'])} ({'ok' if r['ok'] else 'FAIL'}); whole batch, jumps included: "
                f"{_g(r['finite_difference_all'])}"
            )
    study = None
    if spec.estimator == "optuna":
        from hvs_jax import tune_optuna

        say(f"estimator optuna (TPE): {spec.trials} trials on the hard loop, {hard.n} training rollouts each")
        study = tune_optuna.tune(spec, hard, out, defaults, say)
        history, tuned = study["history"], study["tuned"]
        start, end, tuned_step = study["start"], study["best"], None
        used = len(history) * hard.n
    else:
        say(f"estimator {spec.estimator}: {spec.steps} Adam steps")
        history = optimise(estimator_fn(spec, obj, hard), spec.params, scale, u0, spec.steps, spec.learning_rate, say)
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)
        atomic_write_text(out / "history.csv", buf.getvalue())
        last = history[-1]
        tuned = {k: float(last[k]) for k in spec.params}
        start, end, tuned_step, used = history[0]["objective"], last["objective"], int(last["step"]), last["rollouts"]

    grid_best, grid_rollouts = None, 0
    grid = spec_lib.grid_settings(spec.grid) if spec.grid else []
    if grid:
        say(f"grid: {len(grid)} settings, hard metric on training seeds {list(spec.train_seeds)}")
        scored = hard_success(hard, hard.scenarios, [{**defaults, **g} for g in grid])
        grid_rollouts = sum(r["rollouts"] for r in scored)
        best = max(scored, key=lambda r: (r["success_rate"], -r["hard_objective"]))
        grid_best = {**best["params"], "hard_objective": best["hard_objective"]}
        grid_best["train_success_rate"] = best["success_rate"]
        # Beside the history's objective: the surrogate (pathwise) or the hard objective (smoothed, blend).
        u = scale.units([best["params"][k] for k in spec.params])
        grid_best["objective"] = obj.value(u) if spec.estimator == "pathwise" else best["hard_objective"]
    settings = {"tuned": tuned, "defaults": defaults}
    if grid_best:
        settings["grid_best"] = {k: grid_best[k] for k in spec.params}
    say(f"held-out seeds {list(spec.heldout_seeds)}: hard metric of {', '.join(settings)}")
    _, held_sc = _scenarios(spec, spec.heldout_seeds, relaxed=False)
    held = hard_success(hard, held_sc, list(settings.values()))
    summary = {
        "experiment": spec.experiment,
        "mode": spec.mode,
        "estimator": spec.estimator,
        "execution": spec.execution if obj is not None else None,
        "params": list(spec.params),
        "tuned": tuned,
        "tuned_step": tuned_step,
        "defaults": defaults,
        "grid_best": grid_best,
        "rollouts": {"tuning": int(used), "grid": grid_rollouts},
        "held_out": [
            {"setting": name, **{k: v for k, v in r.items() if k != "params"}, "params": r["params"]}
            for name, r in zip(settings, held)
        ],
        "gradient_check": check,
        "optuna": None if study is None else study["info"],
        "objective": {
            "start": start,
            "tuned": end,
            "formula": {
                "pathwise": "mean(-soft_success + time_weight * soft_time_s / horizon_s), relaxed loop",
                "smoothed": "mean(-success + time_weight * time_to_goal_s / horizon_s) at u +- sigma eps, hard loop",
                "blend": "the smoothed estimator's (hard loop)",
                "optuna": "mean(-success + time_weight * time_to_goal_s / horizon_s) at each trial, hard loop",
            }[spec.estimator],
            "time_weight": spec.time_weight,
        },
        "relax": dataclasses.asdict(spec.relax),
        "sigma": spec.sigma,
        "pairs": spec.pairs or hard.n,
        "train_seeds": list(spec.train_seeds),
        "heldout_seeds": list(spec.heldout_seeds),
        "cases": None if spec.cases is None else list(spec.cases),
        "steps": spec.steps,
        "learning_rate": spec.learning_rate,
        "config": config_lib.to_dict(spec.base),
    }
    write_summary(out / "summary.json", summary)
    return summary
