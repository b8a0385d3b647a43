"""Test configuration: float64 (through `import pendax`) and strict dtype promotion, as in
diffrax's own tests, so that no implicit promotion hides in pendax."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from helpers import random_pendulum  # noqa: E402,F401  (kept importable from conftest)

import pendax  # noqa: E402,F401  (enables x64)

jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def rng():
    return np.random.default_rng(20150801)


assert jax.config.jax_enable_x64
