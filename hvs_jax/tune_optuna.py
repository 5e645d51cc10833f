"""Optuna (TPE) as the baseline tuner beside the gradient estimators (`hvs tune --estimator optuna`).

A black-box search on the same *hard* objective the smoothed estimator differentiates and the
grid scores: f(theta) = mean over the training rollouts of [-success + w_time * time_to_goal_s
/ horizon_s], the paper's loop with its hard rules and the configured execution, common random
numbers (every trial sees the same training rollouts, so f is deterministic in theta).

Optuna's ask/tell runs it in generations: each generation asks `trials_per_batch` trials
(by default as many as fill one compiled chunk of the hard loop, `tune.HardObjective`), scores
them all in one batch (one `loop.run_batch` when trials x training rollouts <= tune.chunk) and
tells the results. The first trial is the paper's defaults (enqueued), where the gradient
tuners start. The sampler is Optuna's TPESampler with its defaults (multivariate, constant
liar for the trials of a generation still running), seeded afresh each generation from
(tune.sample_seed, the number of its first trial): a generation's trials are a function of the
trials told before it, so a run resumed after an interruption asks what an uninterrupted run asks.

The study lives in DIR/optuna.sqlite (`optuna.storages.RDBStorage`, study STUDY_NAME), with
the fingerprint of what its values depend on (`fingerprint`). Rerunning `hvs tune` with the
same --out resumes it: trials already told are read back, not recomputed; trials asked but
never told (an interrupted generation) are scored with the parameters they were given; then
it asks until `tune.trials` trials are complete. A stored study of another fingerprint is
refused. The tuned setting is the best trial (lowest f on the training rollouts); like every
tuner's, it is judged on the held-out seeds (`tune.run`).

CMA-ES is not offered: Optuna's CmaEsSampler needs the `cmaes` package, which the lock does
not hold.
"""

from __future__ import annotations

import csv
import io
import json
import time
import warnings
from pathlib import Path

import numpy as np

from hvs_jax import _files
from hvs_jax import config as config_lib
from hvs_jax._files import atomic_write_text
from hvs_jax.config import ConfigError

STORAGE = "optuna.sqlite"
STUDY_NAME = "hvs-tune"
FORMAT = 1  # of the fingerprint kept in the study's user attributes


def import_optuna():
    """The optuna module, or a ConfigError of one line naming the extra that installs it."""
    try:
        import optuna
    except ImportError:
        raise ConfigError(
            "--estimator optuna needs the optuna package, which is not installed: pip install 'hvs_jax[optuna]'"
        ) from None
    return optuna


def fingerprint(spec) -> dict:
    """What a trial's value depends on: the objective (experiment, mode, parameters and their
    ranges, training rollouts, horizon, time weight, base config), the sampler's seed and
    generation size, and the code (`_files.code_identity`). Not the budget (`trials`: a rerun
    with more continues the study), the held-out seeds or the grid."""
    from hvs_jax import tune

    return {
        "format": FORMAT,
        "code": _files.code_identity()["source_sha256"],
        "experiment": spec.experiment,
        "mode": spec.mode,
        "params": {k: list(tune.bounds(k)) for k in spec.params},
        "train_seeds": list(spec.train_seeds),
        "cases": None if spec.cases is None else list(spec.cases),
        "horizon_s": spec.horizon_s,
        "time_weight": spec.time_weight,
        "chunk": spec.chunk,
        "sampler": "tpe",
        "sample_seed": spec.sample_seed,
        "trials_per_batch": spec.trials_per_batch,
        "config": config_lib.to_dict(spec.base),
    }


def generation_seed(sample_seed: int, first_trial: int) -> int:
    """The TPE sampler's seed for one generation: a function of the spec's seed and the number of
    the generation's first trial only."""
    return int(np.random.SeedSequence([sample_seed, first_trial]).generate_state(1)[0])


def _open(optuna, out: Path, fp: dict):
    """The folder's study (created with fingerprint `fp`, or loaded and checked against it) and its storage."""
    from hvs_jax import sweep

    path = out / STORAGE
    try:
        import sqlalchemy.exc

        db_errors = (sqlalchemy.exc.SQLAlchemyError,)
    except ImportError:  # pragma: no cover - optuna's RDB storage depends on it
        db_errors = ()
    try:
        storage = optuna.storages.RDBStorage(f"sqlite:///{path}")
        study = optuna.create_study(storage=storage, study_name=STUDY_NAME, direction="minimize", load_if_exists=True)
        stored = study.user_attrs.get("fingerprint")
        if stored is None and not study.trials:
            study.set_user_attr("fingerprint", fp)
            stored = fp
    except db_errors + (RuntimeError, ValueError) as e:
        raise ConfigError(
            f"{path} is not a readable Optuna study ({type(e).__name__}: {e}): use another --out"
        ) from None
    diff = sweep.first_difference(stored, json.loads(json.dumps(fp))) if isinstance(stored, dict) else "no fingerprint"
    if diff:
        storage.engine.dispose()
        raise ConfigError(
            f"{out} holds an Optuna study of another tune spec or code ({diff}): its trials would mix two "
            f"objectives; use another --out (or remove {path})"
        )
    return study, storage


