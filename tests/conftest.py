"""Shared fixtures. Numerics tests run in float64 through the ``x64`` fixture; solver
tests run in JAX's default float32, as users do."""

import os
import shutil
import tempfile
import time
from pathlib import Path

import jax
import pytest

# One persistent compilation cache for the whole run: the test processes (each xdist worker) and the
# CLI subprocesses they start compile many of the same programs (the interior point, the sweeps' solvers),
# and only the first pays each compilation. A fresh folder per run (xdist's run id, else this process's);
# folders of earlier runs, a day old, are removed.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
CACHE = Path(tempfile.gettempdir()) / f"jaxgrasp-test-cache-{_RUN}"
for _old in CACHE.parent.glob("jaxgrasp-test-cache-*"):
    if _old != CACHE and time.time() - _old.stat().st_mtime > 86400:
        shutil.rmtree(_old, ignore_errors=True)
CACHE.mkdir(exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # as the CLI


@pytest.fixture(scope="session", autouse=True)
def shared_compilation_cache():
    """The CLI subprocesses use the run's cache too (the sweeps of tests/test_sweep.py: 150 s against 234 s
    without)."""
    with pytest.MonkeyPatch.context() as mp:  # restores the environment afterwards
        mp.setenv("JAX_COMPILATION_CACHE_DIR", str(CACHE))
        yield


@pytest.fixture
def x64():
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)


# The files in order of their time on the 2-core CI machine, longest first (`--durations=0`, 2026-12-24:
# 412 s for test_shapes down to 55 s for test_bilevel); files not named run after them in collection order.
# xdist (`--dist loadfile --no-loadscope-reorder`) hands each worker the next file as it frees, so the
# longest going first lets both workers finish together.
_LONGEST_FIRST = ("test_shapes", "test_sweep", "test_notebooks", "test_solvers", "test_ipm", "test_validate",
                  "test_robust", "test_cli", "test_guide", "test_trial", "test_numerics", "test_verify", "test_bilevel")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).stem, len(rank)))  # stable: in-file order kept
