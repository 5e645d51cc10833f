"""The ray bundles (sim.kinect_rays, sim.stereo_rays, targets.KINECT_RAYS; docs/fidelity.md
F-2.2-point-cloud).

Each bundle is a centrally symmetric sunflower, so that a region symmetric about its aim is
sampled without scatter. By default each target gets its own Kinect count: the fewest that
keep its noise-free centroid scatter near 2 mm (benchmarks/centroid_scatter.py). The glove,
the one target not symmetric about its aim, needs 384; at 16 it scatters ~20 mm.
"""

import numpy as np
import pytest

from benchmarks import centroid_scatter
from hvs_jax import config as config_lib
from hvs_jax import workcell
from hvs_jax.sensing import camera, sense, targets

FRAMES = 64
# 64 frames estimate an RMS scatter within ~10 % (chi with 3 x 64 degrees of freedom): the
# targets' own counts give 0.03-1.95 mm over 256 frames, so 2.5 mm bounds each.
OWN_COUNT_MAX_MM = 2.5
GLOVE_16_MIN_MM = 8.0  # 17-22 mm at 16 rays: why the glove has 384
STEREO_MAX_MM = 0.5  # 0-0.3 mm at the stereo's 16


def test_symmetric_pattern_pairs_each_point_with_its_reflection():
    for n in (16, 17, 384):
        pts = camera.symmetric_sunflower(n)
        assert pts.shape == (n, 2) and np.all(np.linalg.norm(pts, axis=1) <= 1.0)
        # Every point's reflection is in the pattern: the pattern is its own negative.
        flipped = {tuple(np.round(-p, 6) + 0.0) for p in pts}
        assert flipped == {tuple(np.round(p, 6) + 0.0) for p in pts}
        assert np.allclose(pts.mean(axis=0), 0.0, atol=1e-7)


def test_ray_counts_come_from_the_target_or_the_config(wc):
    assert wc.config.sim.kinect_rays == 0
    for name, count in targets.KINECT_RAYS.items():
        s = sense.sensing_setup(wc, name)
        assert s.pattern.shape == (count, 2) and s.edge_mask.shape == (count,)
        assert s.stereo_pattern.shape == (wc.config.sim.stereo_rays, 2)
    other = workcell.load(config_lib.replace(config_lib.Config(), {"sim.kinect_rays": 24, "sim.stereo_rays": 40}))
    s = sense.sensing_setup(other, "hand")
    assert s.pattern.shape == (24, 2) and s.stereo_pattern.shape == (40, 2)
    s = sense.sensing_setup(other, "ball", rays_per_camera=16)  # one count for every camera
    assert s.pattern.shape == (16, 2) and s.stereo_pattern.shape == (16, 2)


@pytest.mark.parametrize("target", sorted(targets.KINECT_RAYS))
def test_each_target_scatters_near_2mm_at_its_own_count(wc, target):
    got = centroid_scatter.measure(wc, target, targets.KINECT_RAYS[target], FRAMES)
    assert got["kinect_max_mm"] <= OWN_COUNT_MAX_MM


def test_glove_scatters_at_16_rays(wc):
    assert centroid_scatter.measure(wc, "hand", 16, FRAMES)["kinect_max_mm"] >= GLOVE_16_MIN_MM


@pytest.mark.parametrize("target", sorted(targets.KINECT_RAYS))
def test_stereo_scatter_at_its_default(wc, target):
    got = centroid_scatter.measure(wc, target, wc.config.sim.stereo_rays, FRAMES)
    assert got["stereo_mm"] <= STEREO_MAX_MM
