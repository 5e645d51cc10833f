"""Sweeps: thousands of rollouts over loop parameters x experiments x seeds, chunk by chunk.

A sweep file names the parameters (dotted config keys) and their values (a grid, or ranges
sampled at random), the experiments, modes and seeds. Every rollout becomes one row; rows
are grouped by the settings of static keys (those that change shapes or the compiled
task: rates, tools, timing), and each group is cut into chunks of one compiled shape.
The `--out` folder is a store (SQLite, `sweep.sqlite`): each finished chunk's rows are
written in one transaction, beside the chunk's id, so a sweep killed at any point (even by
SIGKILL, mid-write) keeps whole chunks only and a rerun runs the rest, nothing lost or repeated.
The chunks are computed by an executor: this process (`LocalExecutor`, the default) or the
workers of a Dask cluster (`hvs_jax.dask_executor`, `hvs sweep --executor dask`); either way
this process alone writes the store, each chunk as it arrives, its rows by their plan position.
The store keeps the spec's fingerprint (every setting, the chunking, seeds, modes, the base
config, the package lock, the hash of the package's source): resuming under another spec or
other code is refused, naming what differs (`fresh=True`, `hvs sweep --fresh`, starts over).
One process owns the folder at a time (an exclusive `flock` on the folder itself and on
`sweep.lock`, which names its pid: removing the file lets no second writer in). `results.csv`
and `summary.json` are exported from the store after every run, each written to a temporary
file and renamed. The folder carries `hvs_owner.json` (`_files.claim`: the command, the spec's
hash, the code): a folder of another command, or one holding files a sweep does not write, is
refused, and `--fresh` deletes only a store, never files it does not recognise. A full disk, a
read-only folder or a corrupted store is one line naming what the store kept (`StoreError`).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import fcntl
import hashlib
import io
import json
import math
import os
import shutil
import sqlite3
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import hvs_jax
from hvs_jax import _files, _lock, loop, parallel, sizes, stats
from hvs_jax import config as config_lib
from hvs_jax import progress as progress_lib
from hvs_jax import spec as spec_lib
from hvs_jax._files import atomic_write_text
from hvs_jax.config import ConfigError
from hvs_jax.experiments import servo

METRIC_OF = {
    "ball": "success_rate",
    "bullseye": "accuracy_mm",
    "straw": "success_rate",
    "hand": "success_rate",
    "free": "success_rate",
    "moving": "success_rate",
    "moving_hand": "success_rate",
    "drifting_head": "success_rate",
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
INT_COLUMNS = ("setting", "seed", "case", "success", "failed", "iterations", "einh_ticks", "lost_ticks")
MM_COLUMNS = ("time_to_goal_s", "accuracy_mm", "min_distance_mm")  # stored as written: 3 decimals
STORE, LOCK = "sweep.sqlite", "sweep.lock"
STORE_FORMAT = 2  # 2: the code's source hash in the fingerprint


class StoreError(ConfigError):
    """The --out folder cannot take this sweep (another spec, another owner): one line, exit 2."""


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    experiments: tuple
    modes: tuple
    seeds: tuple
    settings: tuple  # tuple of dicts: dotted key -> value
    chunk: int
    base: config_lib.Config


# Config keys a sweep sets itself, per row, from its own lists: a [grid] or [random] over them
# would be ignored (rows labelled kinect_only holding Hybrid results), so it is refused.
SET_BY_THE_SWEEP = {
    "master.mode": "list the modes in sweep.modes",
    "experiment.name": "list the experiments in sweep.experiments",
    "experiment.repeats": "a sweep runs each protocol case once per seed: list more seeds in sweep.seeds",
}


def _is_static(key: str) -> bool:
    """Keys that change the compiled task (shapes, schedules, the model): a group each (config roles)."""
    return config_lib.role(key) == config_lib.STATIC


def load_spec(path: str | Path, sets=()) -> SweepSpec:
    """Read and check a sweep file, a path or a shipped sweep's name (`config.resolve`; `sets`:
    --set items on its base config); ConfigError names what is wrong."""
    path = config_lib.resolve(path, "sweep")
    t = spec_lib.read(path, "sweep", {"sweep", "grid", "random", "cases"})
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
    for section, table in (("grid", grid), ("random", rnd)):
        for k in table:
            if k in SET_BY_THE_SWEEP:
                raise ConfigError(f"{section}.{k} cannot vary within a sweep: {SET_BY_THE_SWEEP[k]}")
    cases = _cases(t.get("cases", []), grid, rnd)
    if grid:
        settings = spec_lib.grid_settings(grid, spec_lib.MAX_SETTINGS // max(len(cases), 1))
    elif rnd:
        n = spec_lib.integer(s, "samples", 16, 1, spec_lib.MAX_SETTINGS, "sweep")
        rng = np.random.default_rng(spec_lib.integer(s, "sample_seed", 0, 0, spec_lib.SEED_MAX - 1, "sweep"))
        for k, v in rnd.items():
            _check_bounds(base, k, v)
        settings = [{k: float(rng.uniform(*v)) for k, v in rnd.items()} for _ in range(n)]
    else:
        settings = [{}]
    settings = [_normalised(base, st) for st in settings]  # every setting must make a valid config
    for k in grid:  # two spellings of one value (10 and 10.0) are one value: listed twice
        values = [json.dumps(st[k]) for st in settings]
        if len(set(values)) < len(grid[k]):
            twice = next(json.loads(v) for i, v in enumerate(values) if v in values[:i])
            raise ConfigError(f"grid.{k} lists {twice!r} twice (as written or as the key's type reads it)")
    if cases:  # each case crossed with every setting, case-major; a key a case leaves out: the base's value
        checked = [_normalised(base, c) for c in cases]  # each case must make a valid config
        table, case_keys = config_lib.to_dict(base), list(dict.fromkeys(k for c in cases for k in c))
        filled = [_normalised(base, {k: _lookup(table, k) for k in case_keys} | c) for c in checked]
        if len({json.dumps(c, sort_keys=True) for c in filled}) < len(filled):
            raise ConfigError("two [[cases]] make the same setting (as written or as the keys' types read them)")
        settings = [c | st for c in filled for st in settings]
    return SweepSpec(experiments, modes, seeds, tuple(settings), chunk, base)


def _cases(cases, grid: dict, rnd: dict) -> list[dict]:
    """The sweep file's [[cases]]: a list of tables, each dotted key -> one value (a controller, say,
    named by the keys it sets), crossed with the [grid] or [random] settings; ConfigError if malformed."""
    if not isinstance(cases, list) or not all(isinstance(c, dict) for c in cases):
        raise ConfigError("'cases' must be an array of tables ([[cases]])")
    for i, c in enumerate(cases):
        if not c:
            raise ConfigError(f"[[cases]] number {i + 1} sets no key")
        for k, v in c.items():
            if k in SET_BY_THE_SWEEP:
                raise ConfigError(f"cases.{k} cannot vary within a sweep: {SET_BY_THE_SWEEP[k]}")
            if k in grid or k in rnd:
                raise ConfigError(
                    f"cases.{k} is also in the {'grid' if k in grid else 'random'} section: set it in one"
                )
            if isinstance(v, (list, dict)):
                raise ConfigError(f"cases.{k} must be one value (a case is one setting; a list belongs in [grid])")
    return cases


def _normalised(base: config_lib.Config, setting: dict) -> dict:
    """`setting` checked on `base` (ConfigError if invalid), each value as the config holds it
    (a float key's 10 as 10.0, an array as a list): the fingerprint and the chunks' ids see one
    spelling of each value."""
    table = config_lib.to_dict(config_lib.replace(base, setting))
    return {k: _lookup(table, k) for k in setting}


def _lookup(table: dict, key: str):
    """A config table's (`config.to_dict`) value of a dotted key."""
    for part in key.split("."):
        table = table[part]
    return table


def _check_bounds(base: config_lib.Config, key: str, v) -> None:
    """random.KEY = [low, high]: two finite numbers, low <= high, each valid for the key."""
    is_num = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool)
    if not (isinstance(v, list) and len(v) == 2 and all(is_num(x) for x in v)):
        raise ConfigError(f"random.{key} must be [low, high]")
    for x in v:
        config_lib.replace(base, {key: x})  # the key's type and range (and finite): one line naming it
    lo, hi = (float(x) for x in v)
    if not lo <= hi:
        raise ConfigError(f"random.{key} must be [low, high] with low <= high, got {v}")
    if not math.isfinite(hi - lo):
        raise ConfigError(f"random.{key} = {v} spans more than a float holds: narrow it")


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


