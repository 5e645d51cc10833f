"""Shared fixtures. hvs_jax is imported first: it sets XLA_FLAGS before jax starts."""

import sys
from pathlib import Path

import pytest

import hvs_jax  # noqa: F401  (must precede any jax import)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout: benchmarks/ for the references

from hvs_jax import workcell


@pytest.fixture(scope="session")
def wc():
    """The default workcell, compiled once for the whole session."""
    return workcell.load()


# A tiny sweep (tests/test_sweep.py, test_sweep_store.py): 2 x 2 settings x 12 bulls-eye cases = 48
# rollouts of 6 s, kinematic, in 3 chunks of 16 -- one compiled shape for the whole session.
TINY_SWEEP = """
[sweep]
experiments = ["bullseye"]
modes = ["hybrid"]
seeds = [0]
chunk = 16
config = "base.toml"
[grid]
"goal.alpha" = [0.6, 0.9]
"master.hysteresis_m" = [0.02, 0.08]
"""
TINY_BASE = '[experiment]\nhorizon_s = 6.0\n[planner]\nexecution = "kinematic"\nplanning = "parallel"\n'


@pytest.fixture(scope="session")
def sweep_spec_path(tmp_path_factory):
    """The tiny sweep's file (its base config beside it)."""
    d = tmp_path_factory.mktemp("sweep")
    (d / "base.toml").write_text(TINY_BASE)
    (d / "s.toml").write_text(TINY_SWEEP)
    return d / "s.toml"


@pytest.fixture(scope="session")
def sweep_one_shot(sweep_spec_path, tmp_path_factory):
    """The tiny sweep run uninterrupted: (its --out folder, its summary)."""
    from hvs_jax import sweep

    out = tmp_path_factory.mktemp("one_shot")
    summary = sweep.run(sweep.load_spec(sweep_spec_path), out)
    return out, summary


# The files that take longest, longest first (cold compilation cache, 2 cores, measured
# 2026-12-18 with a per-test compile log: test_enum_values ~3 min, test_physics, test_tune and
# test_parallel ~2 min each, down to ~20 s), collected first: pytest-xdist (`--dist loadfile`
# with `--no-loadscope-reorder`, pyproject.toml) hands files to the workers in collection order,
# so a long file collected last would keep one worker busy while the other has nothing left to
# do. (Without --no-loadscope-reorder xdist orders the files by their number of tests instead.)
SLOW_FILES_FIRST = (
    "test_enum_values.py",
    "test_rate.py",  # ~3 min cold with the lead's loop program (2026-12-22, 2 shared cores)
    "test_physics.py",
    "test_tune.py",
    "test_parallel.py",
    "test_tracking.py",
    "test_sweep_store.py",
    "test_dask_sweep.py",
    "test_loop.py",
    "test_dask_executor.py",
    "test_batching.py",
    "test_readme.py",
    "test_experiments.py",
    "test_relax.py",
    "test_kinematics.py",
    "test_chain.py",
    "test_sweep.py",
    "test_paper_figs.py",
    "test_cartesian.py",
    "test_trajectory.py",
    "test_estimators.py",
    "test_raycast.py",
    "test_probe.py",
    "test_signals.py",
    "test_rays.py",
    "test_protocols.py",
    "test_wiring.py",
)


def pytest_collection_modifyitems(session, config, items):
    missing = [name for name in SLOW_FILES_FIRST if not (Path(__file__).parent / name).is_file()]
    if missing:  # a renamed file would silently fall to the end of the order
        raise pytest.UsageError(f"tests/conftest.py SLOW_FILES_FIRST names files that do not exist: {missing}")
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
