"""Shared fixtures for the vgbp_jax test suite."""

from __future__ import annotations

import os
import tempfile

# Two host devices for the multi-device tests; set before JAX's backend starts. Programs that do
# not ask for several devices run on the first one, as without the flag.
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    ).strip()

# Compiled programs of the test session go to a cache of its own, not the user's.
os.environ.setdefault("VGBP_CACHE_DIR", tempfile.mkdtemp(prefix="vgbp-test-cache-"))

import jax
import numpy as np
import pytest


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config):
    """Under pytest-xdist (the README's test command) pytest-benchmark cannot time anything and
    warns so in every run: tell it that timing is off (a ``benchmark`` test selected there runs
    its function once, untimed). Before pytest-benchmark's own hook reads the option."""
    if config.getoption("dist", "no") != "no" or os.environ.get("PYTEST_XDIST_WORKER"):
        config.option.benchmark_disable = True


@pytest.fixture
def x64():
    """Compute in float64 inside the test; the global setting is restored afterwards."""
    with jax.enable_x64(True):
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(20140808)


@pytest.fixture(autouse=True)
def _store_of_compiled_programs_per_test():
    """``vgbp run`` in-process turns the store of compiled programs on; keep that to the test (or
    the module whose fixture turned it on), so that other tests trace and compile as they count."""
    from vgbp_jax import executables

    before = executables.enabled()
    yield
    if before is None:
        executables.disable()
    else:
        executables.enable(before)
