"""Output files and folders: what wrote them, who owns them, and files written whole or not at all.

- `code_identity`: the code a result came from: a hash of the package's source files, and the
  git commit and dirty flag when the package runs from a checkout. A sweep store keeps the
  hash in its fingerprint (a resume under other code is refused).
- `provenance`: the code identity, the lock's hash and whether the installed set equals it,
  the devices, the command line and its times: every summary.json carries it (`write_summary`).
- `claim`: every command's --out folder carries a marker, `hvs_owner.json`, naming the command
  that made it. A folder of another command, or one holding files no command of that name
  writes, is refused, so that no command overwrites or deletes what is not its own.
- `atomic_write_text` and `atomic_path`: a temporary file in the same folder, then a rename.
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import hashlib
import json
import os
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

from hvs_jax.config import ConfigError

PACKAGE_ROOT = Path(__file__).resolve().parent
MARKER = "hvs_owner.json"
# The files each command writes into its --out folder: an unmarked folder holding only these
# (an output folder of an older hvs) is adopted; anything else in it is refused.
OUTPUTS = {
    "bench": ("summary.json",),
    "tracking": ("summary.json", "tracking_errors.csv"),
    "calibrate": ("summary.json", "fitted.toml", "family.json", "family.csv"),
    "table1": (
        "summary.json",
        "table1.csv",
        "table1.md",
        "table1_band.csv",
        "table1_band.md",
        "results.csv",
        "results.parquet",
    ),
    "run": ("summary.json", "summary.md", "results.csv", "results.parquet", "table1.csv", "table1.md"),
    "sweep": (
        "summary.json",
        "results.csv",
        "sweep.sqlite",
        "sweep.sqlite-journal",
        "sweep.sqlite-wal",
        "sweep.sqlite-shm",
        "sweep.lock",
    ),
    "tune": (
        "summary.json",
        "history.csv",
        "optuna.sqlite",
        "optuna.sqlite-journal",
        "optuna.sqlite-wal",
        "optuna.sqlite-shm",
    ),
}


DATA_FILES = ("configs", "sweeps", "requirements.lock")  # in a checkout, links to the checkout's own


def _hashed(rel: Path) -> bool:
    """A file of the package's source: not bytecode, an editor's swap or backup file, or hidden."""
    return not (
        rel.parts[0] in DATA_FILES  # the shipped configs, sweeps and lock: data, not code
        or "__pycache__" in rel.parts
        or any(part.startswith(".") for part in rel.parts)
        or rel.suffix in (".pyc", ".pyo", ".swp", ".swo")
        or rel.name.endswith("~")
    )


def source_digest(root: Path = PACKAGE_ROOT) -> str:
    """sha256 over the package's files (names and contents; bytecode, hidden files and editors'
    swap and backup files left out)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if not _hashed(rel) or not p.is_file():
            continue
        h.update(rel.as_posix().encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def _git(root: Path, *args: str) -> str | None:
    try:
        r = subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=10,
            env={**os.environ, "GIT_OPTIONAL_LOCKS": "0"},  # a status that never writes the index
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


@functools.cache
def code_identity() -> dict:
    """{"version", "source_sha256"} and, in a git checkout, "commit" and "dirty" (uncommitted
    changes under the package's folder)."""
    import hvs_jax

    ident = {"version": hvs_jax.__version__, "source_sha256": source_digest()}
    checkout = PACKAGE_ROOT.parent
    if (checkout / ".git").exists():
        commit = _git(checkout, "rev-parse", "HEAD")
        status = _git(checkout, "status", "--porcelain", "--", PACKAGE_ROOT.name)
        if commit:
            ident["commit"] = commit
            ident["dirty"] = bool(status) if status is not None else None
    return ident


def describe_code(ident: dict) -> str:
    """'source 1a2b3c4d5e6f, commit e7c9b8b12142 (dirty)' for a one-line message."""
    text = f"source {str(ident.get('source_sha256'))[:12]}"
    if ident.get("commit"):
        text += f", commit {ident['commit'][:12]}" + (" (dirty)" if ident.get("dirty") else "")
    return text


# What the command line started (`begin`): its argv and start time, for `provenance`.
_RUN: dict = {"argv": None, "started": None, "started_utc": None}


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def begin(argv) -> None:
    """Note the command line and its start time (cli.main calls this first)."""
    _RUN.update(argv=["hvs", *(str(a) for a in argv)], started=time.perf_counter(), started_utc=_utc_now())


def file_sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def provenance(**extra) -> dict:
    """What produced a result: the code (`code_identity`), the package lock (its sha256 and whether
    the installed set equals it), the Python, the jax devices, the command line and its start and
    end (UTC) and wall time; `extra` (e.g. a sweep's executor) is added."""
    import platform
    import sys

    import jax

    from hvs_jax import _lock

    lock = _lock.lock_status()
    started = _RUN["started"]
    return {
        "code": code_identity(),
        "lock_sha256": file_sha256(_lock.LOCK_FILE) if lock["lock"] else None,
        "lock_matches": lock["matches"],
        "lock_differs": sorted(lock["differ"]),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "jax_devices": [f"{d.platform}:{d.id} {d.device_kind}" for d in jax.devices()],
        "argv": _RUN["argv"] or list(sys.argv),
        "started_utc": _RUN["started_utc"],
        "finished_utc": _utc_now(),
        "wall_s": None if started is None else round(time.perf_counter() - started, 3),
        **extra,
    }


def write_summary(path: Path, summary: dict, **extra) -> None:
    """summary.json: `summary` with its `provenance` block added, written whole."""
    atomic_write_text(path, json.dumps({**summary, "provenance": provenance(**extra)}, indent=2) + "\n")


# ------------------------------------------------------------------------- folder ownership


def owner(folder: Path) -> dict | None:
    """The folder's marker ({"command", "code", ...}), None without one; ConfigError if unreadable."""
    path = Path(folder) / MARKER
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path} cannot be read ({getattr(e, 'strerror', None) or e}): not an hvs folder") from None
    try:
        mark = json.loads(text)
    except ValueError:
        mark = None
    if not isinstance(mark, dict) or not isinstance(mark.get("command"), str):
        raise ConfigError(f"{path} is not an hvs marker (no command named): move it away or use another folder")
    return mark


