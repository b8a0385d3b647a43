import jax.numpy as jnp
import numpy as np
import pytest

import pendax as px

GOOD = dict(m=[1.0, 2.0], J=[0.1, 0.2], l=[1.0, 0.5], b=[0.5, 0.4], psi=[0.1, -0.2])


@pytest.mark.parametrize(
    "field, value",
    [
        ("m", [1.0, -2.0]),
        ("m", [1.0, 0.0]),
        ("J", [0.0, 0.2]),
        ("l", [-1.0, 0.5]),
        ("b", [0.5, 0.0]),
        ("psi", [0.1, np.nan]),
        ("m", [1.0, np.inf]),
        ("l", [1.0, 0.5, 2.0]),
        ("b", [[0.5, 0.4]]),
        ("c_hat", [-0.1, 0.0]),
        ("d_hat", [0.0, 0.0, 0.0]),
        ("g", [9.81, 9.81]),
        ("g", np.nan),
    ],
)
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        px.Pendulum(**{**GOOD, field: value})


def test_empty_pendulum():
    with pytest.raises(ValueError, match="n = 0"):
        px.Pendulum(m=[], J=[], l=[], b=[], psi=[])
    with pytest.raises(ValueError, match="n = 0"):
        px.Pendulum.from_bodies([])


def test_paper_pendulum():
    p = px.paper_pendulum()
    assert p.n == 10 and p.m.dtype == jnp.float64
    np.testing.assert_allclose(p.m, 6.28, rtol=1e-12)
    np.testing.assert_allclose(p.c_hat, 0.01)
    np.testing.assert_allclose(p.d_hat, 0.001)
    assert float(p.g) == 9.81
    assert p.outline.shape == (10, 6, 2)
    pa = px.paper_pendulum(densities=px.PAPER_ACTUAL_DENSITIES)
    np.testing.assert_allclose(pa.m, 0.08 * 0.01 * np.array(px.PAPER_ACTUAL_DENSITIES), rtol=1e-12)
    np.testing.assert_allclose(pa.J / p.J, np.array(px.PAPER_ACTUAL_DENSITIES) / 7850, rtol=1e-12)
    np.testing.assert_array_equal(pa.l, p.l)
    with pytest.raises(ValueError, match="densities"):
        px.paper_pendulum(densities=[7850.0] * 9)
    with pytest.raises(ValueError, match="densities"):
        px.paper_pendulum(3, densities=[7850.0, -1.0, 7850.0])
    with pytest.raises(ValueError, match="n"):
        px.paper_pendulum(0)
