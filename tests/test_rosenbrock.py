"""Tests for the Rosenbrock (Rodas) solvers in `pendax._solver`."""

import dataclasses
from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import counting_lu, counting_vector_field, slow_after
from scipy.integrate import solve_ivp

import pendax  # noqa: F401  (enables float64)
from pendax._solver import ROS34PW2, Rodas4, Rodas5P, rosenbrock_stats
from pendax._solver.rosenbrock import AbstractRosenbrock


def _solve(solver, f, y0, t1, *, dt0=None, rtol=None, atol=None, ts=None, args=None, **kw):
    controller = (
        diffrax.ConstantStepSize() if rtol is None else diffrax.PIDController(rtol=rtol, atol=atol)
    )
    state = kw.pop("saveat_state", False)
    saveat = (
        diffrax.SaveAt(ts=ts, solver_state=state)
        if ts is not None
        else diffrax.SaveAt(t1=True, solver_state=state)
    )
    kw.setdefault("max_steps", 100_000)
    return diffrax.diffeqsolve(
        diffrax.ODETerm(f), solver, 0.0, t1, dt0, y0, args,
        stepsize_controller=controller, saveat=saveat, **kw,
    )  # fmt: skip


def _slope(dts, errs):
    return np.polyfit(np.log(dts), np.log(errs), 1)[0]


# Non-stiff nonlinear problem with a closed-form solution: r' = r(1 - r^2), theta' = 1.
def _cycle(t, y, args):
    r2 = y[0] ** 2 + y[1] ** 2
    return jnp.stack([-y[1] + y[0] * (1 - r2), y[0] + y[1] * (1 - r2)])


def _cycle_exact(t, r0=0.5):
    t = np.asarray(t)
    r = 1 / np.sqrt(1 + (1 / r0**2 - 1) * np.exp(-2 * t))
    return np.stack([r * np.cos(t), r * np.sin(t)], axis=-1)


_CYCLE_Y0 = jnp.array([0.5, 0.0])


@pytest.mark.parametrize(
    "solver, order, dts",
    [
        (Rodas5P(), 5, [0.15, 0.075, 0.0375, 0.01875]),
        (Rodas4(), 4, [0.15, 0.075, 0.0375, 0.01875]),
    ],
)
def test_convergence_order(solver, order, dts):
    T = 3.0
    errs = []
    for dt in dts:
        sol = _solve(solver, _cycle, _CYCLE_Y0, T, dt0=jnp.asarray(dt), max_steps=200)
        errs.append(float(jnp.max(jnp.abs(sol.ys[-1] - _cycle_exact(T)))))
    # a slope bound must stay under 0.5 to tell order p from p ± 1 (measured |slope - p|:
    # 0.03 Rodas5P, 0.18 Rodas4; local: 0.23, 0.006)
    assert abs(_slope(dts, errs) - order) < 0.3, errs
    # Embedded error estimate of a single step: local order = embedded order + 1.
    hs = np.array([0.04, 0.02, 0.01, 0.005])
    step = jax.jit(
        lambda h: solver.step(diffrax.ODETerm(_cycle), 0.0, h, _CYCLE_Y0, None, None, False)[1]
    )
    est = [float(jnp.max(jnp.abs(step(jnp.asarray(h))))) for h in hs]
    assert abs(_slope(hs, est) - order) < 0.3, est
    assert solver.order(None) == order and solver.error_order(None) == order


class _Rodas5PNoDt(AbstractRosenbrock):
    """Rodas5P with the ∂f/∂t coefficients zeroed: must be caught by the test below."""

    tableau: ClassVar = dataclasses.replace(Rodas5P.tableau, d=0 * Rodas5P.tableau.d)


def _forced(t, y, args):
    return -50.0 * (y - jnp.cos(t))


def _forced_exact(t):  # y(0) = 0
    return 50 / 2501 * (50 * np.cos(t) + np.sin(t) - 50 * np.exp(-50 * t))


def _forced_errors(solver, dts, T=1.0):
    errs = []
    for dt in dts:
        sol = _solve(solver, _forced, jnp.array([0.0]), T, dt0=jnp.asarray(dt), max_steps=200)
        errs.append(float(jnp.abs(sol.ys[-1, 0] - _forced_exact(T))))
    return np.array(errs)


