import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import pendax  # noqa: E402,F401  (enables x64)


@pytest.fixture
def rng():
    return np.random.default_rng(20150801)


def random_pendulum(rng, n, damped=False):
    """A pendulum with random, physically valid parameters (never the paper's)."""
    return pendax.Pendulum(
        m=rng.uniform(0.5, 5.0, n),
        J=rng.uniform(0.01, 0.5, n),
        l=rng.uniform(0.2, 1.5, n),
        b=rng.uniform(0.1, 1.2, n),
        psi=rng.uniform(-np.pi, np.pi, n),
        c_hat=rng.uniform(0.0, 0.5, n) if damped else 0.0,
        d_hat=rng.uniform(0.0, 0.1, n) if damped else 0.0,
        g=rng.uniform(1.0, 20.0),
    )


assert jax.config.jax_enable_x64
