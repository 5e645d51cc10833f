"""Table 1 of the paper (and Sec. 3.4-3.5, free motion) side by side with the simulation.

Medians over the successful rollouts for time to goal, iterations and accuracy, as the
paper reports medians (Sec. 3.2); success rates with Wilson 95% intervals, medians with
percentile-bootstrap 95% intervals (the seed-to-seed spread of one config).

The identification band (`band`): the Kinect error budget is identified only as a family
(experiments/calibrate.py `fit_family`: one fitted temporal noise per latency of the stated
range, each meeting Sec. 3.1's 38 mm). Table 1 is run for each member, and each number is
reported as its range over the family beside the seed-to-seed interval: a difference from
the paper inside the band is not decided by what the paper measured of its sensors.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from hvs_jax import config as config_lib
from hvs_jax import loop, parallel, results, sizes, stats
from hvs_jax import progress as progress_lib
from hvs_jax._files import atomic_write_text
from hvs_jax.config import ConfigError
from hvs_jax.experiments import servo

# Rollouts per protocol case by default: bulls-eye "repeated twice" (Sec. 3.3); the hand
# "moving to 12 different locations repeatedly" (Sec. 3.5, assumed twice).
DEFAULT_REPEATS = {"ball": 1, "bullseye": 2, "straw": 1, "hand": 2, "free": 1}
METRICS = ("success_rate", "time_to_goal_s", "iterations", "accuracy_mm")
FIELDS = (
    [
        "scenario",
        "mode",
        "rollouts",
        "success_rate",
        "success_ci95_lo",
        "success_ci95_hi",
        "time_to_goal_s",
        "iterations",
        "accuracy_mm",
    ]
    + [f"paper_{m}" for m in METRICS]
    + [f"diff_{m}" for m in METRICS]
    + ["success_rate_3cm", "early_release_rate"]
)
# The hand's extra rates (Sec. 3.5; None for the other experiments): success by the 3 cm criterion
# (a sensitivity, metrics.within_radius) and releases before the hand's arrival (Metrics.early_release).
HAND_RATES = {"success_rate_3cm": "within_3cm", "early_release_rate": "early_release"}


def _median(x) -> float | None:
    x = np.asarray(x, float)
    return float(np.median(x)) if x.size else None


def rows_for(name: str, metrics: dict, modes=servo.MODES, criterion: str | None = None) -> list[dict]:
    """One row per mode from servo.run's metrics ((mode, rollout) arrays); no accuracy for a
    touch (`criterion`, the Task's: `results.reports_accuracy`)."""
    accuracy = criterion is None or results.reports_accuracy(criterion)
    rows = []
    for i, mode in enumerate(modes):
        ok = metrics["success"][i] & ~metrics["failed"][i]
        n = int(ok.size)
        lo, hi = stats.wilson(int(ok.sum()), n)
        row = {
            "scenario": name,
            "mode": mode,
            "rollouts": n,
            "success_rate": float(ok.mean()),
            "success_ci95_lo": lo,
            "success_ci95_hi": hi,
            "time_to_goal_s": _median(metrics["time_to_goal_s"][i][ok]),
            "iterations": _median(metrics["iterations"][i][ok]),
            "accuracy_mm": _median(metrics["accuracy_m"][i][ok] * 1e3) if accuracy else None,
        }
        for col, field in HAND_RATES.items():
            row[col] = float(np.mean(metrics[field][i])) if name == "hand" and field in metrics else None
        for m, x in (
            ("time_to_goal_s", metrics["time_to_goal_s"][i][ok]),
            ("iterations", metrics["iterations"][i][ok]),
            ("accuracy_mm", metrics["accuracy_m"][i][ok] * 1e3 if accuracy else []),
        ):
            lo_m, hi_m = stats.bootstrap_median(x) if np.asarray(x).size else (None, None)
            row[f"{m}_ci95_lo"], row[f"{m}_ci95_hi"] = lo_m, hi_m
        paper = servo.PAPER[(name, mode)]
        for m in METRICS:
            row[f"paper_{m}"] = paper[m]
            row[f"diff_{m}"] = None if paper[m] is None or row[m] is None else row[m] - paper[m]
        rows.append(row)
    return rows


def mean_abs_relative_difference(rows: list[dict]) -> tuple[float | None, int]:
    """Mean over every number the paper reports of |ours - paper| / |paper|, and how many
    numbers that is (a row's missing value, e.g. no success at all, counts as a difference of 1)."""
    diffs = []
    for r in rows:
        for m in METRICS:
            paper = r[f"paper_{m}"]
            if paper is None:
                continue
            diffs.append(1.0 if r[m] is None else abs(r[m] - paper) / abs(paper))
    return (float(np.mean(diffs)) if diffs else None), len(diffs)


def protocol_repeats(rollouts: int, cases: dict) -> dict:
    """Repeats per experiment for exactly `rollouts` rollouts each (`cases`: name -> rollouts of
    one protocol run); a count that is not a whole number of every protocol is a ConfigError."""
    step = math.lcm(*cases.values())
    if rollouts % step:
        sizes_ = ", ".join(f"{name} {n}" for name, n in cases.items())
        raise ConfigError(
            f"--rollouts {rollouts} is not a whole number of protocol runs ({sizes_} rollouts each): "
            f"use a multiple of {step} ({step}, {2 * step}, ...), or leave it out for the paper's sizes"
        )
    return {name: rollouts // n for name, n in cases.items()}


def run(
    cfg: config_lib.Config,
    seed: int = 0,
    rollouts: int | None = None,
    experiments=servo.PAPER_EXPERIMENTS,
    progress=None,
    per_rollout: list | None = None,
) -> list[dict]:
    """Every experiment in both modes; `rollouts` (per experiment and mode, exactly) sets the repeats.
    `per_rollout`, a list, is extended by every rollout's row (`results.rollout_rows`).

    Every experiment's count and memory are checked before anything runs."""
    with progress_lib.transient(f"table1: building {len(experiments)} experiments' scenarios (seed {seed})"):
        one = {name: servo.build(name, cfg, repeats=1, seed=seed) for name in experiments}
    if rollouts is None:
        repeats = {name: DEFAULT_REPEATS[name] for name in experiments}
    else:
        repeats = protocol_repeats(rollouts, {name: len(e.labels) for name, e in one.items()})
    for name, e in one.items():
        per = sizes.loop_rollout_bytes(e.task, loop.default_params(cfg), e.scenarios)
        n = len(e.labels) * repeats[name] * len(servo.MODES)
        sizes.check(parallel.padded_size(n), per, f"table1 {name}")
    rows = []
    with progress_lib.bar(len(experiments), "table1", "experiments") as bar:
        for k, name in enumerate(experiments):
            exp = one[name] if repeats[name] == 1 else servo.build(name, cfg, repeats=repeats[name], seed=seed)
            if progress:
                progress(f"[{k + 1}/{len(experiments)}] {name}: {len(exp.labels)} rollouts x {len(servo.MODES)} modes")
            metrics = servo.run(exp)
            rows += rows_for(name, metrics, criterion=exp.task.criterion)
            if per_rollout is not None:
                per_rollout += results.rollout_rows(name, metrics, servo.MODES, exp.labels, seed, exp.task.criterion)
            bar.update(1)
    return rows


def _fmt(v, digits=2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _rounded_value(key: str, v):
    if not isinstance(v, float) or not math.isfinite(v):
        return v
    if key.endswith("_mm"):
        return round(v, 2)  # a hundredth of a millimetre
    if key.endswith("_s"):
        return round(v, 3)  # a millisecond (the tick is 10 ms)
    return round(v, 4)  # rates, interval bounds, iterations' medians


def rounded(rows: list[dict]) -> list[dict]:
    """The rows with each float rounded to what it resolves (as table1.csv and summary.json hold them)."""
    return [
        {k: _rounded_value(k.removesuffix("_ci95_lo").removesuffix("_ci95_hi"), v) for k, v in r.items()} for r in rows
    ]


def write(rows: list[dict], out: Path) -> None:
    """table1.csv (rounded: `rounded`) and table1.md in `out`."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FIELDS)
    w.writeheader()
    for r in rounded(rows):
        w.writerow({k: ("" if r[k] is None else r[k]) for k in FIELDS})
    atomic_write_text(out / "table1.csv", buf.getvalue())
    atomic_write_text(out / "table1.md", markdown(rows))


def markdown(rows: list[dict]) -> str:
    """The rows as a markdown table beside the paper's numbers (table1.md)."""
    lines = [
        "| scenario | mode | n | success (ours / paper) | time to goal s (ours / paper) | iterations (ours / paper) "
        "| accuracy mm (ours / paper) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['mode']} | {r['rollouts']} "
            f"| {_fmt(r['success_rate'])} [{r['success_ci95_lo']:.2f}, {r['success_ci95_hi']:.2f}] "
            f"/ {_fmt(r['paper_success_rate'])} "
            f"| {_fmt(r['time_to_goal_s'], 1)} / {_fmt(r['paper_time_to_goal_s'], 1)} "
            f"| {_fmt(r['iterations'], 0)} / {_fmt(r['paper_iterations'], 0)} "
            f"| {_fmt(r['accuracy_mm'], 1)} / {_fmt(r['paper_accuracy_mm'], 1)} |"
        )
    return "\n".join(lines) + "\n"


# The band: each number's range over the family, beside the seed-to-seed interval.
BAND_FIELDS = ["scenario", "mode", "metric", "band_lo", "band_hi", "default", "ci95_lo", "ci95_hi", "paper"] + [
    "member_values"
]


def load_family(path) -> list[dict]:
    """The members of a family file (`hvs calibrate`'s family.json): each with latency_s and its
    fitted config values; a missing, unreadable or empty family is a ConfigError (one line)."""
    import json

    path = config_lib.resolve(path, "family")
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--band: {config_lib.not_found(path, 'family')}") from None
    except (OSError, ValueError) as e:
        raise ConfigError(f"--band: cannot read the family file {path}: {e}") from None
    members = data.get("members") if isinstance(data, dict) else None
    if not members:
        raise ConfigError(f"--band: {path} has no family members (expected 'members': [...] from hvs calibrate)")
    for i, m in enumerate(members):
        if not isinstance(m, dict) or "latency_s" not in m or not isinstance(m.get("fitted"), dict):
            raise ConfigError(f"--band: member {i} of {path} lacks latency_s or fitted")
    return members


def member_config(cfg: config_lib.Config, member: dict) -> config_lib.Config:
    """cfg with one family member's latency and fitted values."""
    return config_lib.replace(cfg, {"kinect.latency_s": float(member["latency_s"]), **member["fitted"]})


def default_index(members: list[dict]) -> int:
    """The family's default member (flagged `default`; else the first)."""
    return next((i for i, m in enumerate(members) if m.get("default")), 0)


def band_rows(per_member: list[list[dict]], default: int = 0) -> list[dict]:
    """Per (scenario, mode, metric): the range over the members' rows (None values left out;
    None if no member has one), the default member's value and its seed-to-seed 95% interval,
    the paper's number and every member's value in order."""
    out = []
    for j, r0 in enumerate(per_member[default]):
        for m in METRICS:
            vals = [rows[j][m] for rows in per_member]
            known = [v for v in vals if v is not None]
            ci = "success_ci95" if m == "success_rate" else f"{m}_ci95"
            lo_key, hi_key = f"{ci}_lo", f"{ci}_hi"
            out.append(
                {
                    "scenario": r0["scenario"],
                    "mode": r0["mode"],
                    "metric": m,
                    "band_lo": min(known) if known else None,
                    "band_hi": max(known) if known else None,
                    "default": r0[m],
                    "ci95_lo": r0.get(lo_key),
                    "ci95_hi": r0.get(hi_key),
                    "paper": r0[f"paper_{m}"],
                    "member_values": vals,
                }
            )
    return out


def band(cfg: config_lib.Config, members: list[dict], seed: int = 0, rollouts=None, progress=None, run_fn=None):
    """Table 1 for each family member (`run`, or run_fn for tests): (per-member rows, band rows)."""
    run_fn = run_fn or run
    per_member = []
    for i, m in enumerate(members):
        if progress:
            progress(f"family member {i + 1}/{len(members)}: kinect.latency_s = {m['latency_s']}")
        per_member.append(run_fn(member_config(cfg, m), seed=seed, rollouts=rollouts, progress=progress))
    return per_member, band_rows(per_member, default_index(members))


def write_band(brows: list[dict], members: list[dict], out: Path) -> None:
    """table1_band.csv and table1_band.md in `out`."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=BAND_FIELDS)
    w.writeheader()
    for r in brows:
        row = {k: ("" if r[k] is None else r[k]) for k in BAND_FIELDS}
        row["member_values"] = ";".join("" if v is None else f"{v:.6g}" for v in r["member_values"])
        w.writerow(row)
    atomic_write_text(out / "table1_band.csv", buf.getvalue())
    lat = ", ".join(f"{m['latency_s']:g}" for m in members)
    lines = [
        f"Band over {len(members)} family members (kinect.latency_s = {lat} s); default member's value "
        "[seed-to-seed 95% interval].",
        "",
        "| scenario | mode | metric | family band | default [95% CI] | paper |",
        "|---|---|---|---|---|---|",
    ]
    for r in brows:
        digits = 2 if r["metric"] == "success_rate" else 1
        band_txt = "-" if r["band_lo"] is None else f"{_fmt(r['band_lo'], digits)} - {_fmt(r['band_hi'], digits)}"
        ci = "" if r["ci95_lo"] is None else f" [{_fmt(r['ci95_lo'], digits)}, {_fmt(r['ci95_hi'], digits)}]"
        lines.append(
            f"| {r['scenario']} | {r['mode']} | {r['metric']} | {band_txt} | {_fmt(r['default'], digits)}{ci} "
            f"| {_fmt(r['paper'], digits)} |"
        )
    atomic_write_text(out / "table1_band.md", "\n".join(lines) + "\n")