def test_non_autonomous():
    dts = [0.1, 0.05, 0.025, 0.0125]
    errs = _forced_errors(Rodas5P(), dts)
    # Mildly stiff (h*lambda = -5 .. -0.6): some order reduction, but still ~order 5.
    assert _slope(dts, errs) > 4.3, errs  # measured 4.77
    assert errs[-1] < 5e-12, errs  # measured 6.9e-13
    # Negative control: dropping the h*d_i*df/dt term gives an O(h^2) method (measured error
    # 9.6e-5, 1.4e8 times the right one's).
    bad = _forced_errors(_Rodas5PNoDt(), dts[-1:])
    assert bad[-1] > 1e7 * errs[-1]


def _rober(t, y, args):
    k1, k2, k3 = args
    y1, y2, y3 = y[0], y[1], y[2]
    return jnp.stack([-k1 * y1 + k2 * y2 * y3, k1 * y1 - k2 * y2 * y3 - k3 * y2**2, k3 * y2**2])


_ROBER_ARGS = (0.04, 1e4, 3e7)


@pytest.mark.parametrize("solver", slow_after(1, [Rodas5P(), Rodas4()]))
def test_robertson_and_dense_output(solver):
    ts = np.concatenate([[0.0], np.logspace(-6, 5, 23)])

    ref = solve_ivp(
        lambda t, y: [
            -0.04 * y[0] + 1e4 * y[1] * y[2],
            0.04 * y[0] - 1e4 * y[1] * y[2] - 3e7 * y[1] ** 2,
            3e7 * y[1] ** 2,
        ],
        (0.0, 1e5), [1.0, 0.0, 0.0], method="Radau", rtol=1e-12, atol=1e-16, t_eval=ts,
    ).y.T  # fmt: skip
    rtol, atol = 1e-8, 1e-12
    # counted on the host (tests/helpers.py): the same solve, plus a callback per evaluation
    rober, counts = counting_vector_field(_rober)
    solver = type(solver)(linear_solver=counting_lu(counts))
    sol = _solve(solver, rober, jnp.array([1.0, 0.0, 0.0]), 1e5, rtol=rtol, atol=atol,
                 ts=jnp.asarray(ts), args=_ROBER_ARGS)  # fmt: skip
    assert diffrax.is_successful(sol.result)
    ys = np.asarray(sol.ys)
    # Final value: relative error within a band of the requested tolerance (measured 0.65
    # rtol for Rodas5P, 0.023 rtol for Rodas4).
    relerr = np.abs(ys[-1] - ref[-1]) / np.abs(ref[-1])
    assert np.all(relerr < {Rodas5P: 5, Rodas4: 0.2}[type(solver)] * rtol), relerr
    # Dense output at 24 log-spaced times (most fall strictly inside steps); measured 2.6
    # (Rodas5P), 1.1 (Rodas4).
    err = np.abs(ys - ref) / (atol + rtol * np.abs(ref))
    assert np.max(err) < 25, np.max(err)
    # y1 + y2 + y3 = 1 is linear, kept by the method up to round-off (measured 5.3e-15): a
    # factor of 20 left
    np.testing.assert_allclose(ys.sum(axis=1), 1.0, rtol=0, atol=1e-13)
    st = rosenbrock_stats(solver, sol)
    assert int(st["steps"]) == int(sol.stats["num_steps"]) < 1000
    assert int(st["steps_accepted"]) + int(st["steps_rejected"]) == int(st["steps"])
    assert int(st["steps_rejected"]) > 0  # so that rejected steps' work is counted too
    # The counters against what ran (rejected steps included): factorisations, Jacobian
    # passes (each with its ∂f/∂t at the same point, whose primal is the step's first stage)
    # and plain evaluations. Nothing else runs: with dt0=None diffrax 0.7.2 makes no
    # `solver.func` calls (its initial-step routine sees a wrapped term, not an ODETerm, and
    # starts with 0.01), so all of `f` is stages 2..s. Measured: 234 steps (8 rejected) for
    # Rodas5P, 553 (7) for Rodas4; a count off by one stage per step is off by ~230.
    jax.effects_barrier()
    assert counts["lu"] == int(st["lu_factorisations"]), (counts, st)
    assert counts["dy"] == counts["dt"] == int(st["jacobian_evaluations"]), (counts, st)
    assert counts["dtdy"] == 0
    assert counts["f"] + counts["dt"] == int(st["rhs_evaluations"]), (counts, st)