# ------------------------------------------------------------------------- the store


def fingerprint(spec: SweepSpec) -> dict:
    """Everything a sweep's rows depend on: settings, chunking, seeds, modes, base config, packages,
    and the code (the hash of the package's source files, `_files.code_identity`)."""
    lock = _lock.lock_status()
    return {
        "format": STORE_FORMAT,
        "hvs_jax": hvs_jax.__version__,
        "code": _files.code_identity()["source_sha256"],
        "experiments": list(spec.experiments),
        "modes": list(spec.modes),
        "seeds": list(spec.seeds),
        "chunk": spec.chunk,
        "settings": [dict(st) for st in spec.settings],
        "config": config_lib.to_dict(spec.base),
        "lock": _lock.read_lock() if lock["lock"] else None,
        "installed_not_locked": lock["differ"],
    }


def _short(v) -> str:
    text = json.dumps(v, sort_keys=True)
    return text if len(text) <= 60 else text[:57] + "..."


def first_difference(stored, now, path: str = "") -> str | None:
    """'where: stored X, now Y' for the first place two fingerprints differ; None if equal."""
    if isinstance(stored, dict) and isinstance(now, dict):
        for k in list(stored) + [k for k in now if k not in stored]:
            where = f"{path}.{k}" if path else str(k)
            if k not in now or k not in stored:
                return f"{where}: stored {_short(stored.get(k))}, now {_short(now.get(k))}"
            d = first_difference(stored[k], now[k], where)
            if d:
                return d
        return None
    if isinstance(stored, list) and isinstance(now, list):
        if len(stored) != len(now):
            return f"{path}: stored {_short(stored)} ({len(stored)} entries), now {_short(now)} ({len(now)})"
        for i, (a, b) in enumerate(zip(stored, now)):
            d = first_difference(a, b, f"{path}[{i}]")
            if d:
                return d
        return None
    return None if stored == now else f"{path}: stored {_short(stored)}, now {_short(now)}"


