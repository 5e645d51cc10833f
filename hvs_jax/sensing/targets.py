"""What each sensor segments for each target (paper Sec. 2.2, Fig. 6): static, host-side."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hvs_jax.workcell import Workcell

# target -> (mocap body, geoms the EtoH colour segmentation keeps, geoms the EinH keeps)
SEGMENTED = {
    "ball": ("target_ball", ("ball",), ("ball",)),
    # The print on the board's front; the board ('bullseye_back') is not segmented, so a camera
    # behind the target sees no target pixels (a printed target is one-sided). The stereo
    # segments the red centre, as it does the hand's palm circle (Sec. 3.5, "for better
    # localization in EinH"): the whole 15 cm print overflows its vertical field in the final
    # approach, the centre stays inside it (docs/fidelity.md F-3.3-einh-view).
    "bullseye": ("target_bullseye", ("bullseye", "bullseye_centre_mark"), ("bullseye_centre_mark",)),
    "face": ("target_face", ("mouth",), ("mouth",)),
    # Pink glove for the Kinects, the blue palm circle for the stereo (paper Sec. 3.5).
    "hand": ("target_hand", ("palm", "fingers", "thumb", "palm_circle"), ("palm_circle",)),
}
# Rays per Kinect frame for each target (`sim.kinect_rays` = 0): of 16, 32, 48, 64, 96, 128, 256
# and 384 in the symmetric pattern (camera.symmetric_sunflower), the fewest that keep the
# target's noise-free centroid scatter near 2 mm from every Kinect (benchmarks/centroid_scatter.py,
# 256 frames, every noise off): ball 0.03 mm at 16, disc 1.95 mm at 64, mouth 1.77 mm at 32, glove
# 1.85 mm at 384 (4.7 mm at 128, 2.6 mm at 256). The glove is not symmetric about its aim: its
# fingers and thumb are what the rays must find (docs/fidelity.md F-2.2-point-cloud).
KINECT_RAYS = {"ball": 16, "bullseye": 64, "face": 32, "hand": 384}
GLOSSY = {"ball": True, "bullseye": False, "face": False, "hand": False}  # paper Sec. 3.2


@dataclass(frozen=True, eq=False)
class TargetSpec:
    """A target's segmented regions as geom ids, and the sphere that bounds them (body frame)."""

    name: str
    body: int
    mocap: int
    aim_site: int
    etoh_geoms: np.ndarray
    einh_geoms: np.ndarray
    etoh_centre_body_m: np.ndarray  # (3,) centre of the bounding sphere, body frame
    etoh_radius_m: float
    einh_centre_body_m: np.ndarray
    einh_radius_m: float
    glossy: bool


def _bounding_sphere(m, geoms) -> tuple[np.ndarray, float]:
    pos = m.geom_pos[geoms]
    centre = pos.mean(axis=0)
    radius = max(float(np.linalg.norm(p - centre) + r) for p, r in zip(pos, m.geom_rbound[geoms]))
    return centre, radius


def target_spec(wc: Workcell, name: str) -> TargetSpec:
    """The TargetSpec of 'ball', 'bullseye', 'face' or 'hand'."""
    if name not in SEGMENTED:
        raise ValueError(f"unknown target {name!r} (known: {', '.join(SEGMENTED)})")
    m = wc.mj_model
    body_name, etoh, einh = SEGMENTED[name]
    body = m.body(body_name).id
    e_ids = np.array([m.geom(g).id for g in etoh], np.int32)
    i_ids = np.array([m.geom(g).id for g in einh], np.int32)
    ec, er = _bounding_sphere(m, e_ids)
    ic, ir = _bounding_sphere(m, i_ids)
    return TargetSpec(
        name=name,
        body=body,
        mocap=int(m.body_mocapid[body]),
        aim_site=wc.ids.target_sites[body_name],
        etoh_geoms=e_ids,
        einh_geoms=i_ids,
        etoh_centre_body_m=ec,
        etoh_radius_m=er,
        einh_centre_body_m=ic,
        einh_radius_m=ir,
        glossy=GLOSSY[name],
    )
