"""Work that only some rollouts of a vmapped batch need: `where_needed`.

Under `jax.vmap` a `lax.cond` whose predicate differs across the batch becomes a `select`:
both branches run for every rollout. The plan stage's Eq. 2 IK and its Cartesian segment
(an IK per waypoint, MoveIt's Cartesian path) are needed only on the ticks where a rollout
plans or starts a segment (about one tick in ten), yet they were the larger part of the
loop's non-physics time (docs/physics_step.md, "The rest of the tick"). `where_needed` has
the semantics of

    where(needed, fn(*args), otherwise)

and, when vmapped, runs `fn` only on the rollouts that need it: it gathers them, needed
first in batch order, in chunks of `chunk`, runs `vmap(fn)` on each chunk and scatters the
results back (a `lax.while_loop` over as many chunks as the batch needs this tick; none when
no rollout does). Unbatched it is a `lax.cond`. Each rollout's result is `fn` of its own
arguments, whichever other rollouts share the batch.

It has no reverse-mode derivative (a `jax.custom_batching.custom_vmap`): the relaxed loop
that `hvs tune` differentiates keeps `jnp.where` (`dense=True`). Under jit over a batch
sharded across devices the gathering must be per device, or it gathers across them:
`loop.batched_rollout` vmaps the batch as (devices, rollouts per device), so the gathering
runs along the inner axis, and the outer one is the sharded one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

CHUNK = 32  # rollouts per gathered chunk: ~1 in 10 of a device's 512 plan on a tick (assumed)


def _select(needed, new, otherwise):
    return jax.tree.map(lambda a, b: jnp.where(needed, a, b), new, otherwise)


def where_needed(needed, fn, args: tuple, otherwise, chunk: int = CHUNK, dense: bool = False):
    """`where(needed, fn(*args), otherwise)` (pytrees; `needed` a bool scalar per rollout) with `fn`
    run only where `needed` holds (module docstring). dense: plain `jnp.where`, fn run everywhere."""
    if dense:
        return _select(needed, fn(*args), otherwise)

    @custom_vmap
    def run(needed, args, otherwise):
        return jax.lax.cond(needed, lambda: fn(*args), lambda: otherwise)

    @run.def_vmap
    def run_batched(axis_size, in_batched, needed, args, otherwise):
        def batched(x, b):
            return x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))

        needed, args, otherwise = jax.tree.map(batched, (needed, args, otherwise), tuple(in_batched))
        k = min(chunk, axis_size)
        n_chunks = -(-axis_size // k)
        order = jnp.argsort(~needed, stable=True)  # the rollouts that need fn first, in batch order
        order = jnp.concatenate([order, order[: n_chunks * k - axis_size]])
        count = jnp.sum(needed, dtype=jnp.int32)

        def body(carry):
            c, out = carry
            slot = c * k + jnp.arange(k)
            idx = jax.lax.dynamic_slice(order, (c * k,), (k,))
            res = jax.vmap(fn)(*jax.tree.map(lambda x: x[idx], args))
            dest = jnp.where(slot < count, idx, axis_size)  # out of bounds: dropped
            out = jax.tree.map(lambda o, r: o.at[dest].set(r, mode="drop"), out, res)
            return c + 1, out

        _, out = jax.lax.while_loop(lambda cs: cs[0] * k < count, body, (jnp.int32(0), otherwise))
        return out, jax.tree.map(lambda _: True, out)

    return run(needed, args, otherwise)
