"""Helpers shared by the tests (import as `from helpers import ...`)."""

import numpy as np

import pendax


def rel_err(a, b) -> float:
    """max |a - b| / max |b| (0/0 counted against 1e-300): the relative error used throughout."""
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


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
