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
