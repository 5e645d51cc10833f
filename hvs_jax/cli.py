"""The `hvs` command line. Bad input: one line on stderr and exit status 2, no traceback."""

from __future__ import annotations

import argparse
import io
import json
import os
import sqlite3
import sys
import tempfile
from pathlib import Path

import numpy as np

import hvs_jax  # noqa: F401  (sets XLA flags before jax starts)
from hvs_jax._files import atomic_write_text
from hvs_jax.config import ConfigError
from hvs_jax.stats import Undefined

EXIT_USAGE = 2


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not usage + error
        raise UsageError(f"{self.prog}: {message}")


EXIT_UNDEFINED = 1  # the result does not exist (e.g. a median of no detection)
_CREATED: list[Path] = []  # folders this process created for --out (removed again if left empty on an error)
_MARKED: list[Path] = []  # folders this process put its marker into (the marker removed again on an error)


def out_dir(value: str, command: str, what: str | None = None) -> Path:
    """The output folder of `hvs command`, called once every other argument is valid: created if
    missing, checked writable by a probe file and claimed (`_files.claim`: a folder of another
    command, or one holding files this command does not write, is refused); an empty path or an
    existing file is an error. `what` names it in messages (default: --out VALUE)."""
    from hvs_jax import _files

    what = what or f"--out {value}"
    path = make_dir(value, what)
    if _files.claim(path, command, what):
        _MARKED.append(path)
    return path


def make_dir(value: str, what: str) -> Path:
    """A folder to write into: created if missing (each created folder noted in _CREATED), then
    probed writable; an empty path, an existing file or a path the system refuses is a UsageError."""
    if not value.strip():
        raise UsageError("--out: an empty path (name a folder)")
    path = Path(value)
    try:
        if path.exists() and not path.is_dir():
            raise UsageError(f"{what}: exists and is not a folder")
        missing = [p for p in (path, *path.parents) if not p.exists()]
        _CREATED.extend(reversed(missing))  # before mkdir: a failure halfway removes what it made
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{what}: cannot create folder ({e.strerror})") from None
    probe(path, what)
    return path


def probe(folder: Path, what: str) -> None:
    """UsageError unless a file can be created (and removed) in `folder`."""
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".hvs-probe-")
        os.close(fd)
        os.unlink(name)
    except OSError as e:
        raise UsageError(f"{what}: not writable ({e.strerror})") from None


def _remove_created() -> None:
    """On an error: remove the markers this process wrote into folders that hold nothing else,
    and the --out folders it created, if they are then empty."""
    from hvs_jax._files import MARKER

    for path in _MARKED:
        try:
            if [p.name for p in path.iterdir()] == [MARKER]:
                (path / MARKER).unlink()
        except OSError:
            pass
    _MARKED.clear()
    for path in reversed(_CREATED):
        try:
            path.rmdir()
        except OSError:
            pass
    _CREATED.clear()


