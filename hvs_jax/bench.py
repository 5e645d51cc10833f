"""`hvs bench`: throughput and compile-time ratios, measured side by side in one run.

Each throughput is the best of a few repeats, and each ratio compares two measurements taken
in the same process on the same model and batch, since these machines are shared and
noisy: where two things are timed in turn round after round, the ratio is the median over
rounds of the two timings of one round (`paired_ratio`). Later stages of the project add
their own entries to the same summary.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hvs_jax import _env, _lock, kinematics, parallel, physics
from hvs_jax import workcell as workcell_lib
from hvs_jax._files import write_summary

PACKAGES = (
    "jax",
    "jaxlib",
    "mujoco",
    "mujoco-core",
    "mujoco-mjx",
    "optax",
    "numpy",
    "rerun-sdk",
    "matplotlib",
    "torch",
    "pytorch-kinematics",
)
PK_MODULES = ("torch", "pytorch_kinematics")  # the [test] extra: hvs_jax.pk_reference's rows need them


def pytorch_kinematics_missing() -> str | None:
    """None if the pytorch-kinematics oracle can run, else the note `hvs bench` prints."""
    import importlib.util

    rows = "the pytorch-kinematics rows (kinematics_vs_pytorch_kinematics, ik_vs_pytorch_kinematics) are skipped"
    missing = [m for m in PK_MODULES if importlib.util.find_spec(m) is None]
    if missing:
        return f"{' and '.join(missing)} not installed (the [test] extra): {rows}"
    return None


def versions() -> dict:
    return {"python": platform.python_version(), **{p: _lock.installed(p) for p in PACKAGES}}


def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = None
    try:
        mem_gib = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": _env.cpu_cores(),
        "memory_gib": mem_gib,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def best_time(fn, repeats: int = 3) -> float:
    """Best wall time of `fn()` (which must block until its work is done)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _physics_inputs(wc, batch: int, steps: int, seed: int):
    rng = np.random.default_rng(seed)
    q0 = np.broadcast_to(wc.home_q, (batch, 6)).astype(np.float32)
    # A step of up to 0.2 rad on every joint: the servos move, so the solver does real work.
    target = q0 + rng.uniform(-0.2, 0.2, (batch, 6)).astype(np.float32)
    q_ref = np.broadcast_to(target, (steps, batch, 6)).astype(np.float32)
    return q0, q_ref


def sharded_rollout_fn(wc):
    """jit of the batched physics rollout, batch sharded over all devices."""
    return jax.jit(lambda q0, q_ref: physics.rollout(wc, q0, q_ref))


def mjx_physics_run(wc, batch: int, steps: int, seed: int):
    """The batched MJX physics rollout, compiled and warm: (run, final_qpos) where run() blocks
    until the batch is done and final_qpos (batch, 6) is what it computes (from the warm-up run)."""
    q0, q_ref = _physics_inputs(wc, batch, steps, seed)
    q0 = parallel.shard_batch(jnp.asarray(q0))
    q_ref = parallel.shard_batch(jnp.asarray(q_ref), axis=1)
    f = sharded_rollout_fn(wc)
    qpos, _ = jax.block_until_ready(f(q0, q_ref))
    return (lambda: jax.block_until_ready(f(q0, q_ref))), np.asarray(qpos)


@contextlib.contextmanager
def native_physics_run(wc, batch: int, steps: int, seed: int):
    """mujoco.rollout on all cores, the model MJX steps (Workcell.physics_mj_model), same initial
    states and references, warm: yields (run, final_qpos), final_qpos (batch, 6) from the warm-up
    run. Its thread pool lives as long as the `with` block."""
    from mujoco import rollout

    m = wc.physics_mj_model
    q0, q_ref = _physics_inputs(wc, batch, steps, seed)
    kind = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros((batch, mujoco.mj_stateSize(m, kind)))
    d = mujoco.MjData(m)
    for i in range(batch):
        d.qpos[:6] = q0[i]
        d.qvel[:] = 0
        mujoco.mj_getState(m, d, state0[i], kind)
    control = np.ascontiguousarray(q_ref.transpose(1, 0, 2), dtype=np.float64)
    nthread = machine()["cores"]
    with rollout.Rollout(nthread=nthread) as r:
        datas = [mujoco.MjData(m) for _ in range(nthread)]
        run = lambda: r.rollout(m, datas, state0, control)  # noqa: E731
        state, _ = run()
        yield run, state[:, -1, 1:7]