def test_counting_vector_field_counts_by_hand():
    """The host-side counter of tests/helpers.py counts one per evaluation that runs: a jitted
    call once, a JVP once (as its kind), a `jacfwd` once (not once per tangent), a vmapped call
    once; and inside `diffeqsolve` with constant steps, exactly the work the tableau implies:
    per step s - 1 plain stage evaluations, one ∂f/∂t pass and one Jacobian pass at (t0, y0)
    (whose primal is stage 1), one LU."""
    f, counts = counting_vector_field(_cycle)
    y = _CYCLE_Y0

    def took(**expected):
        jax.effects_barrier()
        got = {k: v for k, v in counts.items() if v}
        counts.update(dict.fromkeys(counts, 0))
        assert got == expected, got

    jax.jit(f)(0.0, y, None)
    took(f=1)
    jax.jvp(lambda t: f(t, y, None), (0.3,), (1.0,))
    took(dt=1)
    jax.jit(jax.jacfwd(lambda y: f(0.3, y, None)))(y)
    took(dy=1)
    jax.vmap(lambda y: f(0.0, y, None))(jnp.ones((5, 2)))
    took(f=1)
    for cls, s in ((Rodas5P, 8), (Rodas4, 6)):
        solver = cls(linear_solver=counting_lu(counts))
        sol = _solve(solver, f, y, 1.0, dt0=jnp.asarray(0.25))
        st = rosenbrock_stats(solver, sol)
        took(f=4 * (s - 1), dt=4, dy=4, lu=4)
        assert (int(st["rhs_evaluations"]), int(st["jacobian_evaluations"])) == (4 * s, 4)
        assert int(st["lu_factorisations"]) == int(st["steps"]) == 4


@pytest.mark.parametrize("adaptive", [False, True])
def test_w_method_counters_against_a_host_count(adaptive):
    """ROS34PW2's counters (Jacobians kept in the solver state) against the host count: exact
    with constant steps (init: f0, one Jacobian; per step 3 stages + f1; a Jacobian serves
    `max_jacobian_age` = 2 steps, so 5 steps refresh at steps 3 and 5: a refresh one step late
    would make it 1), bracketed by the `_max` counters when steps are rejected (a rejected
    step's refresh is rolled back with its state)."""
    f, counts = counting_vector_field(_forced)
    solver = ROS34PW2(max_jacobian_age=2, linear_solver=counting_lu(counts))
    kw = dict(rtol=1e-6, atol=1e-9) if adaptive else dict(dt0=jnp.asarray(0.2))
    sol = _solve(solver, f, jnp.array([0.0]), 1.0, saveat_state=True, **kw)
    jax.effects_barrier()
    st = rosenbrock_stats(solver, sol)
    steps = int(sol.stats["num_steps"])
    assert counts["lu"] == int(st["lu_factorisations"]) == steps
    assert counts["f"] == 4 * steps + 1 and counts["dt"] == counts["dy"] and not counts["dtdy"]
    jac, jac_max = int(st["jacobian_evaluations"]), int(st["jacobian_evaluations_max"])
    rhs, rhs_max = int(st["rhs_evaluations"]), int(st["rhs_evaluations_max"])
    if not adaptive:
        assert steps == 5 and counts["dy"] == jac == jac_max == 1 + 2, (counts, st)
        assert counts["f"] + counts["dt"] == rhs == rhs_max == 4 * 5 + 1 + 3, (counts, st)
    else:
        assert int(sol.stats["num_rejected_steps"]) > 0
        assert jac <= counts["dy"] <= jac_max, (counts, st)
        assert rhs <= counts["f"] + counts["dt"] <= rhs_max, (counts, st)


