"""The rest of the tick: where the loop's time goes besides its MJX physics (issue 14).

Two views, both at the bench's loop batch (1024 ball-touching rollouts of 2 s, Hybrid):

1. The loop four ways, timed in turn round after round (`bench.interleaved_best`): with its
   physics and without (`planner.execution = kinematic`: the arm follows its reference exactly,
   the rest of the tick alone), each with the plan stage gathered (`batching.where_needed`, the
   default) and dense (the Eq. 2 IK and the segment computed for every rollout every tick, the
   path before issue 14; the relaxed loop's).
2. Each stage alone, per rollout and call, vmapped over the same batch and sharded over all
   devices: the five cameras' sensing (`bench.sensing_per_rollout_s`), one Eq. 2 solve
   (`planner.ik.solve_one` at the plan stage's iterations), one segment plan
   (`planner.cartesian.plan_segment`), a trajectory sample, and the metrics' success test.
   With the fraction of rollout-ticks that plan and that start a segment (from the loop's own
   trace), this splits the rest of the tick per rollout-tick.

    python -m benchmarks.rest_of_tick [--batch 1024] [--rounds 3]
"""

from __future__ import annotations

import argparse
import contextlib

import jax
import jax.numpy as jnp
import numpy as np

import hvs_jax  # noqa: F401  (XLA flags before jax starts)
from hvs_jax import batching, bench, kinematics, loop, metrics, parallel, workcell
from hvs_jax.planner import cartesian, ik, segments, trajectory

HORIZON_S = 2.0  # the bench's loop horizon


@contextlib.contextmanager
def dense_plan_stage():
    """Within: loops built compute the plan stage for every rollout (where_needed(dense=True))."""
    original = batching.where_needed
    batching.where_needed = lambda *a, **k: original(*a, **{**k, "dense": True})  # the callers pass dense=
    loop.batched_rollout.cache_clear()
    try:
        yield
    finally:
        batching.where_needed = original
        loop.batched_rollout.cache_clear()


def loop_variants(batch: int, seed: int, rounds: int) -> dict:
    """Wall seconds of the loop with/without physics, gathered/dense plan stage (interleaved)."""
    runs, ticks = {}, None
    for execution in (None, "kinematic"):
        name = "physics" if execution is None else "kinematic"
        runs[f"{name}, gathered"], robot_s, task, _ = bench.loop_callable(batch, HORIZON_S, seed, execution=execution)
        with dense_plan_stage():
            runs[f"{name}, dense"], *_ = bench.loop_callable(batch, HORIZON_S, seed, execution=execution)
        ticks = batch * task.n_ticks
    return bench.interleaved_best(runs, rounds), ticks, robot_s


def plan_fractions(batch: int, seed: int) -> dict:
    """Fraction of rollout-ticks on which the plan stage solves Eq. 2 and starts a segment."""
    from hvs_jax.experiments import servo

    exp = servo.build("ball", None, horizon_s=HORIZON_S, repeats=-(-batch // 22), seed=seed)
    sc = jax.tree.map(lambda x: x[:batch], exp.scenarios)
    p = loop.default_params(exp.task.wc.config)
    f = jax.jit(jax.vmap(lambda sc: loop.rollout(exp.task, p, sc, trace=True)[1]))
    tr = f(sc)
    return {"plan_now": float(np.mean(tr.plan_now)), "boundary": float(np.mean(tr.boundary))}


def per_rollout_s(fn, args, repeats: int = 5):
    """(best wall seconds per rollout, the result) of jit(vmap(fn)) over args (leading axis: the
    batch, sharded)."""
    args = parallel.shard_batch(args)
    f = jax.jit(jax.vmap(fn))
    out = jax.block_until_ready(f(*args))
    n = jax.tree.leaves(args)[0].shape[0]
    return bench.best_time(lambda: jax.block_until_ready(f(*args)), repeats) / n, out


def stage_costs(batch: int, seed: int) -> dict:
    """Per rollout and call [s]: sensing, one Eq. 2 solve, one segment plan, a sample, the success test."""
    wc = workcell.load()
    rng = np.random.default_rng(seed)
    q0 = jnp.asarray(wc.home_q + rng.normal(0.0, 0.05, (batch, 6)), jnp.float32)
    q1 = jnp.asarray(wc.home_q + rng.normal(0.0, 0.05, (batch, 6)), jnp.float32)
    y, rot = kinematics.tip_pose(wc, q1)
    a = rot[..., 2]
    w = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), ik.default_weights(wc.config))
    arm = wc.config.arm
    v_max = jnp.broadcast_to(jnp.asarray(arm.max_velocity_rad_s, jnp.float32), (batch, 6))
    a_max = jnp.broadcast_to(jnp.asarray(arm.max_acceleration_rad_s2, jnp.float32), (batch, 6))
    plan = lambda q0, q1, v, am, w: cartesian.plan_segment(wc, q0, q1, v, am, w, wc.config.planner.path)  # noqa: E731
    plan_s, seg = per_rollout_s(plan, (q0, q1, v_max, a_max, w))  # the segments the sample times
    t = jnp.asarray(rng.uniform(0.0, 2.0, batch), jnp.float32)
    geo = metrics.Geometry.of(wc)
    solve = lambda q, y, a, w: ik.solve_one(wc, q, y, a, w, q_ref=q, iterations=segments.IK_ITERATIONS).q  # noqa: E731
    touch = lambda tip, aim: metrics.criterion("touch", geo, 0.005, tip, aim, aim, jnp.eye(3))[0]  # noqa: E731
    return {
        "sensing (five cameras, scene kinematics, fusion)": bench.sensing_per_rollout_s(wc, batch, seed),
        f"Eq. 2 solve ({segments.IK_ITERATIONS} LM steps)": per_rollout_s(solve, (q0, y, a, w))[0],
        f"segment plan ({wc.config.planner.path})": plan_s,
        "trajectory sample": per_rollout_s(lambda s, t: trajectory.sample(s, t)[0], (seg, t))[0],
        "success test (metrics.criterion)": per_rollout_s(touch, (y, y + 0.01))[0],
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    batch = parallel.padded_size(args.batch)

    t, ticks, robot_s = loop_variants(batch, args.seed, args.rounds)
    print(f"The loop, {batch} rollouts x {HORIZON_S} s, timed in turn ({args.rounds} rounds):\n")
    print("| loop | wall s | robot-s per wall-s | us per rollout-tick |")
    print("|---|---|---|---|")
    for k, v in t.items():
        print(f"| {k} | {v:.3f} | {robot_s / v:,.0f} | {v / ticks * 1e6:.1f} |")

    frac = plan_fractions(batch, args.seed)
    costs = stage_costs(batch, args.seed)
    print(
        f"\nStages alone, per rollout and call (batch {batch}); rollout-ticks that solve Eq. 2: "
        f"{frac['plan_now']:.3f}, that start a segment: {frac['boundary']:.3f}\n"
    )
    print("| stage | us per call | calls per rollout-tick (gathered) | us per rollout-tick |")
    print("|---|---|---|---|")
    share = {"Eq. 2": frac["plan_now"], "segment": frac["boundary"]}
    for k, v in costs.items():
        n = next((f for key, f in share.items() if k.startswith(key)), 1.0)
        print(f"| {k} | {v * 1e6:.2f} | {n:.3f} | {v * n * 1e6:.2f} |")


if __name__ == "__main__":
    main()