def physics_side_by_side(wc, batch: int, steps: int, seed: int, rounds: int = 11) -> dict:
    """MJX against native mujoco.rollout on the same model, batch and references, timed in turn
    round after round (`interleaved_rounds`), so a change in the machine's load falls on both:
    steps/s from the best round of each, their ratio `paired_ratio` (MJX's speed over native's)."""
    run_mjx, mjx_qpos = mjx_physics_run(wc, batch, steps, seed)
    with native_physics_run(wc, batch, steps, seed) as (run_native, native_qpos):
        times = interleaved_rounds({"mjx": run_mjx, "native": run_native}, rounds)
    best = best_of(times)
    return {
        "mjx_steps_per_s": batch * steps / best["mjx"],
        "native_steps_per_s": batch * steps / best["native"],
        "mjx_vs_native": paired_ratio(times, "native", "mjx"),
        "ratio_per_round": [t["native"] / t["mjx"] for t in times],
        "mjx_qpos": mjx_qpos,
        "native_qpos": native_qpos,
    }


def mjx_kinematics_per_s(wc, batch: int, seed: int, repeats: int = 5) -> float:
    lo, hi = wc.joint_limits
    q = np.random.default_rng(seed).uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi), (batch, 6))
    q = parallel.shard_batch(jnp.asarray(q, jnp.float32))
    f = jax.jit(lambda q: kinematics.pose_and_jacobian(wc, q))
    jax.block_until_ready(f(q))
    return batch / best_time(lambda: jax.block_until_ready(f(q)), repeats)


def sensing_per_rollout_s(wc, batch: int, seed: int, repeats: int = 5) -> float:
    """Wall seconds per rollout to sense with all five cameras once (kinematics, rays, fusion)."""
    from hvs_jax.sensing import fusion, kinect, sense, stereo

    s = sense.sensing_setup(wc, "ball")
    kp, sp = kinect.KinectParams.from_config(wc.config), stereo.StereoParams.from_config(wc.config)
    rng = np.random.default_rng(seed)
    q = wc.home_q + rng.normal(0.0, 0.05, (batch, 6)).astype(np.float32)
    tip, rot = kinematics.tip_pose(wc, jnp.asarray(q))
    ball = np.asarray(tip) + 0.08 * np.asarray(rot)[..., 2] + rng.normal(0.0, 0.02, (batch, 3))
    mocap = np.broadcast_to(wc.mocap_pos0, (batch,) + wc.mocap_pos0.shape).copy()
    mocap[:, s.target.mocap] = ball
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)

    def one(q, mocap, key):
        k1, k2, k3 = jax.random.split(key, 3)
        reg = kinect.registration(kp, *kinect.registration_noise(k1))
        he = stereo.hand_eye(sp, *stereo.hand_eye_noise(k1))
        d = sense.scene_kinematics(wc, q, mocap)
        fused, ok = fusion.fuse(sense.sense_kinects(s, kp, reg, d, k2), s.fusion)
        st = sense.sense_stereo(s, sp, he, d, k3)
        return fused, ok, st.position_m, st.detected

    args = parallel.shard_batch((jnp.asarray(q), jnp.asarray(mocap, jnp.float32), keys))
    f = jax.jit(jax.vmap(one))
    jax.block_until_ready(f(*args))
    return best_time(lambda: jax.block_until_ready(f(*args)), repeats) / batch


# The physics setting before issue 14 (500 Hz implicitfast), measured beside the default in the
# same run (`loop_vs_old_step`), and the paper-accurate reference step of docs/physics_step.md,
# at which native mujoco.rollout is the yardstick of `loop_vs_native_rollout`.
# The physics before issue 14: 2 ms steps of mjx.step on the whole workcell.
OLD_SIM = {"sim.timestep_s": 0.002, "sim.integrator": "implicitfast", "sim.physics": "workcell"}
REFERENCE_SIM = {"sim.timestep_s": 0.0005, "sim.integrator": "implicitfast"}
# The ball loop at the glove's Kinect ray count, timed beside the ball's own in the same rounds
# (`loop_384_kinect_rays_vs_default`: what the hand's 384 rays cost; sensing.targets.KINECT_RAYS).
RAYS_384 = {"sim.kinect_rays": 384}


def config_with(overrides: dict | None = None):
    from hvs_jax import config as config_lib

    cfg = config_lib.load(None)
    return config_lib.replace(cfg, overrides) if overrides else cfg


