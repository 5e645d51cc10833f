"""The installed jax compiles correctly what MJX-sized batches need (upstream jax-ml/jax#39103).

jax/jaxlib 0.10.2 silently miscompile, on CPU, `jit` of a vmapped 3x3 matrix-vector product
followed by a sum once the batch passes 16384 (float64) or 32768 (float32) rows; 0.10.1 is
correct. A sweep's sharded batch of rays or rollouts reaches those sizes, so the suite runs the
upstream reproducer, both sizes, in a process of its own (it needs float64 enabled).
"""

import subprocess
import sys
from importlib import metadata

REPRODUCER = """
import hvs_jax
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp

def run(dtype, n):
    i = jnp.arange(n, dtype=dtype)
    x = jnp.stack((i, jnp.zeros_like(i), jnp.zeros_like(i)), axis=1)
    matrix = jnp.eye(3, dtype=dtype)

    def f(x):
        return jax.vmap(lambda row: jnp.sum((matrix @ row) ** 2))(x)

    print(dtype.__name__, n, float(f(x)[-1]), float(jax.jit(f)(x)[-1]))

run(jnp.float64, 16_385)
run(jnp.float32, 32_769)
"""


def test_jit_agrees_with_eager_on_the_upstream_reproducer():
    res = subprocess.run([sys.executable, "-c", REPRODUCER], capture_output=True, text=True, check=True)
    rows = [ln.split() for ln in res.stdout.strip().splitlines()]
    assert len(rows) == 2, res.stdout
    for dtype, n, eager, jitted in rows:
        expected = float((int(n) - 1) ** 2)  # the last row is (n-1, 0, 0): |I r|^2 = (n-1)^2, exact
        assert float(eager) == expected, f"eager {dtype} n={n}: {eager} != {expected}"
        assert float(jitted) == float(eager), (
            f"jax {metadata.version('jax')} / jaxlib {metadata.version('jaxlib')} "
            f"miscompiles on CPU (jax-ml/jax#39103): jit {jitted} != eager {eager} for {dtype} at n={n}; "
            "install the locked versions (requirements.lock)"
        )