def test_van_der_pol_stiff():
    # Stiff scaling of Van der Pol (mu = 1e3, eps = 1/mu^2 = 1e-6), t in [0, 2] (about one
    # period, with two fast relaxation jumps), as in Hairer & Wanner II / the Bari IVP test
    # set "vdpol". Reference digits as published there (the test set lists y2 in units of
    # 1e-3); SciPy Radau at rtol = atol = 1e-12 gives (1.70616773217042, -0.89280970102487).
    eps = 1e-6

    def vdp(t, y, args):
        return jnp.stack([y[1], ((1 - y[0] ** 2) * y[1] - y[0]) / eps])

    ref = np.array([1.706167732170469, -0.8928097010248125])
    rtol = atol = 1e-8
    sol = _solve(Rodas5P(), vdp, jnp.array([2.0, 0.0]), 2.0, rtol=rtol, atol=atol)
    assert diffrax.is_successful(sol.result)
    err = np.abs(np.asarray(sol.ys[-1]) - ref) / (atol + rtol * np.abs(ref))
    assert np.max(err) < 5, err  # measured 0.77
    assert int(sol.stats["num_steps"]) < 3000  # measured 2,090


def test_hires():
    def hires(t, y, args):
        return jnp.stack([
            -1.71 * y[0] + 0.43 * y[1] + 8.32 * y[2] + 0.0007,
            1.71 * y[0] - 8.75 * y[1],
            -10.03 * y[2] + 0.43 * y[3] + 0.035 * y[4],
            8.32 * y[1] + 1.71 * y[2] - 1.12 * y[3],
            -1.745 * y[4] + 0.43 * y[5] + 0.43 * y[6],
            -280 * y[5] * y[7] + 0.69 * y[3] + 1.71 * y[4] - 0.43 * y[5] + 0.69 * y[6],
            280 * y[5] * y[7] - 1.81 * y[6],
            -280 * y[5] * y[7] + 1.81 * y[6],
        ])  # fmt: skip

    # Bari IVP test set `hiressol` (RADAU5, rtol = atol = 1.1e-18 on a Cray C90).
    ref = np.array([
        0.7371312573325668e-3, 0.1442485726316185e-3, 0.5888729740967575e-4,
        0.1175651343283149e-2, 0.2386356198831331e-2, 0.6238968252742796e-2,
        0.2849998395185769e-2, 0.2850001604814231e-2,
    ])  # fmt: skip
    y0 = jnp.array([1.0, 0, 0, 0, 0, 0, 0, 0.0057])
    rtol, atol = 1e-9, 1e-12
    sol = _solve(Rodas5P(), hires, y0, 321.8122, rtol=rtol, atol=atol)
    assert diffrax.is_successful(sol.result)
    relerr = np.abs(np.asarray(sol.ys[-1]) - ref) / ref
    assert np.max(relerr) < rtol, relerr  # measured 1.3e-10 (0.13 rtol)


def test_dense_output_evaluate():
    rtol = atol = 1e-9
    ts = jnp.linspace(0.0, 4.0, 41)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_cycle), Rodas5P(), 0.0, 4.0, None, _CYCLE_Y0,
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        saveat=diffrax.SaveAt(ts=ts, dense=True),
    )  # fmt: skip
    n_steps = int(sol.stats["num_accepted_steps"])
    # Steps of ~0.03: a linear (or wrong-coefficient) interpolant would be off by ~1e-4.
    assert 20 < n_steps < 300  # measured 114
    # measured 1.9e-9, 2.0e-9, 2.0e-9 (about 2 rtol) below
    exact = _cycle_exact(np.asarray(ts))
    assert np.max(np.abs(np.asarray(sol.ys) - exact)) < 10 * rtol
    tq = jnp.linspace(0.013, 3.99, 97)
    yq = jax.vmap(sol.evaluate)(tq)
    assert np.max(np.abs(np.asarray(yq) - _cycle_exact(np.asarray(tq)))) < 10 * rtol
    # Interpolant ends match the step values (continuity across steps).
    t_knots = np.asarray(sol.interpolation.ts)[1:n_steps]
    left = np.asarray(jax.vmap(lambda t: sol.evaluate(t, left=True))(t_knots))
    assert np.max(np.abs(left - _cycle_exact(t_knots))) < 10 * rtol


