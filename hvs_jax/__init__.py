"""hvs_jax: hybrid multi-camera visual servoing to a moving target, simulated in batch.

A JAX/MJX reproduction of Cuevas-Velasquez et al., "Hybrid Multi-camera Visual Servoing to
Moving Target", IROS 2018. Importing the package first sets the XLA:CPU flag that keeps MJX
fast and turns on JAX's persistent compilation cache (see `hvs_jax._env`).
"""

from hvs_jax import _env

_env.setup()

__version__ = "0.1.0"
