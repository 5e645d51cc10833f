"""Process set-up that must happen before JAX initialises its CPU backend.

XLA:CPU's fusion emitters (jax >= 0.7) make MJX 100-500x slower on CPU (docs/design.md,
"Measured facts"): the flag below restores the old emitters. It only takes effect if it is
in XLA_FLAGS when the backend starts, so `import hvs_jax` sets it when jax has not yet
been imported, and every entry point (CLI, sweeps/, paper_figs/, tests) imports hvs_jax
first. A user who names the flag themselves in XLA_FLAGS keeps their own value.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

FUSION_FLAG = "--xla_cpu_use_fusion_emitters"
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
EIGEN_FLAG = "--xla_cpu_multi_thread_eigen"


def cpu_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def host_device_count() -> int:
    """CPU devices to expose: one per core (HVS_JAX_HOST_DEVICES overrides)."""
    n = os.environ.get("HVS_JAX_HOST_DEVICES")
    return max(1, int(n)) if n is not None else cpu_cores()


def default_flags() -> dict[str, str]:
    """The XLA:CPU settings hvs_jax runs with, flag -> full setting.

    - fusion emitters off: MJX 100-500x faster on CPU with jax >= 0.7 (DESIGN.md).
    - one CPU device per core, each single-threaded: XLA's intra-op threads slow MJX down
      (1024 arm rollouts: ~1.2e5 steps/s on 2 threaded cores, ~1.7e5 on one core alone),
      so batches are sharded over per-core devices instead (hvs_jax.parallel); measured
      ~3.5e5 steps/s on 2 cores. The same two flags cure the large-batch hang in DESIGN.md.
    """
    return {
        FUSION_FLAG: f"{FUSION_FLAG}=false",
        DEVICE_COUNT_FLAG: f"{DEVICE_COUNT_FLAG}={host_device_count()}",
        EIGEN_FLAG: f"{EIGEN_FLAG}=false",
        "intra_op_parallelism_threads": "intra_op_parallelism_threads=1",
    }


def set_xla_flags(environ=os.environ) -> list[str]:
    """Add each default XLA flag the user has not set themselves; returns those added."""
    current = environ.get("XLA_FLAGS", "")
    added = [setting for flag, setting in default_flags().items() if flag not in current]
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


def cache_dir() -> Path:
    """The persistent compilation cache folder (a user cache folder, as XDG says)."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
    return Path(os.environ.get("HVS_JAX_CACHE_DIR", os.path.join(root, "hvs_jax", "jax")))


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
    # Cache even quick compiles: the loop's pieces add up to minutes on 2 cores.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _quiet_import_mjx() -> None:
    """Import mujoco.mjx once with stdout muted: it prints 'Failed to import warp' on CPU."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx  # noqa: F401


def setup() -> None:
    """Run once at `import hvs_jax`."""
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
    enable_compilation_cache()
    _quiet_import_mjx()
