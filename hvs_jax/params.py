"""Loop parameters: every traced config key as a jax array, and the models derived from them.

`config.py` declares each key's role once (STATIC / TRACED / TUNABLE). This module turns
the traced ones into a pytree with one typed field per key, `Values` (`p.values.goal.alpha`,
`p.values.master.hysteresis_m`, ...): float32 arrays, an enum the int32 index of its value
in the key's choices. A new traced key is one field in `config.py`: it appears here, in
sweeps (which vmap over it) and in the key-walking test without further code.

`LoopParams` stores `values` and nothing else. The parameter structures of the paper's pieces
-- the goal update (Eq. 1), the IK weights (Eq. 2) and the two sensor models -- are properties
derived from `values` where the loop reads them (float32 jax arithmetic, traced or not), so
every public way of setting a key changes what the loop reads (tests/test_config_roles.py walks
every traced key through each). Tunable keys may also be given as traced values (`overrides`)
for `hvs tune`'s gradients.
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
    """Traced parameters of one rollout (a batch of them is a sweep); build with `default_params`.

    The only stored field is `values`, every traced config key once. The structures the loop's
    stages read (the goal update's terms, the IK weights, the two sensor models) are derived from
    it where they are read, in float32 jax arithmetic, so setting a key through any public way
    (`replace_values`, `default_params(cfg, overrides)`, a sweep's batch) changes what the loop
    reads.
    """

    values: Values  # every traced config key

    def replace(self, **kw) -> LoopParams:
        return dataclasses.replace(self, **kw)

    @property
    def goal(self) -> goal_lib.GoalParams:
        """Eq. 1's terms (Sec. 2.3), from goal.* and workspace.*."""
        return goal_lib.GoalParams.from_values(self.values.goal, self.values.workspace)

    @property
    def weights(self) -> ik.IKWeights:
        """Eq. 2's W1, W2, C as 1/scale^2, from planner.w1_m, w2_rad, c_rad (float32)."""
        pl = self.values.planner
        return ik.weights_from_scales(pl.w1_m, pl.w2_rad, pl.c_rad)

    @property
    def kinect(self) -> kinect.KinectParams:
        """The Kinect model's terms (sensing.kinect), from kinect.*."""
        return kinect.KinectParams.from_values(self.values.kinect)

    @property
    def stereo(self) -> stereo.StereoParams:
        """The stereo model's terms (sensing.stereo), from stereo.*."""
        return stereo.StereoParams.from_values(self.values.stereo)

    @property
    def kinect_only(self) -> jax.Array:
        """bool (...): the paper's "Kinect only" mode, the Master never picks EinH (Sec. 3)."""
        return self.values.master.mode == KINECT_ONLY


def default_params(cfg: config_lib.Config, overrides: Mapping[str, jax.Array] | None = None) -> LoopParams:
    """LoopParams from a Config; `overrides` gives tunable keys (dotted) traced values.

    default_params(cfg, {k: v}) equals default_params(config.replace(cfg, {k: v})) leaf by leaf
    (tests/test_config_roles.py).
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
    return LoopParams(values=values)


def with_mode(p: LoopParams, mode: str) -> LoopParams:
    """`p` in Master mode 'hybrid' or 'kinect_only' (master.mode, a traced key)."""
    return replace_values(p, {"master.mode": mode})


def replace_values(p: LoopParams, values: Mapping[str, object]) -> LoopParams:
    """`p` with traced keys (dotted) set to new values: what the loop reads changes with them.

    A value may be a number, a sequence (vector keys), an enum's choice (a string) or a jax
    array (e.g. traced, or batched for a sweep). A static key is refused: it shapes the
    compiled program (config.replace, then a new Task).
    """
    sections = {}
    for key, value in values.items():
        if config_lib.role(key) == config_lib.STATIC:
            raise ConfigError(f"config key '{key}' is static: it is not a loop parameter")
        sec, name = key.split(".")
        sections.setdefault(sec, {})[name] = _leaf(key, value)
    new = {sec: dataclasses.replace(getattr(p.values, sec), **kv) for sec, kv in sections.items()}
    return p.replace(values=dataclasses.replace(p.values, **new))
