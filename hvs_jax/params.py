"""Loop parameters: every traced config key as a jax array, and the models derived from them.

`config.py` declares each key's role once (STATIC / TRACED / TUNABLE). This module turns
the traced ones into a pytree with one typed field per key, `Values` (`p.values.goal.alpha`,
`p.values.master.hysteresis_m`, ...): float32 arrays, an enum the int32 index of its value
in the key's choices. A new traced key is one field in `config.py`: it appears here, in
sweeps (which vmap over it) and in the key-walking test without further code.

Beside the values, `LoopParams` holds the parameter structures of the paper's pieces,
derived from the same keys on the host (float64 arithmetic, then float32): the goal update
(Eq. 1), the IK weights (Eq. 2) and the two sensor models. Tunable keys may be given as
traced values (`overrides`); their derivations are written for either.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax.tree_util import register_dataclass

from hvs_jax import config as config_lib
from hvs_jax import goal as goal_lib
from hvs_jax.config import ConfigError
from hvs_jax.planner import ik
from hvs_jax.sensing import kinect, stereo


def _section_class(section: str, names: list[str]):
    cls = dataclasses.make_dataclass(f"{section.capitalize()}Values", [(n, jax.Array) for n in names], frozen=True)
    cls.__doc__ = f"The traced keys of [{section}] (config.py), as jax arrays."
    cls.__module__ = __name__
    return register_dataclass(cls, data_fields=names, meta_fields=[])


def _values_class():
    sections: dict[str, list[str]] = {}
    for key in config_lib.traced_keys():
        sec, name = key.split(".")
        sections.setdefault(sec, []).append(name)
    classes = {sec: _section_class(sec, names) for sec, names in sections.items()}
    cls = dataclasses.make_dataclass("Values", [(sec, c) for sec, c in classes.items()], frozen=True)
    cls.__doc__ = "Every traced config key, by section: float32 arrays (enums: the int32 index of the choice)."
    cls.__module__ = __name__
    return register_dataclass(cls, data_fields=list(classes), meta_fields=[]), classes


Values, SECTION_VALUES = _values_class()


def choice_index(key: str, value: str) -> int:
    """The index of an enum key's value among its choices (its traced encoding)."""
    return config_lib.field_meta(key)["choices"].index(value)


KINECT_ONLY = choice_index("master.mode", "kinect_only")


def _leaf(key: str, value) -> jax.Array:
    choices = config_lib.field_meta(key)["choices"]
    if choices:
        if isinstance(value, str) and value not in choices:
            raise ConfigError(f"config key '{key}' = {value!r} is not one of {', '.join(choices)}")
        return jnp.asarray(choice_index(key, value) if isinstance(value, str) else value, jnp.int32)
    return jnp.asarray(value, jnp.float32)


@register_dataclass
@dataclass(frozen=True)
class LoopParams:
    """Traced parameters of one rollout (a batch of them is a sweep); build with `default_params`."""

    values: Values  # every traced config key
    goal: goal_lib.GoalParams  # Eq. 1 terms, from goal.* and workspace.*
    weights: ik.IKWeights  # Eq. 2 weights, from planner.w1_m, w2_rad, c_rad
    kinect: kinect.KinectParams  # from kinect.*
    stereo: stereo.StereoParams  # from stereo.*

    def replace(self, **kw) -> LoopParams:
        return dataclasses.replace(self, **kw)

    @property
    def kinect_only(self) -> jax.Array:
        """bool (...): the paper's "Kinect only" mode, the Master never picks EinH (Sec. 3)."""
        return self.values.master.mode == KINECT_ONLY


def default_params(cfg: config_lib.Config, overrides: Mapping[str, jax.Array] | None = None) -> LoopParams:
    """LoopParams from a Config; `overrides` gives tunable keys (dotted) traced values.

    default_params(cfg, {k: v}) equals default_params(config.replace(cfg, {k: v})) up to
    float32 rounding of the derivations (tests/test_tune.py).
    """
    overrides = dict(overrides or {})
    for k in overrides:
        if config_lib.role(k) != config_lib.TUNABLE:
            raise ConfigError(f"config key '{k}' is not tunable (tunable: {', '.join(config_lib.tunable_keys())})")

    def get(key):
        return overrides[key] if key in overrides else config_lib.get(cfg, key)

    values = Values(
        **{
            sec: cls(**{f.name: _leaf(f"{sec}.{f.name}", get(f"{sec}.{f.name}")) for f in dataclasses.fields(cls)})
            for sec, cls in SECTION_VALUES.items()
        }
    )
    goal = goal_lib.GoalParams.from_config(cfg).replace(
        alpha=jnp.asarray(get("goal.alpha"), jnp.float32), near_m=jnp.asarray(get("goal.near_m"), jnp.float32)
    )
    weights = ik.weights_from_scales(get("planner.w1_m"), get("planner.w2_rad"), get("planner.c_rad"))
    return LoopParams(
        values=values,
        goal=goal,
        weights=weights,
        kinect=kinect.KinectParams.from_config(cfg),
        stereo=stereo.StereoParams.from_config(cfg),
    )


def with_mode(p: LoopParams, mode: str) -> LoopParams:
    """`p` in Master mode 'hybrid' or 'kinect_only' (master.mode, a traced key)."""
    return replace_values(p, {"master.mode": mode})


def replace_values(p: LoopParams, values: Mapping[str, object]) -> LoopParams:
    """`p` with traced keys (dotted) set in `p.values` only; the derived goal, IK and sensor
    structures are not rebuilt, so use it for keys the loop reads from `values` directly
    (for the others, `default_params(cfg, overrides)`)."""
    sections = {}
    for key, value in values.items():
        if config_lib.role(key) == config_lib.STATIC:
            raise ConfigError(f"config key '{key}' is static: it is not a loop parameter")
        sec, name = key.split(".")
        sections.setdefault(sec, {})[name] = _leaf(key, value)
    new = {sec: dataclasses.replace(getattr(p.values, sec), **kv) for sec, kv in sections.items()}
    return p.replace(values=dataclasses.replace(p.values, **new))