def loop_callable(batch: int, horizon_s: float, seed: int, cfg=None, execution: str | None = None):
    """The full loop (ball touching, Hybrid), jitted and warm: (run, robot_s, task, scenarios), where
    run() blocks until the batch is done. cfg: the config (default: the defaults); execution='kinematic'
    is the loop without its physics (the rest of the tick)."""
    from hvs_jax import loop
    from hvs_jax.experiments import servo

    exp = servo.build("ball", cfg, horizon_s=horizon_s, repeats=-(-batch // 22), seed=seed, execution=execution)
    task = exp.task
    sc = jax.tree.map(lambda x: x[:batch], exp.scenarios)
    p = loop.default_params(task.wc.config)
    f = loop.batched_rollout(task)
    ps = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), p)
    args = parallel.shard_batch((ps, sc))
    jax.block_until_ready(f(*args))
    return (lambda: jax.block_until_ready(f(*args))), batch * task.n_ticks * task.wc.config.sim.tick_s, task, sc


def interleaved_rounds(fns: dict, rounds: int) -> list[dict]:
    """Wall time of each callable per round, the callables timed in turn round after round (a
    shared machine's load then falls on all of them alike), in the dict's order on even rounds
    and the reverse on odd ones (what runs first in a round gains or loses alike)."""
    times = []
    for i in range(rounds):
        order = list(fns) if i % 2 == 0 else list(fns)[::-1]
        times.append({k: best_time(fns[k], 1) for k in order})
    return times


def best_of(times: list[dict]) -> dict:
    """Best (least) time of each key over the rounds of `interleaved_rounds`."""
    return {k: min(t[k] for t in times) for k in times[0]}


def interleaved_best(fns: dict, rounds: int) -> dict:
    """Best wall time of each callable over `interleaved_rounds`."""
    return best_of(interleaved_rounds(fns, rounds))


def paired_ratio(times: list[dict], num: str, den: str) -> float:
    """Median over rounds of times[num] / times[den]: each ratio's two timings are taken in the
    same round, side by side (the best of each can come from different rounds and loads)."""
    return float(np.median([t[num] / t[den] for t in times]))


def loop_throughput(batch: int, horizon_s: float, seed: int, repeats: int = 2, cfg=None) -> dict:
    """The full loop against a physics-only rollout of as many MJX steps (steps_per_tick per tick,
    the loop's execute stage), timed interleaved."""
    run_loop, robot_s, task, sc = loop_callable(batch, horizon_s, seed, cfg)
    steps = task.n_ticks * task.steps_per_tick
    q0 = parallel.shard_batch(sc.q0)
    q_ref = parallel.shard_batch(jnp.broadcast_to(sc.q0, (steps,) + sc.q0.shape), axis=1)
    g = sharded_rollout_fn(task.wc)
    jax.block_until_ready(g(q0, q_ref))
    times = interleaved_rounds({"loop": run_loop, "physics": lambda: jax.block_until_ready(g(q0, q_ref))}, repeats)
    t = best_of(times)
    return {
        "loop_robot_s_per_wall_s": robot_s / t["loop"],
        "loop_vs_physics_only": paired_ratio(times, "loop", "physics"),
        "loop_wall_s": t["loop"],
        "loop_physics_only_wall_s": t["physics"],
        "loop_batch": batch,
        "loop_horizon_s": task.n_ticks * task.wc.config.sim.tick_s,
    }


def _compile_probe_main(batch: int, steps: int) -> None:
    """Run in a fresh process: time lowering + compiling the physics rollout (JSON on stdout)."""
    wc = workcell_lib.load()
    q0, q_ref = _physics_inputs(wc, batch, steps, 0)
    q0 = parallel.shard_batch(jnp.asarray(q0))
    q_ref = parallel.shard_batch(jnp.asarray(q_ref), axis=1)
    f = sharded_rollout_fn(wc)
    t0 = time.perf_counter()
    f.lower(q0, q_ref).compile()
    print(json.dumps({"compile_s": time.perf_counter() - t0}))


def compile_times(batch: int, steps: int) -> tuple[float, float]:
    """Cold (empty persistent cache) and warm (cache filled by the cold run) compile times [s]."""
    with tempfile.TemporaryDirectory(prefix="hvs_cache_") as cache:
        env = dict(os.environ, HVS_JAX_CACHE_DIR=cache)
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        code = f"import hvs_jax.bench as b; b._compile_probe_main({batch}, {steps})"
        out = []
        for _ in range(2):
            res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            out.append(json.loads(res.stdout.strip().splitlines()[-1])["compile_s"])
    return out[0], out[1]


def _sim_label(sim) -> str:
    return f"{sim.integrator} {sim.timestep_s * 1e3:g} ms, {sim.physics} model"


