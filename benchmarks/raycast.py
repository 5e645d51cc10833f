"""Timing of `raycast.cast` against `mujoco.mjx.ray`, side by side in one run.

    python -m benchmarks.raycast [--batch 1024] [--rays 8 16 32] [--repeats 20]

Both cast the same R-ray bundle per rollout from a camera centre towards the target, over
a batch of rollouts (random arm poses, targets and operator), sharded over every device
(hvs_jax.parallel), interleaved, and report microseconds per ray per rollout: the best wall
time over batch * R, and the best process CPU time over batch * R * devices (steadier
when other jobs share the cores). Agreement of the two on the same rays is printed too.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

import hvs_jax  # noqa: F401  (must precede any jax import)
from hvs_jax import parallel
from hvs_jax import workcell as workcell_lib
from hvs_jax.sensing import raycast


def random_states(wc, n: int, seed: int = 0):
    """mjx Data after kinematics + camlight for `n` random arm poses, targets and operator.

    Arm joints uniform in [-pi, pi]; each target at a random point of the workspace box
    (paper Sec. 2.3) with a random orientation; the operator's torso along +y, its arm
    near the targets. Batched pytree with leading axis n.
    """
    m = wc.mjx_model
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (n, 6)).astype(np.float32)
    body_of = {
        int(wc.mj_model.body_mocapid[b]): b for b in range(wc.mj_model.nbody) if wc.mj_model.body_mocapid[b] >= 0
    }
    mocap_pos = np.stack(
        [np.broadcast_to(wc.mj_model.body_pos[body_of[i]], (n, 3)) for i in range(wc.mj_model.nmocap)], axis=1
    ).copy()
    lo, hi = np.asarray(wc.config.workspace.box_min_m), np.asarray(wc.config.workspace.box_max_m)
    for i in wc.ids.target_mocap.values():
        mocap_pos[:, i] = rng.uniform(lo, hi, (n, 3))
    torso, upper, fore = wc.ids.operator_mocap
    mocap_pos[:, torso] = np.stack([rng.uniform(-0.6, 0.6, n), rng.uniform(1.0, 1.4, n), np.full(n, 0.3)], axis=1)
    mocap_pos[:, upper] = mocap_pos[:, torso] + [0.22, -0.15, 0.15]
    mocap_pos[:, fore] = rng.uniform(lo + [0, 0.3, 0], hi + [0, 0.5, 0], (n, 3))
    quat = rng.normal(size=(n, wc.mj_model.nmocap, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)

    def one(qi, pos, qt):
        d = mjx.make_data(m)
        d = d.replace(qpos=d.qpos.at[:6].set(qi), mocap_pos=pos, mocap_quat=qt)
        d = mjx.kinematics(m, d)
        return mjx.camlight(m, d)

    return jax.jit(jax.vmap(one))(jnp.asarray(q), jnp.asarray(mocap_pos, jnp.float32), jnp.asarray(quat, jnp.float32))


def bundle(origin, aim, n_rays: int, key, spread: float = 0.15):
    """n_rays unit directions from `origin` (..., 3) scattered about the line to `aim`."""
    fwd = aim - origin
    fwd = fwd / jnp.linalg.norm(fwd, axis=-1, keepdims=True)
    noise = spread * jax.random.normal(key, origin.shape[:-1] + (n_rays, 3))
    v = fwd[..., None, :] + noise
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def mjx_cast(wc, scene):
    """The reference: mjx.ray per ray, vmapped over the bundle (same geom filter as `scene`)."""
    m = wc.mjx_model
    mask = scene.geomgroup_mask

    def one(xpos, xmat, origin, dirs):
        d = mjx.make_data(m).replace(geom_xpos=xpos, geom_xmat=xmat)
        return jax.vmap(lambda v: mjx.ray(m, d, origin, v, geomgroup=mask))(dirs)

    return one


def _timed(fns: dict, args, repeats: int) -> dict:
    """Best wall time and best process CPU time of each fn(*args), the fns interleaved."""
    for f in fns.values():
        jax.block_until_ready(f(*args))  # compile
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            jax.block_until_ready(f(*args))
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: (min(wall[k]), min(cpu[k])) for k in fns}


def run(
    batch: int = 1024,
    n_rays: int = 16,
    repeats: int = 20,
    groups=raycast.DEFAULT_GROUPS,
    camera: int = 0,
    seed: int = 0,
) -> dict:
    """Time both casters on the same sharded batch; us per ray = time / (batch * n_rays).

    `*_us_per_ray` is the best wall time; `*_cpu_us_per_ray` the best process CPU time
    divided by the device count, a steadier figure on a shared machine.
    """
    wc = workcell_lib.load()
    scene = raycast.ray_scene(wc, groups=groups)
    n = parallel.padded_size(batch)
    d = random_states(wc, n, seed)
    ball = wc.ids.target_sites["target_ball"]
    origin = d.cam_xpos[:, camera]
    dirs = bundle(origin, d.site_xpos[:, ball], n_rays, jax.random.PRNGKey(seed))
    args = parallel.shard_batch((d.geom_xpos, d.geom_xmat, origin, dirs))
    fns = {
        "raycast": jax.jit(jax.vmap(lambda *a: raycast.cast(scene, *a))),
        "mjx_ray": jax.jit(jax.vmap(mjx_cast(wc, scene))),
    }
    times = _timed(fns, args, repeats)
    (d0, g0), (d1, g1) = (jax.device_get(f(*args)) for f in fns.values())
    per = 1e6 / (n * n_rays)
    ndev = parallel.n_devices()
    out = {
        "batch": n,
        "rays": n_rays,
        "camera": camera,
        "groups": list(scene.groups),
        "geoms_tested": scene.size,
        "devices": [str(x) for x in jax.devices()],
    }
    for k, (wall, cpu) in times.items():
        out[f"{k}_us_per_ray"] = wall * per
        out[f"{k}_cpu_us_per_ray"] = cpu * per / ndev
    out["speedup"] = times["mjx_ray"][0] / times["raycast"][0]
    out["speedup_cpu"] = times["mjx_ray"][1] / times["raycast"][1]
    same = g0 == g1
    out.update(
        {
            "max_abs_dist_diff_m_same_geom": float(np.max(np.abs(d0 - d1)[same], initial=0.0)),
            "geom_id_mismatches": int(np.sum(~same)),
            "hit_fraction": float(np.mean(g1 >= 0)),
            "rays_compared": int(g0.size),
        }
    )
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--rays", type=int, nargs="+", default=[16])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--camera", type=int, default=0, help="camera id (0-3 Kinects, 4 EinH)")
    a = ap.parse_args(argv)
    from hvs_jax import bench  # machine and versions, as `hvs bench` prints them

    results = [run(a.batch, r, a.repeats, camera=a.camera) for r in a.rays]
    print(json.dumps({"machine": bench.machine(), "versions": bench.versions(), "results": results}, indent=2))


if __name__ == "__main__":
    main()
