"""Per-rollout results, written and read back: `results.csv` (and `results.parquet`) in every
batch command's folder, and `load_results(DIR)`, a pandas DataFrame for any output folder.

One row per rollout, a unit in every column name that has one. A value that is not defined
is blank in the CSV, null in the parquet file and NaN in the DataFrame: the time to goal, the
iterations and the accuracy exist only for a successful action, the release time only for a
released item. Numbers are rounded to what they resolve: times to the millisecond (the tick is
10 ms), distances to the hundredth of a millimetre.

`accuracy_mm` is the tip's distance from the target's aim point at rest: for the bulls-eye the
distance from the disc's centre, the paper's accuracy (Sec. 3.3); for the straw the distance
from the mouth's centre; for the hand the item's distance from the palm's centre. A touch (the
ball, free motion, the moving ball) has none: its aim point is the ball's centre, so a touch
reads ~the ball's 3.6 cm radius; it is left blank, as the release columns are for every
experiment but the hand; `final_distance_mm` and `min_distance_mm`
are the tip's distance from the target's surface (ball) or aim point (the others).
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from hvs_jax._files import MARKER, atomic_path, atomic_write_text
from hvs_jax.config import ConfigError

# column -> (metrics field, scale to the column's unit, decimals; None: an integer or a flag)
METRIC_COLUMNS = {
    "success": ("success", None, None),
    "failed": ("failed", None, None),
    "time_to_goal_s": ("time_to_goal_s", 1.0, 3),
    "iterations": ("iterations", None, None),
    "accuracy_mm": ("accuracy_m", 1e3, 2),
    "final_distance_mm": ("final_distance_m", 1e3, 2),
    "min_distance_mm": ("min_distance_m", 1e3, 2),
    "einh_ticks": ("einh_ticks", None, None),
    "lost_ticks": ("lost_ticks", None, None),
    "ik_failures": ("ik_failures", None, None),
    "released": ("released", None, None),
    "release_s": ("release_s", 1.0, 3),
    "early_release": ("early_release", None, None),
    "within_3cm": ("within_3cm", None, None),
}
SUCCESS_ONLY = ("time_to_goal_s", "iterations", "accuracy_mm")  # metrics.SUCCESS_ONLY_METRICS, by column
HAND_COLUMNS = ("released", "release_s", "early_release", "within_3cm")  # blank for the other experiments
KEY_COLUMNS = ["experiment", "mode", "seed", "case", "label"]
COLUMNS = KEY_COLUMNS + list(METRIC_COLUMNS)


def reports_accuracy(criterion: str) -> bool:
    """Whether a task of this success criterion (metrics.CRITERIA) has an accuracy: not a touch,
    whose aim point is the ball's centre (a touch reads ~the ball's 3.6 cm radius)."""
    return criterion != "touch"


def _value(col: str, x, ok: bool, released: bool, accuracy: bool):
    field, scale, decimals = METRIC_COLUMNS[col]
    if (
        (col in SUCCESS_ONLY and not ok)
        or (col == "release_s" and not released)
        or (col == "accuracy_mm" and not accuracy)
    ):
        return None
    if scale is None:
        return int(x)
    v = float(x) * scale
    return round(v, decimals) if math.isfinite(v) else None


def delivers(experiment: str) -> bool:
    """Whether `experiment` releases an item (the hand's gripper, Sec. 3.5): HAND_COLUMNS apply."""
    from hvs_jax.experiments import registry

    return registry.builder(experiment).tool == "gripper"


def rollout_rows(experiment: str, metrics: dict, modes, labels, seed: int, criterion: str) -> list[dict]:
    """One dict of COLUMNS per rollout of `servo.run`'s metrics ((mode, rollout) numpy arrays) of
    a task of success criterion `criterion` (`Task.criterion`)."""
    accuracy, hand = reports_accuracy(criterion), delivers(experiment)
    rows = []
    for i, mode in enumerate(modes):
        for j, label in enumerate(labels):
            ok = bool(metrics["success"][i, j])
            released = bool(metrics["released"][i, j]) if "released" in metrics else False
            row = {"experiment": experiment, "mode": mode, "seed": seed, "case": j, "label": label}
            for col, (field, _, _) in METRIC_COLUMNS.items():
                defined = field in metrics and (hand or col not in HAND_COLUMNS)
                row[col] = _value(col, metrics[field][i, j], ok, released, accuracy) if defined else None
            rows.append(row)
    return rows


def write(rows: list[dict], out: Path) -> None:
    """results.csv (blank: undefined) and results.parquet (null: undefined) in `out`."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r[k] is None else r[k] for k in COLUMNS})
    atomic_write_text(Path(out) / "results.csv", buf.getvalue())
    _write_parquet(rows, Path(out) / "results.parquet")


def _write_parquet(rows: list[dict], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {c: pa.string() for c in ("experiment", "mode", "label")}
    types.update({c: pa.int64() for c in ("seed", "case")})
    for col, (_, scale, _) in METRIC_COLUMNS.items():
        types[col] = pa.int64() if scale is None else pa.float64()
    table = pa.table({c: pa.array([r[c] for r in rows], type=types[c]) for c in COLUMNS})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


# ------------------------------------------------------------------------- reading back

# command -> the file of its per-row results
TABLES = {
    "run": "results.csv",
    "table1": "results.csv",
    "sweep": "results.csv",
    "tracking": "tracking_errors.csv",
    "tune": "history.csv",
    "calibrate": "family.csv",
}


def load_results(folder: str | Path):
    """The per-row results of any hvs output folder as a pandas DataFrame: one row per rollout
    (run, table1, sweep: with each setting's parameters as columns), per tracking sample
    (tracking), per Adam step or Optuna trial (tune) or per family member (calibrate). Undefined values are
    NaN. `df.attrs` holds the folder's summary.json (provenance included) and its command.

    >>> df = load_results("runs/alpha_hysteresis")
    >>> df.groupby("goal.alpha").success.mean()
    """
    try:
        import pandas as pd
    except ImportError:
        raise ConfigError("load_results needs pandas: pip install 'hvs_jax[analysis]'") from None
    folder = Path(folder)
    marker = folder / MARKER
    if not marker.is_file():
        raise ConfigError(f"{folder} is not an hvs output folder (no {MARKER})")
    command = json.loads(marker.read_text()).get("command")
    if command not in TABLES:
        raise ConfigError(f"{folder} is the folder of hvs {command}, which writes no per-row results")
    path = folder / TABLES[command]
    if not path.is_file():
        raise ConfigError(f"{path} not found: the run did not finish (or wrote no rows)")
    parquet = folder / "results.parquet"
    df = pd.read_parquet(parquet) if parquet.is_file() and TABLES[command] == "results.csv" else pd.read_csv(path)
    summary = folder / "summary.json"
    df.attrs["command"] = command
    df.attrs["summary"] = json.loads(summary.read_text()) if summary.is_file() else None
    for col in df.columns:  # flags as booleans, for df[df.success]
        if col in ("success", "failed", "released", "early_release", "within_3cm", "detected"):
            if df[col].notna().all():
                df[col] = df[col].astype(bool)
    return df