def _owner_pid(out: Path) -> str:
    try:
        return (out / LOCK).read_text(errors="replace").strip() or "unknown"
    except OSError:
        return f"unknown: its {LOCK} was removed"


def _in_use(out: Path) -> StoreError:
    return StoreError(f"{out} is in use by another hvs sweep (pid {_owner_pid(out)}): wait for it or stop it")


@contextlib.contextmanager
def owned(out: Path):
    """Hold `out` for this process: an exclusive flock on the folder itself, so that removing
    sweep.lock lets no second writer in (nor a --fresh delete the running sweep's store), and
    one on out/sweep.lock, which names the pid. The kernel releases both when the process ends,
    however it ends."""
    try:
        dfd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as e:
        raise StoreError(f"{out} cannot be opened ({e.strerror}): {_advice(out, e)}") from None
    try:
        try:
            fcntl.flock(dfd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _in_use(out) from None
        except OSError:  # a file system without flock on folders: sweep.lock alone
            pass
        try:
            fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise StoreError(f"{out / LOCK} cannot be opened ({e.strerror}): {_advice(out, e)}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise _in_use(out) from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            try:
                yield
            finally:
                os.ftruncate(fd, 0)
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
    finally:
        os.close(dfd)


_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE chunks (id TEXT PRIMARY KEY, rollouts INTEGER NOT NULL);
CREATE TABLE rows (
    seq INTEGER PRIMARY KEY, chunk TEXT NOT NULL REFERENCES chunks(id), experiment TEXT NOT NULL,
    setting INTEGER NOT NULL, mode TEXT NOT NULL, seed INTEGER NOT NULL, "case" INTEGER NOT NULL,
    success INTEGER, failed INTEGER, time_to_goal_s REAL, iterations INTEGER, accuracy_mm REAL,
    min_distance_mm REAL, einh_ticks INTEGER, lost_ticks INTEGER,
    UNIQUE (experiment, setting, mode, seed, "case"));
"""


def refuse_exports_without_store(out: Path, fresh: bool) -> None:
    """StoreError if `out` holds a sweep's exports but no store: not recognised as a sweep's, so
    neither resumed nor (fresh) deleted."""
    if (out / STORE).is_file():
        return
    left = [n for n in ("results.csv", "summary.json") if (out / n).exists()]
    if fresh and left:
        raise StoreError(
            f"{out} holds {' and '.join(left)} but no {STORE}: not a sweep store, so --fresh does not delete "
            "them; move them away or use another --out"
        )
    if "results.csv" in left:
        raise StoreError(
            f"{out} holds a results.csv but no {STORE} (an older hvs sweep, or not a sweep): move it away or use "
            "another --out"
        )


def clear(out: Path) -> None:
    """Discard a folder's sweep (store, exports); the caller owns the folder (`_files.claim`).

    Only a store is cleared: exports without a sweep.sqlite beside them are not recognised as
    a sweep's and are refused, never deleted."""
    refuse_exports_without_store(out, fresh=True)
    for name in (STORE, STORE + "-journal", STORE + "-wal", STORE + "-shm", "results.csv", "summary.json"):
        (out / name).unlink(missing_ok=True)


def open_store(out: Path, fp: dict) -> sqlite3.Connection:
    """The folder's store, created with fingerprint `fp`, or opened and checked against it."""
    path = out / STORE
    refuse_exports_without_store(out, fresh=False)
    try:
        con = sqlite3.connect(path, isolation_level=None)
    except sqlite3.Error as e:
        raise StoreError(f"{path} cannot be opened ({e}): {_advice(out, e)}") from None
    try:
        con.execute("PRAGMA synchronous = FULL")
        con.execute("BEGIN IMMEDIATE")
        if con.execute("SELECT count(*) FROM sqlite_master WHERE name = 'meta'").fetchone()[0] == 0:
            for stmt in _SCHEMA.split(";"):
                if stmt.strip():
                    con.execute(stmt)
            con.execute("INSERT INTO meta VALUES ('fingerprint', ?)", (json.dumps(fp, sort_keys=True),))
            con.execute("INSERT INTO meta VALUES ('code', ?)", (json.dumps(_files.code_identity(), sort_keys=True),))
            con.execute("COMMIT")
            return con
        con.execute("COMMIT")
        meta = dict(con.execute("SELECT key, value FROM meta"))
        stored = json.loads(meta["fingerprint"])
        stored_code = json.loads(meta.get("code", "{}"))
        if not isinstance(stored, dict) or not isinstance(stored_code, dict):
            raise ValueError("not a JSON object")
    except (sqlite3.DatabaseError, KeyError, TypeError, ValueError, RecursionError) as e:
        con.close()
        if isinstance(e, sqlite3.OperationalError) and _kind(e) != "corrupt":  # read-only, full, locked
            raise StoreError(f"{path} cannot be used ({e}): {_advice(out, e)}") from None
        raise StoreError(
            f"{path} is not a readable sweep store ({type(e).__name__}: {e}): use --fresh or another --out"
        ) from None
    if stored.get("format") == fp["format"] and stored.get("code") != fp["code"]:
        con.close()
        raise StoreError(
            f"{out} holds a sweep made by other code ({_files.describe_code(stored_code)}; now "
            f"{_files.describe_code(_files.code_identity())}): its rows would mix two models; "
            "rerun with --fresh to start over, or another --out"
        )
    diff = first_difference(stored, json.loads(json.dumps(fp, sort_keys=True)))
    if diff:
        con.close()
        raise StoreError(
            f"{out} holds a sweep of another spec ({diff}): rerun with --fresh to start over, or another --out"
        )
    return con


def _stored_value(col: str, v):
    if v is None:  # a metric that is not defined for this rollout (NULL; blank in results.csv)
        return None
    if col in MM_COLUMNS:
        return float(f"{v:.3f}")
    return int(v)


def write_chunk(con: sqlite3.Connection, cid: str, records: list[tuple]) -> None:
    """One chunk's rows and its id, in one transaction: all of them or none.

    On an error the transaction is rolled back if SQLite has not done so itself (a full disk
    ends it), and the original error is raised, not the rollback's."""
    con.execute("BEGIN IMMEDIATE")
    try:
        con.execute("INSERT INTO chunks VALUES (?, ?)", (cid, len(records)))
        for rec in records:
            con.execute("INSERT INTO rows VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rec)
        con.execute("COMMIT")
    except BaseException:
        if con.in_transaction:
            with contextlib.suppress(sqlite3.Error):
                con.execute("ROLLBACK")
        raise


def _kind(e: BaseException) -> str:
    """What a store's or an export's write failed on: 'full', 'readonly', 'corrupt' or 'other'."""
    name = getattr(e, "sqlite_errorname", "") or ""
    text = str(e).lower()
    if name.startswith(("SQLITE_FULL", "SQLITE_IOERR")) or "disk is full" in text or "disk i/o error" in text:
        return "full"  # SQLite reports a write over `ulimit -f` (EFBIG) as a disk I/O error
    if getattr(e, "errno", None) in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
        return "full"
    if name.startswith(("SQLITE_READONLY", "SQLITE_CANTOPEN", "SQLITE_PERM")) or "readonly" in text:
        return "readonly"
    if getattr(e, "errno", None) in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "readonly"
    if name.startswith(("SQLITE_CORRUPT", "SQLITE_NOTADB")) or "malformed" in text or "not a database" in text:
        return "corrupt"
    return "other"


def _advice(out: Path, e: BaseException) -> str:
    """What to do about a failed write into `out`, naming its disk when that is full."""
    kind = _kind(e)
    if kind == "full":
        try:
            free = f", {shutil.disk_usage(out).free / 1e6:.0f} MB free"
        except OSError:
            free = ""
        mount = out.resolve()
        while not os.path.ismount(mount) and mount != mount.parent:
            mount = mount.parent
        return (
            f"the disk of {out} (mounted at {mount}{free}) refused the write (full, or the file size limit): "
            "free space and rerun"
        )
    if kind == "readonly":
        return f"{out} cannot be written: make it writable and rerun"
    if kind == "corrupt":
        return "use --fresh or another --out"
    return "rerun, or use another --out"


def _kept(con: sqlite3.Connection, work: list) -> str:
    """'the store keeps K of N chunks (R of T rollouts)', read back after a failure."""
    try:
        k, r = con.execute("SELECT count(*), coalesce(sum(rollouts), 0) FROM chunks").fetchone()
    except sqlite3.Error:
        return "the store keeps every chunk committed before it"
    return f"the store keeps {k} of {len(work)} chunks ({r} of {sum(len(j[3]) for j in work)} rollouts), each whole"


def stored_rows(con: sqlite3.Connection) -> list[dict]:
    """Every stored row, in plan order, as a dict of COLUMNS."""
    cur = con.execute(
        'SELECT chunk, experiment, setting, mode, seed, "case", success, failed, time_to_goal_s, iterations, '
        "accuracy_mm, min_distance_mm, einh_ticks, lost_ticks FROM rows ORDER BY seq"
    )
    return [dict(zip(COLUMNS, r)) for r in cur]


def results_csv(spec: SweepSpec, rows: list[dict]) -> str:
    """results.csv's text: COLUMNS, then each setting key's value."""
    keys = sorted({k for st in spec.settings for k in st})
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(COLUMNS + keys)
    for r in rows:
        cells = ["" if r[c] is None else f"{r[c]:.3f}" if c in MM_COLUMNS else r[c] for c in COLUMNS]
        w.writerow(cells + [spec.settings[r["setting"]].get(k, "") for k in keys])
    return buf.getvalue()


# ------------------------------------------------------------------------- running


def jobs(spec: SweepSpec, concurrent: int = 1) -> list[tuple]:
    """[(chunk id, experiment, static config, [(seq, setting, mode, seed, case)])] in plan order.

    Each group's compiled batch (the chunk) is checked against the machine's memory first
    (`sizes.check`), before anything is compiled: `concurrent` chunks at once (the workers of a
    local Dask cluster each hold one).
    """
    out, seq = [], 0
    for (exp_name, static), items in _rows_plan(spec).items():
        cfg_static = config_lib.replace(spec.base, {k: json.loads(v) for k, v in static})
        e0 = servo.build(exp_name, cfg_static, seed=0)
        per = sizes.loop_rollout_bytes(e0.task, loop.default_params(cfg_static), e0.scenarios)
        where = f" on {concurrent} local workers" if concurrent > 1 else ""
        what = f"sweep.chunk = {spec.chunk} ({exp_name}){where}"
        sizes.check(concurrent * parallel.padded_size(spec.chunk), per, what)
        cases = len(e0.labels)
        rows = []
        for si, mode, seed in items:
            for c in range(cases):
                rows.append((seq, si, mode, seed, c))
                seq += 1
        for k in range(0, len(rows), spec.chunk):
            cid = f"{exp_name}|{'&'.join(f'{a}={b}' for a, b in static) or '-'}|{k // spec.chunk}"
            out.append((cid, exp_name, cfg_static, rows[k : k + spec.chunk]))
    return out


def _batch(spec: SweepSpec, cfg_static, builds: dict, rows: list[tuple]):
    """(LoopParams, Scenario) of a chunk's rows, gathered by index from each setting and seed."""
    pairs = sorted({(si, mode) for _, si, mode, _, _ in rows})
    p_all = [
        loop.with_mode(loop.default_params(config_lib.replace(cfg_static, spec.settings[si])), m) for si, m in pairs
    ]
    p_all = jax.tree.map(lambda *a: jnp.stack(a), *p_all)
    seeds = list(builds)
    cases = len(jax.tree.leaves(builds[seeds[0]].scenarios)[0])
    sc_all = jax.tree.map(lambda *a: jnp.concatenate(a), *(builds[s].scenarios for s in seeds))
    p_idx = np.array([pairs.index((si, mode)) for _, si, mode, _, _ in rows])
    sc_idx = np.array([seeds.index(seed) * cases + c for _, _, _, seed, c in rows])
    return jax.tree.map(lambda x: x[p_idx], p_all), jax.tree.map(lambda x: x[sc_idx], sc_all)


def builds_of(spec: SweepSpec, exp_name: str, cfg_static) -> dict:
    """The experiment built for each of the spec's seeds (its Task and scenarios), for one static group."""
    return {seed: servo.build(exp_name, cfg_static, seed=seed) for seed in spec.seeds}


def compute_chunk(spec: SweepSpec, cid: str, exp_name: str, cfg_static, builds: dict, rows: list[tuple]) -> list[tuple]:
    """One chunk's records, as `write_chunk` stores them: a pure function of its arguments
    (run on the driver by the local executor, on a worker by `hvs_jax.dask_executor`)."""
    task = builds[spec.seeds[0]].task
    ps, scs = _batch(spec, cfg_static, builds, rows)
    m = loop.run_batch(task, ps, scs, pad_to=spec.chunk)
    return _records(cid, exp_name, rows, m)


class LocalExecutor:
    """The default executor: each chunk computed in this process, over its devices, in plan order."""

    concurrent = 1  # chunks held in this machine's memory at once (`jobs`)

    def chunks(self, spec: SweepSpec, todo: list):
        """Yield (chunk id, records) of each job of `todo`, one after the other."""
        compiled = {}  # (experiment, static group) -> the built scenarios of each seed
        for cid, exp_name, cfg_static, rows in todo:
            key = (exp_name, id(cfg_static))
            if key not in compiled:
                compiled[key] = builds_of(spec, exp_name, cfg_static)
            yield cid, compute_chunk(spec, cid, exp_name, cfg_static, compiled[key], rows)

    def info(self) -> dict:
        return {"name": "local", "devices": parallel.n_devices()}


def _records(cid: str, exp_name: str, rows: list[tuple], m: dict) -> list[tuple]:
    recs = []
    for j, (seq, si, mode, seed, c) in enumerate(rows):
        ok = bool(m["success"][j])  # time, iterations and accuracy exist only for a successful action
        vals = [
            m["success"][j],
            m["failed"][j],
            m["time_to_goal_s"][j] if ok else None,
            m["iterations"][j] if ok else None,
            m["accuracy_m"][j] * 1e3 if ok else None,
            m["min_distance_m"][j] * 1e3,
            m["einh_ticks"][j],
            m["lost_ticks"][j],
        ]
        recs.append(
            (seq, cid, exp_name, si, mode, seed, c, *(_stored_value(col, v) for col, v in zip(COLUMNS[6:], vals)))
        )
    return recs


def run(
    spec: SweepSpec, out: Path, progress=None, max_chunks: int | None = None, fresh: bool = False, executor=None
) -> dict:
    """Run (or resume) the sweep into the store in `out`; returns the summary (also exported),
    with "executor" (what computed the chunks: `LocalExecutor`, the default, or a
    `hvs_jax.dask_executor.DaskExecutor`; in summary.json, its provenance block) added.

    Whatever computes the chunks, this process alone writes the store, one transaction per
    chunk, as each arrives: rows are stored by their plan position, so results.csv and
    summary.json do not depend on the order chunks finish in."""
    executor = executor or LocalExecutor()
    with progress_lib.transient(f"sweep: building {len(spec.experiments)} experiments' scenarios"):
        work = jobs(spec, executor.concurrent)  # builds and size checks first: a refused sweep leaves nothing behind
    out.mkdir(parents=True, exist_ok=True)
    refuse_exports_without_store(out, fresh)  # before the claim: a refused folder is left as it was
    _files.claim(out, "sweep")  # a folder of another command, or of files not a sweep's, is refused
    with owned(out):
        for name in ("results.csv", "summary.json", _files.MARKER):  # a killed export's temporary files
            for tmp in out.glob(f".{name}.*.tmp"):
                tmp.unlink()
        if fresh:
            clear(out)
        fp = fingerprint(spec)
        con = open_store(out, fp)
        spec_hash = hashlib.sha256(json.dumps(fp, sort_keys=True).encode()).hexdigest()
        try:
            _files.mark_folder(out, "sweep", spec_sha256=spec_hash)
        except OSError as e:
            con.close()
            raise StoreError(f"{out}: {_files.MARKER} not written ({e.strerror}): {_advice(out, e)}") from None
        try:
            return _run(spec, out, con, work, progress, max_chunks, executor)
        finally:
            con.close()


def _run(spec: SweepSpec, out: Path, con: sqlite3.Connection, work: list, progress, max_chunks, executor) -> dict:
    try:
        done = dict(con.execute("SELECT id, rollouts FROM chunks"))
    except sqlite3.Error as e:
        raise StoreError(f"{out / STORE} cannot be read ({e}): {_advice(out, e)}") from None
    for cid, _, _, rows in work:
        if cid in done and done[cid] != len(rows):
            raise StoreError(f"{out}: stored chunk {cid} has {done[cid]} rollouts, the spec {len(rows)}: use --fresh")
    total_rollouts = sum(len(j[3]) for j in work)
    todo = [j for j in work if j[0] not in done]
    n_done = total_rollouts - sum(len(j[3]) for j in todo)
    written = set(done)
    source = executor.chunks(spec, todo[:max_chunks])  # a generator: computes nothing before it is read
    try:
        with progress_lib.bar(total_rollouts, "sweep", "rollouts", initial=n_done) as bar:
            for cid, records in source:
                if cid in written:  # a chunk computed twice (a task rerun after its worker was lost) is stored once
                    continue
                try:
                    write_chunk(con, cid, records)
                except (sqlite3.Error, OSError) as e:
                    raise StoreError(
                        f"{out}: chunk {cid} not written ({e}); {_kept(con, work)}: {_advice(out, e)}"
                    ) from None
                written.add(cid)
                n_done += len(records)
                bar.update(len(records))
                if progress:
                    progress(f"chunk {cid}: {n_done}/{total_rollouts} rollouts stored")
    finally:
        source.close()  # a cluster the executor started is shut down, its tasks cancelled
    try:
        rows = stored_rows(con)
    except sqlite3.Error as e:
        raise StoreError(f"{out / STORE} cannot be read back ({e}): {_advice(out, e)}") from None
    summary = summarise(spec, rows)
    summary["complete"] = summary["complete"] and len(rows) == total_rollouts
    summary["rollouts"] = {"done": len(rows), "total": total_rollouts}
    summary["seeds"] = list(spec.seeds)
    summary["config"] = config_lib.to_dict(spec.base)  # the base config; each setting's keys in "settings"
    for name, write in (
        ("results.csv", lambda p: atomic_write_text(p, results_csv(spec, rows))),
        ("summary.json", lambda p: _files.write_summary(p, summary, executor=executor.info())),
    ):
        try:
            write(out / name)
        except OSError as e:
            raise StoreError(
                f"{out}: {name} not written ({e.strerror}); {_kept(con, work)}, the previous {name} is kept: "
                f"{_advice(out, e)} to export"
            ) from None
    summary["executor"] = executor.info()  # in summary.json's provenance block, not in its body
    return summary


def summarise(spec: SweepSpec, rows: list[dict]) -> dict:
    """Per experiment: each setting's metric with a 95% interval, and the best setting."""
    out = {"experiments": {}, "settings": list(spec.settings), "complete": True}
    groups: dict = {}  # (experiment, setting) -> its rows, in the rows' order: one pass, O(rows)
    for r in rows:
        groups.setdefault((r["experiment"], int(r["setting"])), []).append(r)
    for exp in spec.experiments:
        metric = METRIC_OF[exp]
        per = []
        for si, st in enumerate(spec.settings):
            sel = groups.get((exp, si), [])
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
            times = [float(r["time_to_goal_s"]) for r, o in zip(sel, ok) if o]
            t_med = float(np.median(times)) if times else None
            per.append(
                {
                    "setting": si,
                    "params": st,
                    metric: val,
                    "ci95": [lo, hi],
                    "time_to_goal_s": t_med,
                    "rollouts": len(sel),
                }
            )
        valid = [p for p in per if p[metric] is not None]
        best = None
        if valid:  # ties broken by the shorter median time to goal (then the first setting)
            t = lambda p: float("inf") if p["time_to_goal_s"] is None else p["time_to_goal_s"]
            if metric == "success_rate":
                best = min(valid, key=lambda p: (-p[metric], t(p)))
            else:
                best = min(valid, key=lambda p: (p[metric], t(p)))
        out["experiments"][exp] = {"metric": metric, "settings": per, "best": best}
    return out
