"""How coarse can the physics step be? Tip path accuracy and speed against a 0.5 ms reference.

The loop executes each planned segment (Sec. 2.3-2.4) by MJX position servos tracking the
joint reference `trajectory.sample(segment, t)`, updated at the UR CB3's 125 Hz
(`physics.execute`, the loop's execute stage). This script runs that execution, open loop,
for a batch of segments planned from the home pose to random joint goals under the UR10's
velocity and acceleration limits, at physics steps that divide the 8 ms control period (the
reference is then the same at every step size, so the difference is the integration's
alone) and, as a second block, with the reference updated at every physics step (the
pre-125 Hz behaviour) at steps up to 20 ms. It compares the tool-tip path with the 0.5 ms
run of the same block, sampled every 40 ms over the horizon:

    python benchmarks/physics_step.py --out runs/physics_step   # table to stdout + JSON

Speed is the batched MJX rollout's simulated robot-seconds per wall-second at each step,
measured in the same process, best of 3.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import hvs_jax  # noqa: F401  (XLA flags before jax starts)
from hvs_jax import config as config_lib
from hvs_jax import kinematics, parallel, physics, workcell
from hvs_jax.bench import best_time
from hvs_jax.planner import trajectory

REFERENCE_DT_S = 0.0005
CONTROL_STEPS_S = (0.0005, 0.001, 0.002, 0.004, 0.008)  # each divides the 8 ms control period
PER_STEP_STEPS_S = (0.0005, 0.001, 0.002, 0.004, 0.005, 0.01, 0.02)  # reference at every step
SAMPLE_EVERY_S = 0.04  # compare tip positions every 40 ms (a multiple of every step above)
HORIZON_S = 2.0


def workcell_at(dt_s: float, control_125_hz: bool = True):
    """The default workcell at physics step dt_s. The open-loop study has no tick, so the tick is
    rounded to a whole number of steps (0.096 s at 8 ms) only to satisfy the config's check;
    without the 125 Hz reference the control period is the step."""
    cfg = config_lib.load(None)
    return workcell.load(
        config_lib.replace(
            cfg,
            {
                "sim.timestep_s": dt_s,
                "sim.control_dt_s": cfg.sim.control_dt_s if control_125_hz else dt_s,
                "sim.tick_s": dt_s * max(1, round(cfg.sim.tick_s / dt_s)),
            },
        )
    )


def segments(wc, n: int, seed: int) -> trajectory.Segment:
    """n segments from home to home + U(-0.6, 0.6) rad per joint, timed under the arm's limits."""
    rng = np.random.default_rng(seed)
    q0 = np.broadcast_to(wc.home_q, (n, 6)).astype(np.float32)
    q1 = (q0 + rng.uniform(-0.6, 0.6, (n, 6))).astype(np.float32)
    v, a = trajectory.limits_from_config(wc.config)
    return jax.vmap(lambda s, g: trajectory.plan_segment(s, g, v, a))(jnp.asarray(q0), jnp.asarray(q1))


def tip_path_fn(wc, horizon_s: float, control_every: int):
    """jit: segments -> tip positions (n_samples, B, 3) every SAMPLE_EVERY_S, servoing in MJX."""
    dt = wc.config.sim.timestep_s
    per_sample = int(round(SAMPLE_EVERY_S / dt))
    n_samples = int(round(horizon_s / SAMPLE_EVERY_S))

    def one(seg):
        def sample(c, k):
            t0 = k * per_sample * dt
            c = physics.execute(wc, seg, t0, c[0], c[1], per_sample, control_every, k * per_sample)
            return c, kinematics.tip_pose(wc, c[0])[0]

        _, tips = jax.lax.scan(sample, (seg.q_start, jnp.zeros(6)), jnp.arange(n_samples))
        return tips

    return jax.jit(jax.vmap(one, out_axes=1))


def study(batch: int, seed: int, horizon_s: float, progress=lambda m: print(m, flush=True)) -> dict:
    batch = parallel.padded_size(batch)
    rows = []
    for reference, steps_s in (("125 Hz", CONTROL_STEPS_S), ("every step", PER_STEP_STEPS_S)):
        rows += _block(batch, seed, horizon_s, reference, steps_s, progress)
    durations = np.asarray(segments(workcell_at(REFERENCE_DT_S), batch, seed).duration_s)
    return {
        "rows": rows,
        "batch": batch,
        "seed": seed,
        "horizon_s": horizon_s,
        "reference_dt_ms": REFERENCE_DT_S * 1e3,
        "segment_duration_s": {
            "min": float(durations.min()),
            "median": float(np.median(durations)),
            "max": float(durations.max()),
        },
    }


def _block(batch, seed, horizon_s, reference, steps_s, progress) -> list[dict]:
    rows, ref = [], None
    for dt in sorted(steps_s):
        wc = workcell_at(dt, reference == "125 Hz")
        seg = parallel.shard_batch(segments(wc, batch, seed))
        control_every = int(round(wc.config.sim.control_dt_s / dt)) if reference == "125 Hz" else 1
        f = tip_path_fn(wc, horizon_s, control_every)
        tips = np.asarray(jax.block_until_ready(f(seg)))
        wall = best_time(lambda f=f, seg=seg: jax.block_until_ready(f(seg)))
        if not np.all(np.isfinite(tips)):
            err_max = err_rms = float("inf")
        elif ref is None:
            ref, err_max, err_rms = tips, 0.0, 0.0
        else:
            e = np.linalg.norm(tips - ref, axis=-1)
            err_max, err_rms = float(e.max()), float(np.sqrt(np.mean(e**2)))
        row = {
            "reference": reference,
            "timestep_ms": dt * 1e3,
            "steps_per_tick": 0.1 / dt,
            "tip_error_max_mm": err_max * 1e3,
            "tip_error_rms_mm": err_rms * 1e3,
            "robot_s_per_wall_s": batch * horizon_s / wall,
            "stable": bool(np.all(np.isfinite(tips)) and err_max < 0.05),
        }
        rows.append(row)
        progress(
            f"{reference:10s} dt {dt * 1e3:5.2f} ms: tip error max {row['tip_error_max_mm']:8.3f} mm, rms "
            f"{row['tip_error_rms_mm']:7.3f} mm, {row['robot_s_per_wall_s']:8.1f} robot-s/wall-s"
        )
    return rows


def markdown(res: dict) -> str:
    lines = [
        "| servo reference | step (ms) | steps per 0.1 s tick | tip error max (mm) | tip error RMS (mm) "
        "| robot-s per wall-s |",
        "|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lines.append(
            f"| {r['reference']} | {r['timestep_ms']:g} | {r['steps_per_tick']:g} | {r['tip_error_max_mm']:.3f} | "
            f"{r['tip_error_rms_mm']:.3f} | {r['robot_s_per_wall_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/physics_step"))
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--horizon-s", type=float, default=HORIZON_S)
    args = ap.parse_args(argv)
    res = study(args.batch, args.seed, args.horizon_s)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "physics_step.json").write_text(json.dumps(res, indent=2) + "\n")
    (args.out / "physics_step.md").write_text(markdown(res))
    print(markdown(res), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
