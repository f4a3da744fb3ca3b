"""Shared fixtures. Numerics tests run in float64 through the ``x64`` fixture; solver
tests run in JAX's default float32, as users do."""

import jax
import pytest


@pytest.fixture(scope="session", autouse=True)
def shared_compilation_cache(tmp_path_factory):
    """Many tests run the CLI as subprocesses that compile the same programs: they share JAX's
    persistent compilation cache in a fresh folder, so only the first pays each compilation
    (the sweeps of tests/test_sweep.py: 150 s against 234 s without). The test process itself
    read its JAX settings at import and is not affected."""
    with pytest.MonkeyPatch.context() as mp:  # restores the environment afterwards
        mp.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path_factory.mktemp("jax_cache")))
        yield


@pytest.fixture
def x64():
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)
