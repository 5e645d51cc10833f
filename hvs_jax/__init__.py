"""hvs_jax: hybrid multi-camera visual servoing to a moving target, simulated in batch.

A JAX/MJX reproduction of Cuevas-Velasquez et al., "Hybrid Multi-camera Visual Servoing to
Moving Target", IROS 2018. Importing the package first sets the XLA:CPU flag that keeps MJX
fast and turns on JAX's persistent compilation cache (see `hvs_jax._env`).

The public API (docs/interface.md; shapes and units in each docstring) is loaded on first
use, so `import hvs_jax` stays cheap:

    load_config, replace_config, Config     configs (config.py)
    load_workcell                           the compiled workcell (Sec. 2)
    goal_update                             Eq. 1: y*, a*, gamma* (Sec. 2.3)
    switch, switch_soft                     the Master's source with hysteresis (Sec. 2.1)
    fuse                                    EtoH fusion of the Kinects (Sec. 2.2)
    sense_kinects, sense_stereo             the sensor models on a scene (Sec. 2.2, 3)
    solve_ik                                Eq. 2, batched (Sec. 2.3)
    default_params, with_mode, LoopParams   a rollout's traced parameters
    build_experiment                        a paper experiment: Task and Scenario batch (Sec. 3.2-3.5)
    rollout, Task, Scenario, Metrics, Trace one rollout, pure (Sec. 2.1-2.4)
    run_batch, cross                        a batch of rollouts over every device
    load_results                            any output folder's rows as a pandas DataFrame
"""

from hvs_jax import _env

_env.setup()

__version__ = "0.1.0"

# public name -> (module, attribute)
_API = {
    "Config": ("hvs_jax.config", "Config"),
    "load_config": ("hvs_jax.config", "load"),
    "replace_config": ("hvs_jax.config", "replace"),
    "load_workcell": ("hvs_jax.workcell", "load"),
    "goal_update": ("hvs_jax.goal", "goal"),
    "switch": ("hvs_jax.sensing.master", "switch"),
    "switch_soft": ("hvs_jax.sensing.master", "switch_soft"),
    "fuse": ("hvs_jax.sensing.fusion", "fuse"),
    "sense_kinects": ("hvs_jax.sensing.sense", "sense_kinects"),
    "sense_stereo": ("hvs_jax.sensing.sense", "sense_stereo"),
    "solve_ik": ("hvs_jax.planner.ik", "solve"),
    "default_params": ("hvs_jax.params", "default_params"),
    "with_mode": ("hvs_jax.params", "with_mode"),
    "LoopParams": ("hvs_jax.params", "LoopParams"),
    "build_experiment": ("hvs_jax.experiments.servo", "build"),
    "rollout": ("hvs_jax.loop", "rollout"),
    "Task": ("hvs_jax.loop", "Task"),
    "Scenario": ("hvs_jax.loop", "Scenario"),
    "Metrics": ("hvs_jax.metrics", "Metrics"),
    "Trace": ("hvs_jax.loop", "Trace"),
    "run_batch": ("hvs_jax.loop", "run_batch"),
    "cross": ("hvs_jax.loop", "cross"),
    "load_results": ("hvs_jax.results", "load_results"),
}
__all__ = sorted(_API)


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module 'hvs_jax' has no attribute {name!r}")
    import importlib

    module, attr = _API[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_API))
