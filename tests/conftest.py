"""Test configuration: float64 (through `import pendax`) and strict dtype promotion, as in
diffrax's own tests, so that no implicit promotion hides in pendax."""

import os
import shutil
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")

# One fresh compilation cache per test session, shared by the xdist workers, the CLI
# subprocesses and the notebook kernels (they inherit the environment): a program the suite
# runs in several processes compiles once. Fresh, so a test that times a compile times one.
_OWN_CACHE = "PENDAX_SUITE_CACHE" not in os.environ
if _OWN_CACHE:  # the first process of the session (the xdist controller, or the only one)
    os.environ["PENDAX_SUITE_CACHE"] = tempfile.mkdtemp(prefix="pendax-suite-xla-")
os.environ["PENDAX_CACHE_DIR"] = os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[
    "PENDAX_SUITE_CACHE"
]
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
os.environ.pop("PENDAX_NO_CACHE", None)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from helpers import random_pendulum  # noqa: E402,F401  (kept importable from conftest)

import pendax  # noqa: E402,F401  (enables x64)

jax.config.update("jax_numpy_dtype_promotion", "strict")


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["PENDAX_SUITE_CACHE"], ignore_errors=True)


@pytest.fixture
def rng():
    return np.random.default_rng(20150801)


assert jax.config.jax_enable_x64
