"""Straw docking on a head that drifts (beyond the paper): Sec. 3.4's face, moving a few cm/s."""

from __future__ import annotations

import numpy as np

from hvs_jax.experiments.common import TOWARD_OPERATOR, Experiment, Setup, smooth_path, still_targets
from hvs_jax.experiments.registry import register
from hvs_jax.experiments.straw import FACES_M, STARTS_M

# Assumed: a seated person's head sways within +-5 cm of where it rests (each axis).
DRIFT_HALF_M = np.array([0.05, 0.05, 0.05], np.float32)


@register("drifting_head", horizon_s=15.0, tool="straw")
def build(s: Setup) -> Experiment:
    """Sec. 3.4's straw docking, "to insert the straw in the mouth (make contact with the
    surface)", with the face no longer still: the paper's face "is not held by the operator"
    and holds still; a person drinking would drift (beyond the paper).

    The 24 cases of `straw` (4 face placements x 6 straw starts, each run s.repeats times), the
    face carried from its placement at s.speed_m_s (a few cm/s: configs/drifting_head.toml)
    along `smooth_path` in a box of +-DRIFT_HALF_M about it, its orientation fixed; success
    (criterion "mouth") counts from tick 0.
    """
    mouth = s.wc.mj_model.site("mouth").pos.astype(np.float32)
    starts, holds, labels = still_targets(s, FACES_M, STARTS_M, "drifting face", aim_m=mouth)
    rest = [hold[0] for hold in holds]  # each case's face placement, in still_targets' order
    paths = [smooth_path(s.rng, f, s.n_ticks, s.tick_s, s.speed_m_s, f - DRIFT_HALF_M, f + DRIFT_HALF_M) for f in rest]
    task = s.task("face", criterion="mouth", operator_holds=False)
    return s.experiment(task, starts, TOWARD_OPERATOR, paths, labels, count_from_arrival=False)
