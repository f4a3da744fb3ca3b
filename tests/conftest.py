"""Shared fixtures. Numerics tests run in float64 through the ``x64`` fixture; solver
tests run in JAX's default float32, as users do."""

import jax
import pytest


@pytest.fixture
def x64():
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)