def claim(folder: Path, command: str, what: str | None = None) -> bool:
    """Make the existing `folder` an output folder of `hvs command`, or ConfigError naming why not:
    it is another command's, it holds files this command does not write (an unmarked folder
    holding only this command's files, an older hvs's output, is adopted), or one of the names
    this command writes is taken by a folder. Returns True if it wrote the marker now."""
    folder = Path(folder)
    what = what or str(folder)
    mark = owner(folder)
    if mark is not None and mark["command"] != command:
        raise ConfigError(
            f"{what} is the output folder of hvs {mark['command']} ({MARKER}): "
            f"hvs {command} does not write into it; name another folder"
        )
    try:
        names = sorted(p.name for p in folder.iterdir())
        taken = [n for n in names if n in OUTPUTS[command] and not (folder / n).is_file()]
    except OSError as e:
        raise ConfigError(f"{what}: cannot be listed ({e.strerror})") from None
    if taken:
        raise ConfigError(f"{what}: {taken[0]} is not a file (a folder?): move it away or use another folder")
    if mark is not None:
        return False
    foreign = [n for n in names if n not in OUTPUTS[command] and not n.startswith(".")]  # hidden: never touched
    if foreign:
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise ConfigError(
            f"{what} holds files hvs {command} does not write ({shown}): "
            "name a new or empty folder (hvs never overwrites or deletes what is not its own)"
        )
    mark_folder(folder, command)
    return True


def mark_folder(folder: Path, command: str, **fields) -> None:
    """Write `folder`'s marker: the command, the code identity and `fields` (e.g. a spec's hash)."""
    atomic_write_text(
        Path(folder) / MARKER,
        json.dumps({"command": command, **fields, "code": code_identity()}, indent=2, sort_keys=True) + "\n",
    )


# ------------------------------------------------------------------------- whole files


def _tmp_of(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def atomic_write_text(path: Path, text: str, halfway: Callable[[], None] | None = None) -> None:
    """Write `text` to `path` so that a reader (or a crash) sees the old file or the new, never a part.

    `halfway` (tests): called with half of the text written to the temporary file."""
    path = Path(path)
    tmp = _tmp_of(path)
    try:
        with open(tmp, "w", newline="") as f:
            if halfway is not None:
                f.write(text[: len(text) // 2])
                f.flush()
                halfway()
                f.write(text[len(text) // 2 :])
            else:
                f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:  # name the file the write was for (fsync's error names none)
        if e.filename is None and e.errno is not None:
            raise OSError(e.errno, e.strerror, str(path)) from None
        raise
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path: Path):
    """A temporary path beside `path` for a writer that takes a file name (rerun's FileSink):
    renamed onto `path` when the block ends without an error, removed otherwise."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
