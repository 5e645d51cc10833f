"""Shared fixtures. hvs_jax is imported first: it sets XLA_FLAGS before jax starts."""

import hvs_jax  # noqa: F401  (must precede any jax import)
import pytest

from hvs_jax import workcell


@pytest.fixture(scope="session")
def wc():
    """The default workcell, compiled once for the whole session."""
    return workcell.load()