def positive_int(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {n}")
    return n


def seed_int(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {value!r}") from None
    if not 0 <= n < 2**32:
        raise argparse.ArgumentTypeError(f"seed must be in [0, 2^32), got {n}")
    return n


def latency_list(value: str) -> tuple[float, ...]:
    """Comma-separated latencies [s], each in [0, 2] (kinect.latency_s's bounds), at least one."""
    try:
        xs = tuple(float(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated seconds, got {value!r}") from None
    if not xs or any(not 0.0 <= x <= 2.0 for x in xs):
        raise argparse.ArgumentTypeError(f"expected one or more latencies in [0, 2] s, got {value!r}")
    return xs


def cmd_info(args) -> int:
    import jax

    from hvs_jax import _env, _lock, bench, workcell

    wc = workcell.load(_config(args))
    lock = _lock.lock_status()
    info = {
        "workcell": wc.summary(),
        "versions": bench.versions(),
        "mujoco_mjx_pair": "supported",
        "lock": lock,
        "xla_flags_status": dict(_env.FLAG_STATUS),
        "environment_set": dict(_env.ENV_STATUS),
        "machine": bench.machine(),
        "compilation_cache": jax.config.jax_compilation_cache_dir,
    }
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    w, m = info["workcell"], info["machine"]
    print(f"hvs_jax {hvs_jax.__version__}: hybrid multi-camera visual servoing (IROS 2018)")
    print(
        f"workcell  inverted UR10 at {w['mount_height_m']} m, tool '{w['tool']}', "
        f"nq={w['nq']} nbody={w['nbody']} ngeom={w['ngeom']} nmocap={w['nmocap']}"
    )
    print(f"          cameras {', '.join(w['cameras'])}")
    print(f"          physics dt {w['timestep_s'] * 1e3:g} ms, {w['integrator']}")
    print("versions  " + ", ".join(f"{k} {v}" for k, v in info["versions"].items() if v))
    v = info["versions"]
    print(f"          mujoco {v['mujoco']} + mujoco-mjx {v['mujoco-mjx']}: a supported pair")
    print(f"lock      {_lock.describe_lock_status(lock)}")
    print(f"jax       backend {m['jax_backend']}, devices {', '.join(m['jax_devices'])}")
    print(f"XLA_FLAGS {m['xla_flags']}")
    for flag, fate in info["xla_flags_status"].items():
        print(f"          {flag}: {fate}")
    for var, why in info["environment_set"].items():
        print(f"env       {var}={why}")
    print(f"cache     {info['compilation_cache']}")
    return 0


def cmd_keys(args) -> int:
    from hvs_jax import config as config_lib

    rows = config_lib.key_rows(args.pattern)
    if not rows:
        raise UsageError(f"no config key matches {args.pattern!r} (hvs keys lists them all)")
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    width = max(len(r["key"]) for r in rows)
    for r in rows:
        default = json.dumps(r["default"])
        default = default if len(default) <= 24 else default[:21] + "..."
        print(f"{r['key']:<{width}}  {default:<24}  {r['unit']:<8}  {r['range']:<16}  {r['role']:<8}  {r['source']}")
    return 0


def cmd_bench(args) -> int:
    from hvs_jax import bench

    out = out_dir(args.out, "bench")
    s = bench.run(
        out,
        seed=args.seed,
        batch=args.batch,
        steps=args.steps,
        progress=_status,
        loop_batch=args.loop_batch or args.batch,
        compare_old=not args.no_old,
    )
    for key in (
        "mjx_vs_native_physics",
        "kinematics_vs_pytorch_kinematics",
        "sensing_vs_physics_tick",
        "loop_robot_s_per_wall_s",
        "loop_vs_physics_only",
        "loop_vs_native_rollout",
        "loop_vs_old_step",
        "loop_384_kinect_rays_vs_default",
        "loop_rest_of_tick_share",
        "ik_vs_pytorch_kinematics",
        "compile_cold_s",
        "compile_warm_s",
    ):
        v = s.get(key)
        print(f"{key:36s} {v:.3f}" if v is not None else f"{key:36s} n/a")
    for note in s.get("notes", []):
        print(f"note: {note}")
    print(f"wrote {out / 'summary.json'}")
    return 0


def _config(args):
    """The config a command was given: its file (or the defaults) with each --set applied, checked alike."""
    from hvs_jax import config as config_lib

    return config_lib.with_sets(config_lib.load(args.config), args.set)


def _load_workcell(args):
    from hvs_jax import workcell

    return workcell.load(_config(args))


def _status(msg: str) -> None:
    """A phase line (`hvs_jax.progress`): stderr, so stdout keeps only the results."""
    from hvs_jax import progress

    progress.phase(msg)


def _config_experiment(cfg, seed: int):
    """The experiment a config's [experiment] section names, at its repeats, built for `seed`."""
    from hvs_jax.experiments import servo

    return servo.from_config(cfg, seed)


def _write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def _write_summary(path: Path, obj) -> None:
    """summary.json, with the code identity of `_files.code_identity`."""
    from hvs_jax._files import write_summary

    write_summary(path, obj)


def cmd_tracking(args) -> int:
    import csv

    import jax

    from hvs_jax import config as config_lib
    from hvs_jax import progress, sizes
    from hvs_jax.experiments import tracking

    wc = _load_workcell(args)
    ts = tracking._programs(wc, args.rollouts)[0]  # the setup tracking.run uses (cached)
    sizes.check(args.rollouts, tracking.rollout_bytes(ts), "tracking")  # refused before its header line
    out = out_dir(args.out, "tracking")
    with progress.working(
        f"Sec. 3.1 tracking: {args.rollouts} rollouts, seed {args.seed} (compiles first, cached after the first run)"
    ):
        r = tracking.run(wc, jax.random.PRNGKey(args.seed), n_rollouts=args.rollouts)
    tracking.require_detections("hvs tracking", r["etoh_ok"], "Kinects (EtoH)")
    tracking.require_detections("hvs tracking", r["einh_ok"], "stereo (EinH)")
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["sensor", "rollout", "sample", "error_mm", "detected"])
    for sensor in ("etoh", "einh"):
        err, ok = r[f"{sensor}_err_m"], r[f"{sensor}_ok"]
        for (i, j), e in np.ndenumerate(err):
            w.writerow([sensor, i, j, f"{e * 1e3:.4f}" if ok[i, j] else "", int(ok[i, j])])
    atomic_write_text(out / "tracking_errors.csv", buf.getvalue())

    def rel(ours, paper):
        return None if ours is None else (ours - paper) / paper

    summary = {
        "experiment": "tracking (paper Sec. 3.1)",
        "etoh_median_mm": r["etoh_median_mm"],
        "einh_median_mm": r["einh_median_mm"],
        "paper_etoh_median_mm": tracking.PAPER_ETOH_MEDIAN_MM,
        "paper_einh_median_mm": tracking.PAPER_EINH_MEDIAN_MM,
        "etoh_relative_diff": rel(r["etoh_median_mm"], tracking.PAPER_ETOH_MEDIAN_MM),
        "einh_relative_diff": rel(r["einh_median_mm"], tracking.PAPER_EINH_MEDIAN_MM),
        "einh_static_median_mm": r["einh_static_median_mm"],
        "paper_einh_static_mm": tracking.PAPER_EINH_STATIC_MM,
        "registration_mean_mm": r["registration_mean_mm"],
        "registration_corner_mm": r["registration_corner_mm"],
        "registration_corner_p95_mm": r["registration_corner_p95_mm"],
        "registration_absolute_mean_mm": r["registration_absolute_mean_mm"],
        "paper_registration_mean_mm": tracking.PAPER_REGISTRATION_MEAN_MM,
        "paper_registration_corner_max_mm": tracking.PAPER_REGISTRATION_CORNER_MAX_MM,
        "etoh_detection_rate": float(r["etoh_ok"].mean()),
        "einh_detection_rate": float(r["einh_ok"].mean()),
        "etoh_samples": int(r["etoh_ok"].size),
        "einh_samples": int(r["einh_ok"].size),
        "rollouts": args.rollouts,
        "seed": args.seed,
        "config": config_lib.to_dict(wc.config),
    }
    _write_summary(out / "summary.json", summary)
    for s in ("etoh", "einh"):
        print(f"{s}_median_mm {summary[f'{s}_median_mm']:.1f}   paper {summary[f'paper_{s}_median_mm']:.0f}")
    print(f"einh_static_median_mm {summary['einh_static_median_mm']:.1f}   paper ~{tracking.PAPER_EINH_STATIC_MM:.0f}")
    print(
        f"registration_mean_mm {summary['registration_mean_mm']:.1f}   paper ~{tracking.PAPER_REGISTRATION_MEAN_MM:.0f}"
    )
    print(
        f"registration_corner_mm {summary['registration_corner_mm']:.1f} (95th percentile "
        f"{summary['registration_corner_p95_mm']:.1f})   paper up to {tracking.PAPER_REGISTRATION_CORNER_MAX_MM:.0f}"
    )
    print(f"wrote {out / 'summary.json'} and {out / 'tracking_errors.csv'}")
    return 0


def cmd_calibrate(args) -> int:
    import jax

    from hvs_jax import config as config_lib
    from hvs_jax import progress as progress_lib
    from hvs_jax.experiments import calibrate

    wc = _load_workcell(args)
    out = out_dir(args.out, "calibrate")

    def progress(name, h):
        if h["step"] % 10 == 0 or h["step"] == args.steps - 1:
            fmt = lambda x, f: " / ".join(format(v, f) for v in (x if isinstance(x, list) else [x]))  # noqa: E731
            _status(
                f"{name} step {h['step']:3d}  scale {fmt(h['scale'], '.3f')}  statistic {fmt(h['stat_mm'], '.1f')} mm"
            )

    with progress_lib.working(
        f"calibrating: {args.rollouts} rollouts, {args.steps} Adam steps per fit, latencies {list(args.latencies)} s "
        "(each fit's first step compiles, cached after the first run)"
    ):
        family = calibrate.fit_family(
            wc.config,
            jax.random.PRNGKey(args.seed),
            latencies_s=args.latencies,
            n_rollouts=args.rollouts,
            steps=args.steps,
            progress=progress,
        )
    res = family["base"]
    res["seed"] = args.seed
    res["config"] = config_lib.to_dict(wc.config)
    _write_summary(out / "summary.json", res)
    lines = [
        f"{k.split('.')[1]} = {v}  # {k.split('.')[0]}; fitted by `hvs calibrate --seed {args.seed}`"
        for k, v in res["fitted"].items()
    ]
    atomic_write_text(out / "fitted.toml", "\n".join(lines) + "\n")
    family.pop("base")
    family["seed"] = args.seed
    _write_json(out / "family.json", family)
    atomic_write_text(out / "family.csv", calibrate.family_csv(family))
    for k, v in res["fitted"].items():
        print(f"{k} = {v}")
    for m in family["members"]:
        print(
            f"latency {m['latency_s']:.2f} s: temporal_noise_m = {m['fitted']['kinect.temporal_noise_m']}  "
            f"EtoH median {m['etoh_median_mm']:.1f} mm  registration mean {m['registration_mean_mm']:.1f} mm  "
            f"corners {m['registration_corner_mm']:.1f} mm" + ("  (default)" if m["default"] else "")
        )
    print(f"wrote {out / 'summary.json'}, fitted.toml, family.json and family.csv")
    return 0


def cmd_table1(args) -> int:
    import time

    from hvs_jax import results
    from hvs_jax.experiments import table1

    cfg = _config(args)
    members = table1.load_family(args.band) if args.band else None
    out = out_dir(args.out, "table1")
    t0 = time.perf_counter()
    if members is not None:
        return _table1_band(args, cfg, members, out, t0)
    per_rollout = []
    rows = table1.run(
        cfg,
        seed=args.seed,
        rollouts=args.rollouts,
        progress=lambda m: _status(f"{m}  ({time.perf_counter() - t0:.0f} s)"),
        per_rollout=per_rollout,
    )
    table1.write(rows, out)
    results.write(per_rollout, out)
    mard, n_numbers = table1.mean_abs_relative_difference(rows)
    _table1_summary(
        args,
        cfg,
        out,
        t0,
        experiment="table1 (paper Table 1, Sec. 3.4-3.5)",
        rows=table1.rounded(rows),
        mean_abs_relative_difference=mard,
        paper_numbers=n_numbers,
    )
    print((out / "table1.md").read_text(), end="")
    print(f"mean |relative difference| over the paper's {n_numbers} numbers: {mard:.3f}")
    print(f"wrote {out / 'summary.json'}, table1.csv, table1.md, results.csv (per rollout), results.parquet")
    return 0


def _table1_summary(args, cfg, out: Path, t0: float, **fields) -> None:
    """summary.json of `hvs table1` (with or without --band): `fields`, then the run's seed,
    rollouts, wall time and config."""
    import time

    from hvs_jax import config as config_lib

    _write_summary(
        out / "summary.json",
        {
            **fields,
            "seed": args.seed,
            "rollouts": args.rollouts,
            "wall_s": time.perf_counter() - t0,
            "config": config_lib.to_dict(cfg),
        },
    )


def _table1_band(args, cfg, members, out, t0) -> int:
    """`hvs table1 --band FAMILY.json`: Table 1 for each family member, each number's range."""
    import time

    from hvs_jax.experiments import table1

    per_member, brows = table1.band(
        cfg,
        members,
        seed=args.seed,
        rollouts=args.rollouts,
        progress=lambda m: _status(f"{m}  ({time.perf_counter() - t0:.0f} s)"),
    )
    table1.write(per_member[table1.default_index(members)], out)
    table1.write_band(brows, members, out)
    _table1_summary(
        args,
        cfg,
        out,
        t0,
        experiment="table1 band (paper Table 1 over the identified Kinect family)",
        band_file=str(args.band),
        members=members,
        member_rows=per_member,
        band=brows,
    )
    print((out / "table1_band.md").read_text(), end="")
    print(f"wrote {out / 'summary.json'}, table1_band.csv, table1_band.md, table1.csv, table1.md (default member)")
    return 0


def cmd_run(args) -> int:
    from hvs_jax import config as config_lib
    from hvs_jax import loop, parallel, progress, results, sizes
    from hvs_jax.experiments import servo, table1

    cfg = _config(args)
    out = out_dir(args.out, "run")
    with progress.transient(f"hvs run: building {cfg.experiment.name}'s scenarios (seed {args.seed})"):
        exp = _config_experiment(cfg, args.seed)
    modes = servo.MODES if args.mode == "both" else (args.mode,)
    per = sizes.loop_rollout_bytes(exp.task, loop.default_params(cfg), exp.scenarios)
    sizes.check(parallel.padded_size(len(exp.labels) * len(modes)), per, f"hvs run {exp.name}")
    _status(f"{exp.name}: {len(exp.labels)} rollouts x {len(modes)} modes")
    metrics = servo.run(exp, modes=modes)
    rows = table1.rows_for(exp.name, metrics, modes, criterion=exp.task.criterion)
    results.write(results.rollout_rows(exp.name, metrics, modes, exp.labels, args.seed, exp.task.criterion), out)
    table = table1.markdown(rows)
    atomic_write_text(out / "summary.md", table)
    _write_summary(
        out / "summary.json",
        {"experiment": exp.name, "rows": table1.rounded(rows), "seed": args.seed, "config": config_lib.to_dict(cfg)},
    )
    print(table, end="")
    print(f"wrote {out / 'summary.json'}, summary.md, results.csv (per rollout), results.parquet")
    return 0


def cmd_record(args) -> int:
    from hvs_jax import _files, progress, record

    cfg = _config(args)
    out = Path(args.out)
    if out.suffix != ".rrd" or out.is_dir():
        raise UsageError(f"--out {args.out}: expected a .rrd file")
    if out.exists() and not os.access(out, os.W_OK):
        raise UsageError(f"--out {args.out}: not writable")
    blocked = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if blocked is not None:
        raise UsageError(f"--out {args.out}: cannot create its folder ({blocked} is a file)")
    make_dir(str(out.parent), f"--out {args.out}")  # fail now, not after the rollout: created and probed
    owner = _files.owner(out.parent)
    if owner is not None:
        raise UsageError(f"--out {args.out}: {out.parent} is the output folder of hvs {owner['command']}: name another")
    spawn = args.spawn and record.display_available()
    if args.spawn and not spawn:
        _status(f"hvs record: no display (DISPLAY and WAYLAND_DISPLAY unset): saving only; view it with `rerun {out}`")
    with progress.transient(f"hvs record: building {cfg.experiment.name}'s scenarios (seed {args.seed})"):
        exp = _config_experiment(cfg, args.seed)
    if not 0 <= args.rollout < len(exp.labels):
        raise UsageError(f"--rollout {args.rollout}: {exp.name} has rollouts 0..{len(exp.labels) - 1}")
    with progress.working(
        f"{exp.name} rollout {args.rollout} ({exp.labels[args.rollout]}), {args.mode}: compiling and running, "
        "then logging each tick"
    ):
        m = record.record(exp, args.rollout, args.mode, out, seed=args.seed, spawn=spawn)
    print(
        f"success {bool(m['success'])}  time_to_goal_s {float(m['time_to_goal_s']):.1f}  "
        f"final_distance_m {float(m['final_distance_m']):.3f}  einh_ticks {int(m['einh_ticks'])}"
    )
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0


def cmd_sweep(args) -> int:
    from hvs_jax import sweep
    from hvs_jax._files import MARKER

    executor = _sweep_executor(args)
    spec = sweep.load_spec(args.sweep, sets=args.set)
    out = out_dir(args.out, "sweep")
    try:  # exports without a store are not a sweep's: refused, the folder left as it was
        sweep.refuse_exports_without_store(out, args.fresh)
    except sweep.StoreError:
        if out in _MARKED:  # the marker out_dir just wrote
            (out / MARKER).unlink(missing_ok=True)
            _MARKED.remove(out)
        raise
    summary = sweep.run(spec, out, fresh=args.fresh, executor=executor)  # its bar: hvs_jax.progress
    for name, e in summary["experiments"].items():
        b = e["best"]
        if b:
            print(f"{name}: best {e['metric']} {b[e['metric']]:.3f} {b['ci95']} at {b['params']}")
        else:  # e.g. an accuracy of no successful rollout: no number to print
            print(f"{name}: no setting has a {e['metric']} (no successful rollout, or none run yet)")
    print(f"wrote {out / 'summary.json'} and {out / 'results.csv'}")
    return 0


def _sweep_executor(args):
    """`hvs sweep`'s executor: None (local, no Dask import) or a DaskExecutor; UsageError on a bad mix."""
    dask_opts = [o for o, v in (("--scheduler", args.scheduler), ("--workers", args.workers)) if v is not None]
    if args.executor == "local":
        if dask_opts:
            raise UsageError(f"hvs sweep: {dask_opts[0]} needs --executor dask")
        return None
    if len(dask_opts) != 1:
        raise UsageError(
            "hvs sweep: --executor dask needs one of --scheduler ADDRESS (a running Dask scheduler) "
            "and --workers N (a local cluster of N processes)"
        )
    from hvs_jax import dask_executor

    return dask_executor.DaskExecutor(scheduler=args.scheduler, workers=args.workers)


def cmd_tune(args) -> int:
    from hvs_jax import progress, tune

    with progress.transient(f"hvs tune: reading {args.tune} and checking its experiment"):
        spec = tune.load_spec(args.tune, sets=args.set, estimator=args.estimator)
    out = out_dir(args.out, "tune")
    s = tune.run(spec, out, progress=_status)
    check = s["gradient_check"]
    if check is not None:
        print(f"gradient check {'passed' if check['passed'] else 'FAILED'} (rtol {check['rtol']})")
    print(
        f"tuned ({s['estimator']}, {s['rollouts']['tuning']} rollouts): "
        + ", ".join(f"{k}={v:.4g}" for k, v in s["tuned"].items())
    )
    for r in s["held_out"]:
        print(
            f"  held-out {r['setting']:<9} success {r['success_rate']:.3f} [{r['ci95_lo']:.2f}, {r['ci95_hi']:.2f}]"
            f" over {r['rollouts']} rollouts  ({', '.join(f'{k}={v:.4g}' for k, v in r['params'].items())})"
        )
    print(f"wrote {out / 'summary.json'} and {out / 'history.csv'}")
    return 0


SET_HELP = "override one config key, e.g. --set goal.alpha=0.7 (repeatable; checked as the file is)"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hvs", description="Hybrid multi-camera visual servoing, simulated in batch (JAX + MJX).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    info = sub.add_parser("info", help="workcell summary, package versions, JAX devices, XLA flags")
    info.add_argument("--config", help="TOML config (default: the built-in defaults)")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(fn=cmd_info)

    k = sub.add_parser("keys", help="every config key: default, unit, range, role and source")
    k.add_argument("pattern", nargs="?", help="a prefix or substring (goal.) or a glob (*_m); default: all")
    k.add_argument("--json", action="store_true", help="print JSON")
    k.set_defaults(fn=cmd_keys)

    b = sub.add_parser("bench", help="throughput and compile-time ratios -> DIR/summary.json")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--seed", type=seed_int, default=0)
    b.add_argument("--batch", type=positive_int, default=1024, help="physics rollouts (default 1024)")
    b.add_argument("--steps", type=positive_int, default=200, help="physics steps per rollout (default 200)")
    b.add_argument("--loop-batch", type=positive_int, default=None, help="loop rollouts (default: --batch)")
    b.add_argument("--no-old", action="store_true", help="skip the loop at the pre-issue-14 physics setting")
    b.set_defaults(fn=cmd_bench)

    t = sub.add_parser("tracking", help="paper Sec. 3.1 tracking accuracy (EtoH and EinH medians)")
    t.add_argument("--out", required=True, help="output folder")
    t.add_argument("--config", help="TOML config (default: the built-in defaults)")
    t.add_argument("--seed", type=seed_int, default=0)
    t.add_argument("--rollouts", type=positive_int, default=256, help="rollouts, each with its own calibration errors")
    t.set_defaults(fn=cmd_tracking)

    c = sub.add_parser("calibrate", help="fit the sensor error sizes to paper Sec. 3.1 by gradient (optax)")
    c.add_argument("--out", required=True, help="output folder")
    c.add_argument("--config", help="TOML config to start from")
    c.add_argument("--seed", type=seed_int, default=2018, help="seed of the fitting draws (hold out others)")
    c.add_argument("--rollouts", type=positive_int, default=256)
    c.add_argument("--steps", type=positive_int, default=60, help="optax steps per sensor")
    c.add_argument(
        "--latencies",
        type=latency_list,
        default=(0.1, 0.2, 0.3),
        help="Kinect latencies [s] of the family, comma-separated (default 0.1,0.2,0.3: the stated range)",
    )
    c.set_defaults(fn=cmd_calibrate)

    t1 = sub.add_parser("table1", help="paper Table 1 and Sec. 3.4-3.5, Hybrid and Kinect-only, beside the paper")
    t1.add_argument("--out", required=True, help="output folder")
    t1.add_argument("--config", help="TOML config (default: the built-in defaults)")
    t1.add_argument("--seed", type=seed_int, default=0)
    t1.add_argument(
        "--rollouts",
        type=positive_int,
        default=None,
        help="rollouts per experiment and mode (default: the paper's protocol sizes)",
    )
    t1.add_argument(
        "--band",
        help="family file (hvs calibrate's family.json, e.g. configs/kinect_family.json): Table 1 per member, "
        "each number's range over the family",
    )
    t1.set_defaults(fn=cmd_table1)

    r = sub.add_parser("run", help="one experiment from a config (its [experiment] section)")
    r.add_argument("config", help="TOML config, e.g. configs/ball.toml")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--seed", type=seed_int, default=0)
    r.add_argument("--mode", choices=("both", "hybrid", "kinect_only"), default="both")
    r.set_defaults(fn=cmd_run)

    rec = sub.add_parser("record", help="one rollout of an experiment as a rerun recording (.rrd)")
    rec.add_argument("config", help="TOML config, e.g. configs/ball.toml")
    rec.add_argument("--out", required=True, help="output .rrd file (open it with `rerun FILE`)")
    rec.add_argument("--rollout", type=int, default=0, help="rollout index, as in `hvs run`'s summary (default 0)")
    rec.add_argument("--mode", choices=("hybrid", "kinect_only"), default="hybrid")
    rec.add_argument("--seed", type=seed_int, default=0)
    rec.add_argument(
        "--spawn",
        action="store_true",
        help="also stream to a rerun viewer (without a display: saves only, with a note)",
    )
    rec.set_defaults(fn=cmd_record)

    sw = sub.add_parser("sweep", help="grid or random sweep of loop parameters; resumable")
    sw.add_argument("sweep", help="sweep TOML, e.g. sweeps/alpha_hysteresis.toml")
    sw.add_argument("--out", required=True, help="output folder, a store (rerun to resume)")
    sw.add_argument(
        "--fresh",
        action="store_true",
        help="discard the sweep store --out holds (another spec's, or other code's) and start over; "
        "never files that are not a sweep's",
    )
    sw.add_argument(
        "--executor",
        choices=("local", "dask"),
        default="local",
        help="local: this process, over its devices (default); dask: chunks computed on Dask workers, "
        "the store written here (docs/distributed.md)",
    )
    sw.add_argument("--scheduler", metavar="ADDRESS", help="with --executor dask: a running scheduler, tcp://HOST:PORT")
    sw.add_argument(
        "--workers", type=positive_int, metavar="N", help="with --executor dask: start a local cluster of N processes"
    )
    sw.set_defaults(fn=cmd_sweep)

    tu = sub.add_parser("tune", help="gradient tuning (optax) through the relaxed loop; held-out check")
    tu.add_argument("tune", help="tune TOML, e.g. sweeps/tune_alpha_hysteresis.toml")
    tu.add_argument("--out", required=True, help="output folder")
    tu.add_argument(
        "--estimator",
        choices=("pathwise", "smoothed", "blend", "optuna"),
        help="gradient estimator, or optuna's TPE on the hard loop (docs/estimators.md); "
        "default: the tune file's tune.estimator, else pathwise",
    )
    tu.set_defaults(fn=cmd_tune)
    for cmd in (info, t, c, t1, r, rec, sw, tu):  # every command that takes a config
        cmd.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help=SET_HELP)
    for cmd in sub.choices.values():
        cmd.add_argument("--quiet", action="store_true", help="no progress lines or bars on stderr")
    return p


def check_packages() -> None:
    """Before any command: the installed mujoco and mujoco-mjx must be a pair this code supports,
    and hvs_jax's environment variables must hold values it can use."""
    from hvs_jax import _env, _lock

    problem = _lock.check_mjx_pair() or next(iter(_env.ENV_PROBLEMS), None)
    if problem:
        raise UsageError(f"hvs: {problem}")


def main(argv=None) -> int:
    _MARKED.clear()  # what an earlier call in this process marked is not this call's to undo
    _CREATED.clear()
    from hvs_jax import _files

    _files.begin(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
        from hvs_jax import progress

        progress.configure(quiet=args.quiet)
        check_packages()
        return args.fn(args)
    except (UsageError, ConfigError) as e:
        _remove_created()
        print(f"hvs: error: {e}" if not str(e).startswith("hvs") else f"{e}", file=sys.stderr)
        return EXIT_USAGE
    except Undefined as e:
        _remove_created()
        print(f"hvs: no result: {e}", file=sys.stderr)
        return EXIT_UNDEFINED
    except OSError as e:  # the system refused a path or a write not checked above: still one line
        _remove_created()
        where = f"{e.filename}: " if e.filename else ""
        print(f"hvs: error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_USAGE
    except sqlite3.Error as e:
        _remove_created()
        print(f"hvs: error: the sweep store: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("hvs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