def run(
    out_dir: Path,
    seed: int = 0,
    batch: int = 1024,
    steps: int = 200,
    progress=print,
    loop_batch: int = 1024,
    compare_old: bool = True,
) -> dict:
    """Run every benchmark and write out_dir/summary.json; returns the summary.

    batch, steps: the physics rollouts (MJX vs mujoco.rollout); loop_batch: the loop's rollouts
    (also the batch of native mujoco.rollout at the reference step); compare_old: also time the
    loop at OLD_SIM in the same run (`loop_vs_old_step`)."""
    from hvs_jax import config as config_lib

    wc = workcell_lib.load()
    sim = wc.config.sim
    batch = parallel.padded_size(batch)
    progress(f"physics: MJX vs mujoco.rollout, {batch} rollouts x {steps} steps of {_sim_label(sim)}")
    phys = physics_side_by_side(wc, batch, steps, seed)
    mjx_sps, native_sps = phys["mjx_steps_per_s"], phys["native_steps_per_s"]
    rounds = ", ".join(f"{r:.2f}" for r in phys["ratio_per_round"])
    progress(f"  MJX {mjx_sps:,.0f} steps/s, native {native_sps:,.0f} steps/s; MJX / native per round: {rounds}")

    loop_batch = parallel.padded_size(loop_batch)
    wc_ref = workcell_lib.load(config_with(REFERENCE_SIM))
    ref_steps = max(1, round(steps * sim.timestep_s / wc_ref.config.sim.timestep_s))
    progress(f"native mujoco.rollout at the reference step ({_sim_label(wc_ref.config.sim)}), {loop_batch} rollouts")
    with native_physics_run(wc_ref, loop_batch, ref_steps, seed) as (run_ref, _):
        native_ref_sps = loop_batch * ref_steps / best_time(run_ref, 3)
    native_ref_robot_s = native_ref_sps * wc_ref.config.sim.timestep_s
    progress(f"  {native_ref_sps:,.0f} steps/s = {native_ref_robot_s:.1f} robot-s per wall-s")

    tick_steps = physics.steps_per_tick(wc.config.sim)
    progress(f"sensing: five cameras once vs {tick_steps} physics steps (one {wc.config.sim.tick_s} s tick)")
    sense_s = sensing_per_rollout_s(wc, batch, seed)
    physics_tick_s = tick_steps / mjx_sps
    progress(f"  sensing {sense_s * 1e6:.1f} us, physics tick {physics_tick_s * 1e6:.1f} us per rollout")

    kin_batch = parallel.padded_size(4096)
    progress(f"kinematics + Jacobian: MJX vs pytorch-kinematics, batch {kin_batch}")
    mjx_kps = mjx_kinematics_per_s(wc, kin_batch, seed)
    pk_kps, ik_stats, notes = None, {}, []
    pk_note = pytorch_kinematics_missing()
    if pk_note:
        notes.append(pk_note)
        progress(f"  MJX {mjx_kps:,.0f} /s; {pk_note}")
    else:
        from hvs_jax import pk_reference as ref

        pk_kps = ref.pk_throughput(wc, batch=kin_batch)
        progress(f"  MJX {mjx_kps:,.0f} /s, pytorch-kinematics {pk_kps:,.0f} /s")
        progress("IK (Eq. 2) against pytorch-kinematics's batched IK, same problems and accuracy")
        ik_stats = ref.ik_throughput(wc, batch=parallel.padded_size(1024), seed=seed, repeats=30)
        progress(
            f"  ours {ik_stats['jax_solves_per_s']:,.0f} /s, pytorch-kinematics {ik_stats['pk_solves_per_s']:,.0f} /s"
        )

    progress(f"loop: ball touching, {loop_batch} rollouts x 2 s ({_sim_label(sim)}), against physics only")
    loop_stats = loop_throughput(loop_batch, 2.0, seed)
    progress(
        f"  {loop_stats['loop_robot_s_per_wall_s']:.1f} robot-s per wall-s, "
        f"{loop_stats['loop_vs_physics_only']:.2f} x physics only"
    )
    cfg_old = config_with(OLD_SIM)
    compare_old = compare_old and any(config_lib.get(cfg_old, k) != config_lib.get(wc.config, k) for k in OLD_SIM)
    cfg_384 = config_with(RAYS_384)
    compare_384 = any(config_lib.get(cfg_384, k) != config_lib.get(wc.config, k) for k in RAYS_384)
    progress(
        "loop beside itself without physics (planner.execution = kinematic: the rest of the tick)"
        + (f" and at the old setting ({_sim_label(cfg_old.sim)})" if compare_old else "")
        + (", and at 384 rays per Kinect (the glove's count)" if compare_384 else "")
        + ", timed in turn"
    )
    runs, robot = {}, {}
    runs["new"], robot["new"], *_ = loop_callable(loop_batch, 2.0, seed)
    runs["kinematic"], robot["kinematic"], *_ = loop_callable(loop_batch, 2.0, seed, execution="kinematic")
    if compare_384:
        runs["rays384"], robot["rays384"], *_ = loop_callable(loop_batch, 2.0, seed, cfg=cfg_384)
    if compare_old:
        runs["old"], robot["old"], *_ = loop_callable(loop_batch, 2.0, seed, cfg=cfg_old)
    times = interleaved_rounds(runs, 5)
    best = best_of(times)
    side = {k: robot[k] / best[k] for k in runs}
    rest_share = paired_ratio(times, "kinematic", "new")
    progress(
        "  "
        + ", ".join(f"{k} {v:.1f}" for k, v in side.items())
        + f" robot-s per wall-s; the rest of the tick {rest_share:.2f} of the loop's time"
    )
    old = {"loop_robot_s_per_wall_s": side["old"], "new_beside_it": side["new"]} if compare_old else None

    progress("compile: cold and warm persistent cache, fresh processes")
    cold, warm = compile_times(batch, steps)
    progress(f"  cold {cold:.2f} s, warm {warm:.2f} s")

    summary = {
        "mjx_vs_native_physics": phys["mjx_vs_native"],
        "kinematics_vs_pytorch_kinematics": (mjx_kps / pk_kps) if pk_kps else None,
        "sensing_vs_physics_tick": sense_s / physics_tick_s,
        "ik_vs_pytorch_kinematics": ik_stats.get("ratio"),
        "loop_robot_s_per_wall_s": loop_stats["loop_robot_s_per_wall_s"],
        "loop_vs_physics_only": loop_stats["loop_vs_physics_only"],
        "loop_vs_native_rollout": loop_stats["loop_robot_s_per_wall_s"] / native_ref_robot_s,
        "loop_vs_old_step": (robot["new"] / robot["old"] * paired_ratio(times, "old", "new")) if old else None,
        "loop_vs_native_rollout_same_step": loop_stats["loop_robot_s_per_wall_s"] / (native_sps * sim.timestep_s),
        "loop_rest_of_tick_share": rest_share,
        # Wall time of the loop at 384 rays per Kinect over the same loop at its default count, paired rounds.
        "loop_384_kinect_rays_vs_default": paired_ratio(times, "rays384", "new") if compare_384 else None,
        "loop_384_kinect_rays_robot_s_per_wall_s": side.get("rays384"),
        "kinect_rays": wc.config.sim.kinect_rays,
        "stereo_rays": wc.config.sim.stereo_rays,
        "compile_cold_s": cold,
        "compile_warm_s": warm,
        "mjx_physics_steps_per_s": mjx_sps,
        "native_physics_steps_per_s": native_sps,
        "mjx_vs_native_physics_per_round": phys["ratio_per_round"],
        "physics_final_qpos_max_diff_rad": float(np.max(np.abs(phys["mjx_qpos"] - phys["native_qpos"]))),
        **{k: v for k, v in loop_stats.items() if k not in ("loop_robot_s_per_wall_s", "loop_vs_physics_only")},
        "ik": ik_stats,
        "sensing_per_rollout_us": sense_s * 1e6,
        "physics_tick_per_rollout_us": physics_tick_s * 1e6,
        "tick_s": wc.config.sim.tick_s,
        "timestep_s": sim.timestep_s,
        "integrator": sim.integrator,
        "steps_per_tick": tick_steps,
        "native_reference_timestep_s": wc_ref.config.sim.timestep_s,
        "native_reference_steps_per_s": native_ref_sps,
        "native_reference_robot_s_per_wall_s": native_ref_robot_s,
        "loop_without_physics_robot_s_per_wall_s": side["kinematic"],
        "old_setting": {**OLD_SIM, **(old or {})},
        "mjx_kinematics_jacobian_per_s": mjx_kps,
        "pytorch_kinematics_jacobian_per_s": pk_kps,
        "physics_batch": batch,
        "physics_steps": steps,
        "kinematics_batch": kin_batch,
        "seed": seed,
        "notes": notes,
        "machine": machine(),
        "versions": versions(),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_summary(out_dir / "summary.json", summary)
    return summary
