"""How often the item in the gripper hides the palm circle from the stereo in the hand protocol (paper Sec. 3.5).

    python -m benchmarks.palm_occlusion [--seed 0] [--set SECTION.KEY=VALUE ...]

Sec. 3.5: "In some cases depending on the goal approach direction, the palm circle was
occluded in the stereo camera view by the item in the gripper, which prevented switching to
EinH". Each Hybrid rollout of `servo.build("hand")` is traced; per tick a dense bundle of
256 rays from the EinH camera over the palm circle is cast through the task's scene and
through the same scene without `carried_item`. Printed per rollout: ticks at which the
circle is in view (any ray kept without the item), ticks at which the item takes some of
those rays, the largest fraction taken, and ticks at which that drops the segmented pixels
below stereo.min_pixels; the window is from the hand's arrival to the release (or the end).
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from hvs_jax import config as C
from hvs_jax.experiments import servo
from hvs_jax.sensing import camera, detection, raycast, sense, stereo

N_DENSE = 256  # rays over the palm circle's bounding disk (the loop uses 16)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args(argv)
    cfg = C.with_sets(C.Config(), args.set)
    exp = servo.build("hand", cfg, seed=args.seed)
    wc, s = exp.task.wc, exp.task.sensing
    item = wc.mj_model.geom("carried_item").id
    housings = [f"kinect_{i}_body" for i in range(4)]  # as sense.sensing_setup
    no_item = raycast.ray_scene(wc, groups=s.scene.groups, exclude_geoms=housings + ["carried_item"])
    p = stereo.StereoParams.from_config(cfg)
    pattern = jnp.asarray(camera.sunflower(N_DENSE))

    def per_tick(qpos, mocap, mocap_quat):
        d = sense.scene_kinematics(wc, qpos, mocap, mocap_quat)
        cam, R = d.cam_xpos[s.einh_cam], d.cam_xmat[s.einh_cam].reshape(3, 3)
        aim = d.xpos[s.target.body] + d.xmat[s.target.body] @ jnp.asarray(s.target.einh_centre_body_m)
        dirs = camera.bundle_dirs(cam, aim, s.target.einh_radius_m, pattern, 0.0)
        kept, geoms = [], []
        for scene in (s.scene, no_item):
            dist, geom = raycast.cast(scene, d.geom_xpos, d.geom_xmat, cam, dirs)
            k = detection.visible_points(
                dist, geom, s.target.einh_geoms, dirs, cam, R, p.tan_half_h, p.tan_half_v, p.range_min_m, p.range_max_m
            )[2]
            kept.append(k)
            geoms.append(geom)
        rng = jnp.linalg.norm(aim - cam)
        px = lambda k: detection.pixel_count(jnp.sum(k), N_DENSE, s.target.einh_radius_m, rng, p.pixel_sr)  # noqa: E731
        return dict(
            n_free=jnp.sum(kept[1]), n_hidden=jnp.sum(kept[1] & (geoms[0] == item)), px=px(kept[0]), px_free=px(kept[1])
        )

    f = jax.jit(jax.vmap(per_tick))
    tick = cfg.sim.tick_s
    rows = []
    for i, label in enumerate(exp.labels):
        met, tr = servo.trace_rollout(exp, i, "hybrid")
        r = jax.tree.map(np.asarray, f(jnp.asarray(tr.qpos), jnp.asarray(tr.mocap_pos_m), jnp.asarray(tr.mocap_quat)))
        g = int(exp.scenarios.goal_tick[i])
        end = int(round(float(met["time_to_goal_s"]) / tick)) if met["success"] else len(tr.qpos) - 1
        window = slice(g, end + 1)
        in_view, hidden = r["n_free"] > 0, r["n_hidden"] > 0
        lost = (r["px_free"] >= float(p.min_pixels)) & (r["px"] < float(p.min_pixels))
        rows.append(
            dict(
                rollout=label,
                success=bool(met["success"]),
                released=bool(met["released"]),
                einh_ticks=int(met["einh_ticks"]),
                ticks_in_view=int(in_view.sum()),
                ticks_item_hides=int(hidden.sum()),
                ticks_item_hides_in_window=int(hidden[window].sum()),
                max_hidden_fraction=float(np.max(np.where(in_view, r["n_hidden"] / np.maximum(r["n_free"], 1), 0.0))),
                ticks_detection_lost_to_item=int(lost.sum()),
            )
        )
        print(json.dumps(rows[-1]), flush=True)
    n = len(rows)
    print(f"the item hides part of the palm circle in {sum(r['ticks_item_hides'] > 0 for r in rows)} / {n} rollouts")
    print(f"... and the detection is lost to it in {sum(r['ticks_detection_lost_to_item'] > 0 for r in rows)} / {n}")


if __name__ == "__main__":
    main()
