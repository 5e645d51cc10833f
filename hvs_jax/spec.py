"""Sweep and tune files: the one parser of their sections and values (`hvs sweep`, `hvs tune`).

A spec file is TOML: named sections of known keys, a `config` key naming the base config
(relative to the file's folder) and a [grid] of dotted config keys -> lists of values.
Every check raises one `ConfigError` naming the key; values of config keys are checked by
`config.replace`, exactly as a config file's.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

from hvs_jax import config as config_lib
from hvs_jax.config import ConfigError

SEED_MAX = 2**32  # seeds are numpy / jax PRNG seeds: 0 <= seed < 2^32
MAX_SETTINGS = 1 << 16  # settings of one sweep (grid combinations or random samples)


def read(path: str | Path, what: str, sections) -> dict:
    """The spec file as a dict; a section not in `sections` is a ConfigError."""
    t = config_lib.read_toml(path, what)
    for k in t:
        if k not in sections:
            raise ConfigError(f"unknown {what} section '{k}' (known: {', '.join(sorted(sections))})")
    return t


def check_table(table, name: str, allowed=None) -> dict:
    """A spec file's section `name` as a dict, its keys all in `allowed` (None: any); else ConfigError."""
    if not isinstance(table, dict):
        raise ConfigError(f"'{name}' must be a table ([{name}])")
    for k in table:
        if allowed is not None and k not in allowed:
            raise ConfigError(f"unknown key '{name}.{k}' (known: {', '.join(sorted(allowed))})")
    return table


def base_config(table: dict, spec_path: str | Path, sets=()) -> config_lib.Config:
    """The config a spec's `config` key names (None: the defaults), with `--set` items applied."""
    return config_lib.with_sets(config_lib.load_named(table.get("config"), spec_path), sets)


def grid_settings(grid: dict, max_settings: int = MAX_SETTINGS) -> list[dict]:
    """Every combination of a [grid] section's values (dotted key -> list), in file order; a
    grid of more than `max_settings` combinations (the product of its lengths) is a ConfigError."""
    keys = list(grid)
    for k in keys:
        if not isinstance(grid[k], list) or not grid[k]:
            raise ConfigError(f"grid.{k} must be a non-empty list of values")
    n = math.prod(len(grid[k]) for k in keys)
    if n > max_settings:
        lengths = " x ".join(str(len(grid[k])) for k in keys)
        raise ConfigError(f"the grid has {lengths} = {n} settings, more than {max_settings}: split it into sweeps")
    return [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]


def number(table, key, default, lo=None, hi=None, section="tune") -> float:
    """table[key] (or default) as a float in [lo, hi]."""
    v = table.get(key, default)
    try:
        return config_lib.check_number(f"{section}.{key}", v, lo, hi)
    except ConfigError as e:  # spec keys are not config keys: name them plainly
        raise ConfigError(str(e).replace("config key ", "", 1).replace("'", "", 2)) from None


def flag(table, key, section="tune") -> bool:
    v = table[key]
    if not isinstance(v, bool):
        raise ConfigError(f"{section}.{key} must be true or false")
    return v


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def integer(table, key, default, lo: int, hi: int, section="tune") -> int:
    """table[key] (or default) as an integer in [lo, hi]."""
    v = table.get(key, default)
    if not _is_int(v) or not lo <= v <= hi:
        raise ConfigError(f"{section}.{key} must be an integer in [{lo}, {hi}]")
    return v


def integers(table, key, default, lo: int, hi: int, what: str, section="tune") -> tuple:
    """table[key] (or default) as a non-empty tuple of integers in [lo, hi)."""
    v = table.get(key, default)
    if not isinstance(v, list) or not v or not all(_is_int(x) and lo <= x < hi for x in v):
        raise ConfigError(f"{section}.{key} must be a non-empty list of {what} in [{lo}, {hi})")
    _no_repeats(v, f"{section}.{key}")
    return tuple(v)


def _no_repeats(values, where: str) -> None:
    """ConfigError naming the first value listed twice (a rollout or a setting would run twice)."""
    seen = set()
    for x in values:
        if x in seen:
            raise ConfigError(f"{where} lists {x!r} twice: list each value once")
        seen.add(x)


def choices(table, key, default, allowed, section: str, what: str = "value") -> tuple:
    """table[key] (or default): a list of names, each one of `allowed`."""
    v = table.get(key, default)
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{section}.{key} must be a non-empty list")
    for x in v:
        if not isinstance(x, str) or x not in allowed:
            raise ConfigError(f"{section}.{key}: unknown {what} {x!r} (known: {', '.join(allowed)})")
    _no_repeats(v, f"{section}.{key}")
    return tuple(v)
