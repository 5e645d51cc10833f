"""Process set-up that must happen before JAX initialises its CPU backend.

XLA:CPU's fusion emitters (jax >= 0.7) make MJX 100-500x slower on CPU (docs/design.md,
"Measured facts"): the flag below restores the old emitters. It only takes effect if it is in
XLA_FLAGS when the backend starts, so `import hvs_jax` sets it when jax has not yet been
imported, and every entry point (CLI, sweeps/, paper_figs/, tests) imports hvs_jax first. A user
who names the flag themselves in XLA_FLAGS keeps their own value.

XLA aborts the process on a flag it does not know, and upstream XLA is retiring the legacy CPU
emitters and their flag: each flag is set only when the installed jaxlib knows it (its name is
in jaxlib's XLA library; looked up once per jaxlib build and cached). A jaxlib without the
fusion-emitter flag still imports, with one warning that MJX will be slow.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import sys
import warnings
from pathlib import Path

FUSION_FLAG = "--xla_cpu_use_fusion_emitters"
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
EIGEN_FLAG = "--xla_cpu_multi_thread_eigen"
FLAG_CACHE_FILE = "xla_flags.json"
LOG_LEVEL_VAR = "TF_CPP_MIN_LOG_LEVEL"
# jaxlib before 0.10.2 logs an ERROR line per executable on every persistent-cache hit on CPUs
# whose LLVM tuning adds +prefer-no-gather/+prefer-no-scatter (jax-ml/jax#38445; the entry
# still loads: with 0.10.1 a program that compiles in 7.3 s cold takes 3.0 s warm).
NOISY_AOT_LOADER_BEFORE = (0, 10, 2)

# Compiles the persistent cache keeps: every one. Op-by-op code (the experiments' start-pose IK,
# host-side kinematics) compiles thousands of ~25 ms programs, which a 0.5 s floor left out of
# the cache: on 2 cores, five such test files take 60-64 s with the cache warm above 0.5 s and
# 35-40 s with every compile cached (a hit loads in ~9 ms); writing an entry costs ~10 ms once.
CACHE_MIN_COMPILE_S = 0.0

# What setup() did, for `hvs info`: flag -> "set by hvs_jax" | "set by the user" | "not in this jaxlib",
# and other environment variables it set -> why.
FLAG_STATUS: dict[str, str] = {}
ENV_STATUS: dict[str, str] = {}
# Environment variables of hvs_jax's own with a value it could not use, one line each.
ENV_PROBLEMS: list[str] = []
HOST_DEVICES_VAR = "HVS_JAX_HOST_DEVICES"


def cpu_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def max_host_devices() -> int:
    """The most CPU devices HVS_JAX_HOST_DEVICES may ask for (XLA aborts minutes in at 1000)."""
    return max(64, cpu_cores())


def host_device_count(environ=os.environ) -> int:
    """CPU devices to expose: one per core (HVS_JAX_HOST_DEVICES overrides).

    A value that is not an integer in [1, max_host_devices()] is not used: one device per core
    instead, and the problem is noted in ENV_PROBLEMS (the CLI refuses to run with one line;
    `import hvs_jax` warns)."""
    text = environ.get(HOST_DEVICES_VAR)
    if text is None:
        return cpu_cores()
    try:
        n = int(text.strip())
    except ValueError:
        n = None
    if n is None or not 1 <= n <= max_host_devices():
        problem = (
            f"{HOST_DEVICES_VAR}={text!r} must be an integer in [1, {max_host_devices()}] (CPU devices; "
            f"this machine has {cpu_cores()} cores; unset: one per core)"
        )
        if problem not in ENV_PROBLEMS:
            ENV_PROBLEMS.append(problem)
        return cpu_cores()
    return n


def default_flags() -> dict[str, str]:
    """The XLA:CPU settings hvs_jax runs with, flag -> full setting.

    - fusion emitters off: MJX 100-500x faster on CPU with jax >= 0.7 (docs/design.md).
    - one CPU device per core, each single-threaded (Eigen's thread pool off): XLA's intra-op
      threads slow MJX down
      (1024 arm rollouts: ~1.2e5 steps/s on 2 threaded cores, ~1.7e5 on one core alone),
      so batches are sharded over per-core devices instead (hvs_jax.parallel): ~3.5e5
      steps/s on 2 cores. The same flags avoid a large-batch hang of mujoco-mjx 3.14.

    XLA parses only `--` tokens of XLA_FLAGS as flags (a later bare token such as
    `intra_op_parallelism_threads=1` is ignored; a bare first token is read as a file name and
    aborts), so every setting here is a `--` flag.
    """
    return {
        FUSION_FLAG: f"{FUSION_FLAG}=false",
        DEVICE_COUNT_FLAG: f"{DEVICE_COUNT_FLAG}={host_device_count()}",
        EIGEN_FLAG: f"{EIGEN_FLAG}=false",
    }


def _jaxlib_libraries() -> list[Path]:
    """The shared libraries of the installed jaxlib (found without importing it)."""
    import importlib.util

    spec = importlib.util.find_spec("jaxlib")
    if spec is None or not spec.submodule_search_locations:
        return []
    root = Path(next(iter(spec.submodule_search_locations)))
    return sorted(p for p in root.rglob("*.so") if p.is_file())


def _flag_cache_path() -> Path:
    return user_cache_root() / FLAG_CACHE_FILE


def _scan(libraries: list[Path], names: list[str]) -> set[str]:
    """Flags whose name is a string of its own in one of the libraries.

    XLA registers each flag by its name, a NUL-terminated string in the binary's string table,
    so the name between two NUL bytes is looked for (not as part of a longer flag's name).
    """
    found: set[str] = set()
    for lib in libraries:
        try:
            with open(lib, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                found.update(n for n in names if n not in found and m.find(b"\0" + n.lstrip("-").encode() + b"\0") >= 0)
        except (OSError, ValueError):  # unreadable or empty file
            continue
    return found


def flag_cache_key(libraries: list[Path]) -> str:
    """The key of one jaxlib build in xla_flags.json: a hash of its libraries' paths, sizes, times."""
    stamp = ";".join(f"{p}:{p.stat().st_size}:{p.stat().st_mtime_ns}" for p in libraries)
    return hashlib.sha256(stamp.encode()).hexdigest()[:16]


def known_flags(flags) -> set[str]:
    """The flags of `flags` that the installed jaxlib knows.

    The answer is cached in the hvs_jax user cache folder (xla_flags.json), keyed by a hash of
    every jaxlib library's path, size and modification time, so the scan (~0.2 s over jaxlib's
    ~350 MB) runs once per jaxlib build.
    Without any jaxlib library to read, every flag is assumed known (jax will say otherwise).
    """
    names = sorted(flags)
    libs = _jaxlib_libraries()
    if not libs:
        return set(names)
    key = flag_cache_key(libs)
    path = _flag_cache_path()
    try:
        entries = dict(json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        entries = {}
    hit = entries.get(key)
    if isinstance(hit, dict) and set(hit.get("checked", [])) >= set(names):
        return set(hit.get("known", [])) & set(names)
    found = _scan(libs, names)
    entries = {k: v for k, v in list(entries.items())[-7:] if k != key}  # a few jaxlib builds
    entries[key] = {"checked": names, "known": sorted(found)}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(entries, indent=1) + "\n")
        tmp.replace(path)
    except OSError:
        pass  # read-only cache folder: scan again next time
    return found


def _version_tuple(version: str) -> tuple[int, ...]:
    parts = []
    for piece in version.split("+")[0].split("."):
        digits = "".join(ch for ch in piece if ch.isdigit())
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


def quiet_aot_loader(environ=os.environ, jaxlib_version: str | None = None) -> bool:
    """Hide the C++ ERROR-level log lines of a jaxlib whose cache loader is noisy (see above).

    Sets TF_CPP_MIN_LOG_LEVEL=3 (FATAL only) for jaxlib < 0.10.2 unless the user set it;
    returns whether it did. Python exceptions from XLA are unaffected.
    """
    if LOG_LEVEL_VAR in environ:
        return False
    if jaxlib_version is None:
        from importlib import metadata

        try:
            jaxlib_version = metadata.version("jaxlib")
        except metadata.PackageNotFoundError:
            return False
    if _version_tuple(jaxlib_version) >= NOISY_AOT_LOADER_BEFORE:
        return False
    environ[LOG_LEVEL_VAR] = "3"
    return True


def set_xla_flags(environ=os.environ, known=None) -> list[str]:
    """Add each default XLA flag the user has not set and jaxlib knows; returns those added.

    `known`: the set of flags the installed jaxlib accepts (default: `known_flags`). Records
    each flag's fate in FLAG_STATUS.
    """
    current = environ.get("XLA_FLAGS", "")
    defaults = default_flags()
    known = known_flags(defaults) if known is None else known
    added = []
    for flag, setting in defaults.items():
        if flag in current:
            FLAG_STATUS[flag] = "set by the user"
        elif flag not in known:
            FLAG_STATUS[flag] = "not in this jaxlib"
        else:
            FLAG_STATUS[flag] = "set by hvs_jax"
            added.append(setting)
    if added:
        environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
    return added


def _backend_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # private API moved: assume the worst only if jax is imported
        return True


def user_cache_root() -> Path:
    """hvs_jax's user cache folder, as XDG says: $XDG_CACHE_HOME/hvs_jax or ~/.cache/hvs_jax."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
    return Path(root) / "hvs_jax"


def cache_dir() -> Path:
    """The persistent compilation cache folder (HVS_JAX_CACHE_DIR overrides)."""
    return Path(os.environ.get("HVS_JAX_CACHE_DIR", user_cache_root() / "jax"))


def enable_compilation_cache() -> None:
    """Turn JAX's persistent compilation cache on, unless the user configured one."""
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
        return
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # read-only home: run without a persistent cache
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


class CorruptCacheEntry(Exception):
    """A persistent compilation cache entry that could not be read (and was removed)."""


def heal_cache_reads() -> None:
    """Remove a persistent compilation cache entry that cannot be read, so that it is rewritten.

    jax warns on such an entry (its error in full, for an executable XLA cannot deserialize
    dozens of lines), recompiles, and then keeps the bad file: its cache's put() leaves an
    existing entry alone, so every later run warns again. Here a failed read removes the entry
    and reports the error in one line; jax's write after the compile stores a good one.
    A cache verification error is left to jax, as it raises it.
    """
    try:
        from jax._src import compilation_cache, lru_cache
    except ImportError:  # private modules moved: jax's own behaviour stays
        return
    real = getattr(compilation_cache, "get_executable_and_time", None)
    if real is None or getattr(real, "heals", False):
        return
    verification = getattr(compilation_cache, "CacheVerificationError", ())
    suffix = getattr(lru_cache, "_CACHE_SUFFIX", "-cache")

    def get_executable_and_time(cache_key, *args, **kwargs):
        try:
            return real(cache_key, *args, **kwargs)
        except Exception as e:
            if verification and isinstance(e, verification):
                raise
            import jax

            removed = False
            folder = jax.config.jax_compilation_cache_dir
            if folder and isinstance(cache_key, str) and cache_key:
                try:
                    (Path(folder) / f"{cache_key}{suffix}").unlink()
                    removed = True
                except OSError:
                    pass
            first = (str(e).strip().splitlines() or [""])[0][:200]
            fate = "removed, rewritten after this compile" if removed else "could not be removed"
            raise CorruptCacheEntry(f"{type(e).__name__}: {first} (the entry {fate})") from None

    get_executable_and_time.heals = True
    compilation_cache.get_executable_and_time = get_executable_and_time


def _quiet_import_mjx() -> None:
    """Import mujoco.mjx once with its output muted: it prints 'Failed to import warp' (twice
    with mujoco-mjx 4.1) where warp is absent, as on every CPU machine.

    A broken pair of mujoco and mujoco-mjx may fail here: that is left to the version check
    (`hvs_jax._lock.check_mjx_pair`), which names both versions, instead of a traceback.
    """
    import contextlib
    import io

    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            from mujoco import mjx  # noqa: F401
    except Exception:  # noqa: BLE001 - reported by the version check
        pass


def exit_on_signals() -> None:
    """For the `hvs` command: Ctrl-C (SIGINT) or SIGTERM at any moment ends the process at once,
    with one line on stderr and exit status 130 / 143.

    Python runs a signal's handler only between bytecodes of the main thread: a Ctrl-C during
    an XLA compile was acted on only after it (or lost), and the KeyboardInterrupt then unwound
    into an interpreter exit with XLA's threads still running, which segfaulted (exit 139). Here
    the signal's C-level handler writes its number to a pipe (`signal.set_wakeup_fd`); a thread
    blocked on the pipe (XLA releases the GIL while it compiles) writes the line and calls
    `os._exit`, skipping the interpreter's teardown. What is on disk is as after a SIGKILL: a
    sweep's store keeps whole chunks only, every result file is the old one or the new one.
    """
    import signal
    import threading

    r, w = os.pipe()
    os.set_blocking(w, False)
    try:
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except ValueError:  # not the main thread: Python's own handling stays
        os.close(r)
        os.close(w)
        return
    names = {signal.SIGINT: "interrupted (SIGINT)", signal.SIGTERM: "terminated (SIGTERM)"}
    for sig in names:
        signal.signal(sig, lambda *_: None)  # the C handler, and the pipe, do the work

    def watch():
        while True:
            for sig in os.read(r, 64):
                if sig in names:
                    os.write(2, f"hvs: {names[sig]}: stopped; whole files and stored chunks are kept\n".encode())
                    os._exit(128 + sig)

    threading.Thread(target=watch, name="hvs-signals", daemon=True).start()


def _in_cli() -> bool:
    """True while the `hvs` command (or `python -m hvs_jax.cli`) imports the package."""
    return sys.argv[:1] == ["-m"] or Path(sys.argv[0] if sys.argv else "").name == "hvs"


def setup() -> None:
    """Run once at `import hvs_jax`."""
    if _in_cli():  # first: a Ctrl-C while jax and MJX are imported ends in one line too
        exit_on_signals()
    if _backend_started():
        if FUSION_FLAG not in os.environ.get("XLA_FLAGS", ""):
            warnings.warn(
                "hvs_jax was imported after JAX started its CPU backend without "
                f"XLA_FLAGS={FUSION_FLAG}=false: MJX will run 100-500x slower on CPU. "
                "Import hvs_jax before using jax, or set XLA_FLAGS yourself.",
                RuntimeWarning,
                stacklevel=3,
            )
    else:
        set_xla_flags()
        if quiet_aot_loader():
            ENV_STATUS[LOG_LEVEL_VAR] = "3: this jaxlib logs an error per compilation-cache hit (jax-ml/jax#38445)"
        for problem in ENV_PROBLEMS if not _in_cli() else ():  # the CLI says it itself, in one line
            warnings.warn(f"{problem}: running with one device per core", RuntimeWarning, stacklevel=3)
        if FLAG_STATUS.get(FUSION_FLAG) == "not in this jaxlib":
            warnings.warn(
                f"the installed jaxlib does not know {FUSION_FLAG}: MJX will run 100-500x slower "
                "on CPU. Install the locked versions (requirements.lock, see README).",
                RuntimeWarning,
                stacklevel=3,
            )
    enable_compilation_cache()
    heal_cache_reads()
    _quiet_import_mjx()
