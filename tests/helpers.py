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


def polygon_pendulum(c_hat=0.0, d_hat=0.0) -> pendax.Pendulum:
    """A 4-body pendulum of mixed polygons, never the paper's: a steel rectangle, a steel
    triangle hinged at two corners, an aluminium L-body hinged at its other arm and mirrored,
    and an irregular aluminium quadrilateral (every body its own m, J, l, b, psi)."""
    bodies = [
        pendax.polygon_body(
            [[0, -0.025], [0.6, -0.025], [0.6, 0.025], [0, 0.025]], [0, 0], [0.6, 0], 0.02, 7850
        ),
        pendax.polygon_body([[0, 0], [0.5, -0.1], [0.4, 0.2]], [0, 0], [0.5, -0.1], 0.01, 7850),
        pendax.l_body(upper_hinge="b", mirror=True, density=2700.0),
        pendax.polygon_body(
            [[0, -0.05], [0.4, -0.12], [0.45, 0.1], [0.1, 0.08]], [0, 0], [0.42, 0], 0.01, 2700
        ),
    ]
    return pendax.Pendulum.from_bodies(bodies, c_hat=c_hat, d_hat=d_hat)
