"""diffrax event location with pendax's solvers: vector states, both kinds of root finder,
and gradients of the event time (optimistix differentiates the root implicitly)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import slow_after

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


CASES = [(name, finder) for name in sorted(SOLVERS) for finder in sorted(ROOT_FINDERS)]


@pytest.mark.parametrize("name, finder", slow_after(2, CASES))
def test_event_located_with_vector_state(name, finder):
    # Rodas5P + Newton stalled here under jit (issue 21) until `RosenbrockInterpolation`
    # fenced its value: see `test_max_of_dense_output_has_a_finite_tangent_under_jit`.
    t, result = jax.jit(lambda: _event_time(SOLVERS[name](), ROOT_FINDERS[finder]()))()
    assert result == diffrax.RESULTS.event_occurred
    # the root is that of the dense output, accurate to ~rtol (measured ≤ 3e-9 here)
    assert abs(float(t) - np.log(11.0)) < 3e-8


@pytest.mark.parametrize("finder", sorted(ROOT_FINDERS))
@pytest.mark.parametrize("name", slow_after(1, ["Rodas5P", "Rodas4"]))
def test_event_time_gradient(name, finder):
    """d t_event / d scale = 1/scale for t_event = ln(11 scale), reverse and forward mode."""
    solver, rf = SOLVERS[name](), ROOT_FINDERS[finder]()

    def te(s, adjoint=None):
        return _event_time(solver, rf, s, t1=10.0, adjoint=adjoint)[0]

    g = jax.grad(te)(1.3)
    _, jv = jax.jvp(lambda s: te(s, diffrax.ForwardMode()), (1.3,), (1.0,))
    assert float(g) == pytest.approx(1.0 / 1.3, rel=1e-6)
    assert float(jv) == pytest.approx(1.0 / 1.3, rel=1e-6)


# --- issue 21: the event function's derivative under jit ---------------------------------------
#
# Newton linearises `t -> max(y(t) - 1)` with y(t) the step's dense output. JAX's JVP of
# `jnp.max` picks the maximiser by `operand == max(operand)` (lax `_reduce_chooser_jvp_rule`)
# on an operand that XLA recomputes in a second fusion, and XLA:CPU contracts
# `(1-θ) y0 + θ (...)` into a fused multiply-add on a different product there: where the two
# roundings differ no element matches and the tangent is 0/0 = NaN. lineax's `Diagonal` solve of
# Newton's 1×1 system (a pseudo-inverse) then returns a zero step, "successfully", so Newton
# stays on its iterate until `max_steps`. `RosenbrockInterpolation.evaluate` now computes y(t)
# once (`lax.optimization_barrier`); the upstream mechanism is kept as expected failures below.

# the step the jitted Rodas5P solve of `_event_time` ended in (the root is inside it)
_T0, _T1 = 2.312179316517604, 2.4733187593275296
_GRID = np.linspace(_T0, _T1, 401)  # both ends included


def _step_interpolation(solver):
    term = diffrax.ODETerm(lambda t, y, args: -y)
    y0 = jnp.arange(2.0, 12.0) * np.exp(-_T0)
    t0, t1 = jnp.asarray(_T0), jnp.asarray(_T1)
    state = solver.init(term, t0, t1, y0, None)
    dense_info = jax.jit(lambda: solver.step(term, t0, t1, y0, None, state, False)[2])()
    return solver.interpolation_cls(t0=t0, t1=t1, **dense_info)


def _tangent(f):
    return lambda t: jax.jvp(f, (t,), (jnp.ones_like(t),))


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_max_of_dense_output_has_a_finite_tangent_under_jit(name):
    """The cause of issue 21, directly: the jitted tangent of `max(y(t) - 1)` is the tangent of
    its maximal component at every point of a step, its ends included (on the unfenced
    interpolant it was NaN at 71 of these 401 points for Rodas5P and 75 for Rodas4). Scalar
    calls, not `vmap`: batching changes the fusion (the vmapped version was always finite)."""
    interp = _step_interpolation(SOLVERS[name]())
    of_max = jax.jit(_tangent(lambda t: jnp.max(interp.evaluate(t) - 1.0)))
    of_last = jax.jit(_tangent(lambda t: interp.evaluate(t)[-1] - 1.0))
    got = np.array([[float(x) for x in of_max(jnp.asarray(t))] for t in _GRID])
    want = np.array([[float(x) for x in of_last(jnp.asarray(t))] for t in _GRID])
    assert np.isfinite(got).all(), f"NaN tangents at {np.sum(~np.isfinite(got[:, 1]))} points"
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_dense_output_t_derivative(name):
    """dy/dt of the dense output, jitted and not, against finite differences (central inside
    the step, one-sided second order at its ends) and against each other."""
    interp = _step_interpolation(SOLVERS[name]())
    ev = interp.evaluate
    d_jit = jax.jit(_tangent(ev))
    ts = _GRID[::20]
    h = 1e-6 * (_T1 - _T0)
    for i, t in enumerate(ts):
        y, dy = d_jit(jnp.asarray(t))
        with jax.disable_jit():
            y_e, dy_e = _tangent(ev)(jnp.asarray(t))
        np.testing.assert_allclose(y, y_e, rtol=1e-14)
        np.testing.assert_allclose(dy, dy_e, rtol=1e-12)
        if i == 0:
            fd = (-3 * ev(t) + 4 * ev(t + h) - ev(t + 2 * h)) / (2 * h)
        elif i == len(ts) - 1:
            fd = (3 * ev(t) - 4 * ev(t - h) + ev(t - 2 * h)) / (2 * h)
        else:
            fd = (ev(t + h) - ev(t - h)) / (2 * h)
        np.testing.assert_allclose(dy, fd, rtol=1e-7)


def _unfenced(interp, t):
    """`RosenbrockInterpolation.evaluate` as it was (no optimisation barrier), in plain jnp."""
    th = (t - interp.t0) / (interp.t1 - interp.t0)
    inner = interp.k[-1]
    for j in range(interp.k.shape[0] - 2, -1, -1):
        inner = interp.k[j] + th * inner
    return (1 - th) * interp.y0 + th * (interp.y1 + (1 - th) * inner)


@pytest.mark.xfail(
    strict=False,  # rounding that depends on XLA's fusion and the CPU's FMA: not portable
    reason="upstream (JAX/XLA, issue 21): JAX's JVP of reduce_max compares a recomputed "
    "operand with the max (`operand == ans`); XLA:CPU fuses the polynomial into both and "
    "contracts `(1-θ) y0 + θ (...)` to an FMA on different products, so no element matches "
    "and the tangent is 0/0 = NaN. Fix: a single-pass argmax-based JVP in JAX "
    "(the TODO in `_reduce_chooser_jvp_rule`), or a guard for zero matches",
)
def test_upstream_max_tangent_of_a_recomputed_polynomial():
    interp = _step_interpolation(ps.Rodas5P())
    of_max = jax.jit(_tangent(lambda t: jnp.max(_unfenced(interp, t) - 1.0)))
    bad = [t for t in _GRID if not np.isfinite(float(of_max(jnp.asarray(t))[1]))]
    assert not bad, f"NaN tangents at {len(bad)} of {len(_GRID)} points"


@pytest.mark.xfail(
    strict=True,
    reason="upstream (lineax/optimistix, issue 21): Newton's 1×1 Jacobian is solved by "
    "lineax.Diagonal(well_posed=False), whose pseudo-inverse replaces a NaN diagonal "
    "(`|d| > rcond max|d|` is False) by inf: a zero step with RESULTS.successful, so a NaN "
    "derivative makes Newton stay on its iterate and end with 'maximum number of steps' "
    "instead of failing. Fix: Newton (or Diagonal) should report a non-finite Jacobian/step",
)
def test_upstream_newton_with_nan_derivative_fails_fast():
    @jax.custom_jvp
    def f(t):
        return jnp.cos(t) - 0.5

    @f.defjvp
    def _(primals, tangents):
        return f(primals[0]), jnp.nan * tangents[0]

    sol = jax.jit(
        lambda: optx.root_find(lambda t, _: f(t), ROOT_FINDERS["newton"](), jnp.asarray(1.5),
                               throw=False)
    )()  # fmt: skip
    assert int(sol.stats["num_steps"]) < 10