def test_pytree_state_and_vmap():
    # State as a PyTree; batch over y0 and args; must equal per-sample solves.
    def f(t, y, args):
        k = args
        yy = jnp.concatenate([y["a"], y["b"][None]])
        return {"a": _rober(t, yy, (k, 1e4, 3e7))[:2], "b": _rober(t, yy, (k, 1e4, 3e7))[2]}

    def solve(y0, k):
        return _solve(Rodas5P(), f, y0, 100.0, rtol=1e-8, atol=1e-12, args=k,
                      ts=jnp.array([1e-3, 1.0, 100.0])).ys  # fmt: skip

    y0s = {"a": jnp.array([[1.0, 0.0], [0.9, 1e-6], [0.5, 0.0]]), "b": jnp.array([0.0, 0.1, 0.5])}
    ks = jnp.array([0.04, 0.03, 0.06])
    batched = jax.jit(jax.vmap(solve))(y0s, ks)
    solve_j = jax.jit(solve)
    # measured: bitwise equal; the bound leaves round-off room (batched vs unbatched LAPACK)
    for i in range(3):
        yi = jax.tree_util.tree_map(lambda x, i=i: x[i], y0s)
        single = solve_j(yi, ks[i])
        for key in ("a", "b"):
            np.testing.assert_allclose(batched[key][i], single[key], rtol=1e-12, atol=1e-20)


def test_gradient_vs_finite_differences():
    # Stiff Robertson to t = 40: loss depends on all states; grad w.r.t. (k1, k3) and y0.
    def loss(params, y0):
        k1, k3 = params
        sol = _solve(Rodas5P(), _rober, y0, 40.0, rtol=1e-11, atol=1e-15,
                     args=(k1, 1e4, k3))  # fmt: skip
        y = sol.ys[-1]
        return y[0] + 1e4 * y[1] + 0.3 * y[2] ** 2

    params = jnp.array([0.04, 3e7])
    y0 = jnp.array([1.0, 0.0, 0.0])
    g_p, g_y = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, y0)
    # measured against the central differences: 4.7e-9, 2.4e-8 (k1, k3), 1.2e-9 (y0). The
    # bounds leave a factor: a difference quotient of adaptive solves at rtol 1e-11 carries
    # noise up to ~1e-11 |loss| / (2h) (~1e-6 relative here) where the ± h solves take
    # different steps, which round-off can decide.
    loss_j = jax.jit(loss)
    for i in range(2):
        h = 1e-4 * params[i]
        e = jnp.zeros(2).at[i].set(h)
        fd = (loss_j(params + e, y0) - loss_j(params - e, y0)) / (2 * h)
        np.testing.assert_allclose(g_p[i], fd, rtol=1e-5)
    h = 1e-5
    e = jnp.array([h, 0.0, 0.0])
    fd = (loss_j(params, y0 + e) - loss_j(params, y0 - e)) / (2 * h)
    np.testing.assert_allclose(g_y[0], fd, rtol=1e-5)


def test_stage_solve_derivative_is_implicit():
    """A stage solve x = W⁻¹r is differentiated as dx = W⁻¹(dr - dW x) on W's factors, not
    through the LU (jaxlib 0.12's CPU triangular solves of a matrix made a gradient of the
    coupled tuning objective 60x its forward run); forward and reverse mode agree with
    `jnp.linalg.solve`, and a NaN cotangent propagates as NaN instead of raising."""
    rng = np.random.default_rng(0)
    w = jnp.asarray(np.eye(6) * 3 + rng.normal(size=(6, 6)))
    r, dw, dr = (jnp.asarray(rng.normal(size=s)) for s in ((6,), (6, 6), (6,)))

    def step_solve(w, r):
        return Rodas5P()._solver_for(w, r)(r)

    def reference(w, r):
        return jnp.linalg.solve(w, r)

    x, dx = jax.jvp(step_solve, (w, r), (dw, dr))
    x_ref, dx_ref = jax.jvp(reference, (w, r), (dw, dr))
    # measured: all four comparisons bitwise equal (the same getrf/getrs); round-off room left
    np.testing.assert_allclose(x, x_ref, rtol=1e-13)
    np.testing.assert_allclose(dx, dx_ref, rtol=1e-12)
    gw, gr = jax.grad(lambda w, r: step_solve(w, r) @ dr, argnums=(0, 1))(w, r)
    gw_ref, gr_ref = jax.grad(lambda w, r: reference(w, r) @ dr, argnums=(0, 1))(w, r)
    np.testing.assert_allclose(gw, gw_ref, rtol=1e-12)
    np.testing.assert_allclose(gr, gr_ref, rtol=1e-12)
    jaxpr = str(jax.make_jaxpr(lambda w, r: jax.jvp(step_solve, (w, r), (dw, dr)))(w, r))
    # one factorisation, not differentiated (its JVP would solve with matrix right sides)
    assert jaxpr.count("= lu ") == 1 and "f64[6,6] = triangular_solve" not in jaxpr
    g_nan = jax.grad(lambda r: step_solve(w, r) @ jnp.full(6, jnp.nan))(r)
    assert np.isnan(np.asarray(g_nan)).all()


