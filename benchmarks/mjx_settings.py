"""Which MJX pipeline stages can the workcell switch off for free? Each disable flag, measured.

For each `mjtDisableBit` the workcell does not need (on top of its own contact and limit flags),
this compiles the batched physics rollout of `hvs bench` (position servos stepping towards random
references) with the flag set and reports: XLA's flop estimate of the compiled program
(`cost_analysis`, noise-free), the wall time (best of rounds interleaved across the variants in
a rotating order, since the machine is shared), and the largest joint difference from the
unflagged rollout after the run.

    python -m benchmarks.mjx_settings            # table to stdout
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

import hvs_jax  # noqa: F401  (XLA flags before jax starts)
from hvs_jax import bench, parallel, physics, workcell

D = mujoco.mjtDisableBit
# What the workcell needs off regardless: no contacts (the geometry is for the cameras) and no joint
# limits (the IK and the servos' ctrlrange keep the reference inside them). Each row adds one flag.
BASE = D.mjDSBL_CONTACT | D.mjDSBL_LIMIT
VARIANTS = {
    "none (contact, limit only)": 0,
    "constraint": D.mjDSBL_CONSTRAINT,
    "equality": D.mjDSBL_EQUALITY,
    "frictionloss": D.mjDSBL_FRICTIONLOSS,
    "spring": D.mjDSBL_SPRING,
    "warmstart": D.mjDSBL_WARMSTART,
    "sensor": D.mjDSBL_SENSOR,
    "clampctrl": D.mjDSBL_CLAMPCTRL,
    "gravity (gravcomp = 1 on every moving body)": D.mjDSBL_GRAVITY,
}


def run(batch: int, steps: int, rounds: int, seed: int = 0) -> list[dict]:
    wc0 = workcell.load(bench.config_with({"sim.physics": "workcell"}))  # mjx.step on the model as varied
    m0 = wc0.mj_model
    arm = [b for b in range(1, m0.nbody) if m0.body_weldid[b] != 0 and m0.body_mocapid[b] < 0]  # jointed
    print(
        f"model: nefc-free ({mjx.make_data(wc0.mjx_model)._impl.efc_J.shape[0]} rows), nsensor {m0.nsensor}, "
        f"neq {m0.neq}, stiffness max {m0.jnt_stiffness.max()}, frictionloss max {m0.dof_frictionloss.max()}, "
        f"gravcomp on the arm's bodies {sorted(set(m0.body_gravcomp[arm].tolist()))}, "
        f"the workcell's disableflags {m0.opt.disableflags} (contact {int(D.mjDSBL_CONTACT)}, limit "
        f"{int(D.mjDSBL_LIMIT)}, gravity {int(D.mjDSBL_GRAVITY)})",
        flush=True,
    )
    q0, q_ref = bench._physics_inputs(wc0, batch, steps, seed)
    q0 = parallel.shard_batch(jnp.asarray(q0))
    q_ref = parallel.shard_batch(jnp.asarray(q_ref), axis=1)
    fns = {}
    for name, flag in VARIANTS.items():
        m = m0.__copy__()
        m.opt.disableflags = int(BASE) | int(flag)
        wc = dataclasses.replace(wc0, mj_model=m, mjx_model=mjx.put_model(m, device=jax.local_devices()[0]))
        f = jax.jit(lambda a, b, wc=wc: physics.rollout(wc, a, b))
        lowered = f.lower(q0, q_ref)
        compiled = lowered.compile()
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        fns[name] = {
            "f": compiled,
            "flops": float(cost.get("flops", float("nan"))),
            "out": np.asarray(jax.block_until_ready(compiled(q0, q_ref))[0]),
            "wall": float("inf"),
        }
    names = list(fns)
    for r in range(rounds):  # each round in a rotated order: no variant is always timed first
        for name in names[r % len(names) :] + names[: r % len(names)]:
            v = fns[name]
            t0 = time.perf_counter()
            jax.block_until_ready(v["f"](q0, q_ref))
            v["wall"] = min(v["wall"], time.perf_counter() - t0)
    base = fns["none (contact, limit only)"]
    rows = []
    for name, v in fns.items():
        rows.append(
            {
                "flag": name,
                "flops_vs_none": v["flops"] / base["flops"],
                "steps_per_s": batch * steps / v["wall"],
                "wall_vs_none": v["wall"] / base["wall"],
                "max_joint_diff_rad": float(np.abs(v["out"] - base["out"]).max()),
            }
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args(argv)
    rows = run(parallel.padded_size(args.batch), args.steps, args.rounds)
    print("| disabled | XLA flops vs none | wall vs none | MJX steps/s | max joint diff (rad) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['flag']} | {r['flops_vs_none']:.3f} "
            f"| {r['wall_vs_none']:.3f} | {r['steps_per_s']:,.0f} | {r['max_joint_diff_rad']:.1e} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
