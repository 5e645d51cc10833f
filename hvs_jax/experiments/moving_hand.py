"""Delivery to a hand that never pauses (beyond the paper): Sec. 3.5's 12 locations, passed through."""

from __future__ import annotations

import numpy as np

from hvs_jax.experiments.common import DOWN, Experiment, Setup, through_points
from hvs_jax.experiments.hand import LOCATIONS_M, PICK_M, RELEASE_M
from hvs_jax.experiments.registry import register


@register("moving_hand", horizon_s=25.0, tool="gripper")
def build(s: Setup) -> Experiment:
    """Sec. 3.5's delivery, "deliver it to the moving hand", with the hand "moving to 12
    different locations" without the pause at each that `hand` gives it (the paper does not say
    whether it paused; beyond the paper).

    12 actions, as in `hand`: the item in the gripper at the pick pose (PICK_M, pointing down),
    the gripper approaching from above and aiming RELEASE_M above the palm. Action i's hand
    leaves location i - 1 at tick 0 and is carried at s.speed_m_s along the Catmull-Rom spline
    through the locations in order (i - 1, i, i + 1, ..., around the 12 and on), never stopping
    within the horizon (`through_points`). The gripper releases once servoing has converged
    (`metrics.release_step`: with planner.velocity_converged = "tracking", the law has followed
    the palm within goal.near_m for planner.velocity_settle_s; the default "still" asks the
    tip to rest, which a moving palm rarely allows); success is the item landing on the palm at
    the release (criterion "deliver"), counted from tick 0.
    """
    n = len(LOCATIONS_M)
    paths = [through_points(np.roll(LOCATIONS_M, 1 - i, axis=0), s.n_ticks, s.tick_s, s.speed_m_s) for i in range(n)]
    starts = np.tile(PICK_M, (n, 1))
    labels = [f"hand through location {i}" for i in range(n)]
    task = s.task("hand", approach="down", standoff_m=RELEASE_M, criterion="deliver")
    return s.experiment(task, starts, DOWN, paths, labels, count_from_arrival=False)