def test_max_steps_no_throw():
    sol = _solve(Rodas5P(), _rober, jnp.array([1.0, 0.0, 0.0]), 1e5, rtol=1e-8, atol=1e-12,
                 args=_ROBER_ARGS, max_steps=5, throw=False)  # fmt: skip
    assert not diffrax.is_successful(sol.result)
    assert sol.result == diffrax.RESULTS.max_steps_reached


def test_singular_linear_system_is_reported():
    # y' = lam*y with h*lam = 1/gamma makes I/gamma - h*J exactly singular.
    g = Rodas5P.tableau.gamma
    lam = 1.0 / (g * 0.5)

    def f(t, y, args):
        return lam * y

    sol = _solve(Rodas5P(), f, jnp.array([1.0, 2.0]), 1.0, dt0=0.5, throw=False)
    assert not diffrax.is_successful(sol.result)
    assert sol.result == diffrax.RESULTS.singular
    # With adaptive steps the bad step is rejected and the solve recovers.
    sol = _solve(Rodas5P(), f, jnp.array([1.0, 2.0]), 1.0, dt0=0.5, rtol=1e-6, atol=1e-9)
    assert diffrax.is_successful(sol.result)
    # measured 1.6e-6 (the error of the growing solution at rtol 1e-6)
    np.testing.assert_allclose(sol.ys[-1], np.exp(lam) * np.array([1.0, 2.0]), rtol=1.5e-5)


@pytest.mark.slow  # compiles for 13-39 s (measured): not in `make test-fast`
def test_scanned_stages_give_the_unrolled_steps_in_the_paper_setting():
    """The stages in one `lax.scan` (how Rodas5P runs) against the same stages written out one
    by one (`benchmarks._unrolled_stages`, the readable route): one step of case (i)'s closed
    loop from 4 random states agrees to round-off (measured: y1 to 1.3e-15 of |y1|, the error
    estimate to 1e-15 of the step |y1 - y0|), and the whole 25 s run through A = 0 takes the
    same accepted and rejected steps with θ within 1e-11 rad (measured 2.6e-13) and V within
    1e-9 relative (measured 5e-11, at V ≈ 1e-11 V0)."""
    import pendax as px
    from benchmarks._unrolled_stages import UnrolledRodas5P

    case = px.paper_case("i")
    term = diffrax.ODETerm(px.NominalLoop(case.p, case.controller))
    rng = np.random.default_rng(0)
    step = jax.jit(lambda s, y: s.step(term, 0.0, 1e-2, y, None, None, False)[:2])
    for _ in range(4):
        y = (jnp.asarray(case.theta0 + 0.3 * rng.standard_normal(10)),
             jnp.asarray(rng.standard_normal(10)))  # fmt: skip
        (y1, err), (y1_ref, err_ref) = step(Rodas5P(), y), step(UnrolledRodas5P(), y)
        y1, y1_ref = np.concatenate(y1), np.concatenate(y1_ref)
        err, err_ref = np.concatenate(err), np.concatenate(err_ref)
        assert np.max(np.abs(y1 - y1_ref)) <= 1e-14 * np.max(np.abs(y1_ref))
        dy = np.max(np.abs(y1_ref - np.concatenate(y)))
        assert np.max(np.abs(err - err_ref)) <= 1e-14 * dy
    a = px.simulate(case.p, case.controller, case.theta0, t1=25.0)
    b = px.simulate(case.p, case.controller, case.theta0, t1=25.0, solver=UnrolledRodas5P())
    for k in ("steps", "steps_rejected"):
        assert int(a.stats[k]) == int(b.stats[k]), k
    assert np.max(np.abs(np.asarray(a.theta) - np.asarray(b.theta))) <= 1e-11
    assert np.max(np.abs(np.asarray(a.V) / np.asarray(b.V) - 1)) <= 1e-9
