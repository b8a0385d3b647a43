"""diffrax event location with pendax's solvers: vector states, both kinds of root finder,
and gradients of the event time (optimistix differentiates the root implicitly)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import pendax.solvers as ps

SOLVERS = {"Rodas5P": ps.Rodas5P, "Rodas4": ps.Rodas4, "ROS34PW2": ps.ROS34PW2}
ROOT_FINDERS = {
    "newton": lambda: optx.Newton(1e-5, 1e-5, optx.rms_norm),
    "bisection": lambda: optx.Bisection(1e-10, 1e-10),
}


def _event_time(solver, root_finder, scale=1.0, t1=jnp.inf, adjoint=None):
    """y' = -y, y0 = scale (2, ..., 11): max(y) reaches 1 at t = ln(11 scale)."""
    y0 = scale * jnp.arange(2.0, 12.0)
    event = diffrax.Event(lambda t, y, args, **kw: jnp.max(y - 1.0), root_finder)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: -y), solver, 0.0, t1, 0.1, y0, event=event,
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8), throw=False,
        max_steps=10_000, adjoint=adjoint or diffrax.RecursiveCheckpointAdjoint(),
    )  # fmt: skip
    return sol.ts[-1], sol.result


CASES = [
    pytest.param(
        name, finder,
        marks=pytest.mark.xfail(
            strict=True,
            reason="open defect: Rodas5P + Newton stalls after one iterate at t = 2.39498 "
            "('maximum number of steps ... in the nonlinear solver') when jitted; exact under "
            "jax.disable_jit, and with a jax.debug.print in the event function",
        ),
    ) if (name, finder) == ("Rodas5P", "newton") else (name, finder)
    for name in sorted(SOLVERS) for finder in sorted(ROOT_FINDERS)
]  # fmt: skip


@pytest.mark.parametrize("name, finder", CASES)
def test_event_located_with_vector_state(name, finder):
    t, result = jax.jit(lambda: _event_time(SOLVERS[name](), ROOT_FINDERS[finder]()))()
    assert result == diffrax.RESULTS.event_occurred
    # the root is that of the dense output, accurate to ~rtol (measured ≤ 3e-9 here)
    assert abs(float(t) - np.log(11.0)) < 3e-8


@pytest.mark.parametrize("finder", sorted(ROOT_FINDERS))
@pytest.mark.parametrize("name", ["Rodas5P", "Rodas4"])
def test_event_time_gradient(name, finder):
    """d t_event / d scale = 1/scale for t_event = ln(11 scale), reverse and forward mode."""
    solver, rf = SOLVERS[name](), ROOT_FINDERS[finder]()

    def te(s, adjoint=None):
        return _event_time(solver, rf, s, t1=10.0, adjoint=adjoint)[0]

    g = jax.grad(te)(1.3)
    _, jv = jax.jvp(lambda s: te(s, diffrax.ForwardMode()), (1.3,), (1.0,))
    assert float(g) == pytest.approx(1.0 / 1.3, rel=1e-6)
    assert float(jv) == pytest.approx(1.0 / 1.3, rel=1e-6)