def _suggest(trial, spec, scale) -> dict:
    from hvs_jax import tune

    out = {}
    for i, k in enumerate(spec.params):
        lo, hi = tune.bounds(k)
        out[k] = float(trial.suggest_float(k, lo, hi, log=bool(scale.log[i])))
    return out


def _run_study(optuna, study, storage, spec, hard, out: Path, defaults: dict, batch: int, say):
    """Ask, score and tell generations of `batch` trials until spec.trials trials are complete:
    (trials told before, trials scored now, hard batches run)."""
    from hvs_jax import progress as progress_lib
    from hvs_jax import tune as tune_lib

    TrialState = optuna.trial.TrialState
    scale = tune_lib.Scale.of(spec.params)
    if not study.trials:
        study.enqueue_trial(defaults)  # trial 0: where the gradient tuners start
    done = lambda: len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
    resumed = done()
    evaluated, batches = 0, 0
    if resumed:
        say(f"optuna: resuming {out / STORAGE}: {resumed} trials told, not recomputed")
    t0 = time.perf_counter()
    with progress_lib.bar(max(spec.trials, resumed), "tune", "trials", initial=resumed) as bar:
        while True:
            running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
            stale = [t for t in running if set(t.params) != set(spec.params)]  # killed between ask and suggest
            for t in stale:
                study.tell(t.number, state=TrialState.FAIL)
            pending = [(t._trial_id, t.number, dict(t.params)) for t in running if t not in stale]
            if not pending:
                left = spec.trials - done()
                if left <= 0:
                    break
                first = len(study.trials)  # the number of the generation's first trial
                study.sampler = optuna.samplers.TPESampler(seed=generation_seed(spec.sample_seed, first))
                generation = 1 + max((t.user_attrs.get("generation", -1) for t in study.trials), default=-1)
                for _ in range(min(batch, left)):
                    trial = study.ask()
                    trial.set_user_attr("generation", generation)
                    pending.append((trial._trial_id, trial.number, _suggest(trial, spec, scale)))
            settings = [{**defaults, **p} for _, _, p in pending]
            scored = tune_lib.hard_success(hard, hard.scenarios, settings)  # one batch of the hard loop
            batches += 1
            for (trial_id, number, _), r in zip(pending, scored):
                storage.set_trial_user_attr(trial_id, "train_success_rate", r["success_rate"])
                study.tell(number, r["hard_objective"])
            evaluated += len(pending)
            bar.update(len(pending))
            best = study.best_trial
            vals = ", ".join(f"{k}={best.params[k]:.4g}" for k in spec.params)
            g = study.get_trials(deepcopy=False)[pending[0][1]].user_attrs.get("generation")
            say(
                f"optuna generation {g}: trials {pending[0][1]}-{pending[-1][1]}, {done()}/{spec.trials} "
                f"told; best J={best.value:.4f} (trial {best.number}: {vals})  "
                f"({evaluated * hard.n} rollouts now, {time.perf_counter() - t0:.0f} s)"
            )
    return resumed, evaluated, batches


def tune(spec, hard, out: Path, defaults: dict, say=lambda m: None) -> dict:
    """Run (or resume) the study in `out` to spec.trials complete trials; write history.csv.

    Returns {"history": one row per complete trial, "tuned": the best trial's values,
    "start": the defaults' value, "best": the best value, "info": the summary's "optuna" block}.
    """
    optuna = import_optuna()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    TrialState = optuna.trial.TrialState
    batch = spec.trials_per_batch or max(1, spec.chunk // hard.n)
    study, storage = _open(optuna, out, fingerprint(spec))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            resumed, evaluated, batches = _run_study(optuna, study, storage, spec, hard, out, defaults, batch, say)
        trials = sorted(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)), key=lambda t: t.number)
        best = study.best_trial
    finally:
        storage.engine.dispose()
    history = []
    for i, t in enumerate(trials):
        row = {
            "trial": t.number,
            "generation": int(t.user_attrs.get("generation", -1)),
            "objective": float(t.value),
            "train_success_rate": float(t.user_attrs.get("train_success_rate", float("nan"))),
            "rollouts": (i + 1) * hard.n,
        }
        history.append(row | {k: float(t.params[k]) for k in spec.params})
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(history[0]))
    w.writeheader()
    w.writerows(history)
    atomic_write_text(out / "history.csv", buf.getvalue())
    info = {
        "sampler": "tpe",
        "storage": STORAGE,
        "study": STUDY_NAME,
        "trials": len(trials),
        "trials_per_batch": batch,
        "best_trial": best.number,
        "train_success_rate": float(best.user_attrs.get("train_success_rate", float("nan"))),
        "resumed_trials": resumed,
        "evaluated_trials": evaluated,
        "hard_batches": batches,
    }
    return {
        "history": history,
        "tuned": {k: float(best.params[k]) for k in spec.params},
        "start": history[0]["objective"],
        "best": float(best.value),
        "info": info,
    }
