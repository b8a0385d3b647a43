"""The public `pendax.solvers` namespace: the W-method ROS34PW2 (order conditions, Jacobian reuse
policy and its counters) and diffrax's features with every pendax solver (events, saving,
progress meters, adjoints, vmap, grad through t1, dtypes, complex states)."""

import dataclasses
import re
import warnings
from pathlib import Path
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.linalg
from helpers import slow_after

import pendax.solvers as ps
from pendax.solvers import ROS34PW2, AbstractWMethod, Rodas4, Rodas5P, WState, rosenbrock_stats

SOLVERS = [Rodas5P(), Rodas4(), ROS34PW2()]
IDS = ["Rodas5P", "Rodas4", "ROS34PW2"]
# Rodas4 shares every line of its step with Rodas5P (only the tableau differs): the costliest
# checks (reverse- and forward-mode gradients, all dtypes) run on the two step codes.
TWO, TWO_IDS = [Rodas5P(), ROS34PW2()], ["Rodas5P", "ROS34PW2"]


def _slope(dts, errs):
    return np.polyfit(np.log(dts), np.log(errs), 1)[0]


# --- ROS34PW2: the tableau ------------------------------------------------------------------


def _linear_taylor(tab, L, A, kmax):
    """Taylor coefficients in h of the stage values U_i (n, n) for y' = L y with W built on an
    arbitrary matrix A: (I/γ - hA) U_i = h L (y0 + Σ a_ij U_j) + Σ C_ij U_j, y0 = identity."""
    n, s = L.shape[0], tab.num_stages
    U = np.zeros((kmax + 1, s, n, n))  # U[k, i]: coefficient of h^k
    for k in range(1, kmax + 1):
        for i in range(s):
            inp = np.eye(n) if k == 1 else np.zeros((n, n))
            inp = inp + sum(tab.a[i, j] * U[k - 1, j] for j in range(s))
            r = L @ inp + A @ U[k - 1, i] + sum(tab.C[i, j] * U[k, j] for j in range(i))
            U[k, i] = tab.gamma * r
    return U


def _taylor_errors(tab, L, A, kmax):
    """max |coefficient of h^k - exact| of y1, ŷ1 and the dense output (θ = 0.3, 0.7)."""
    U = _linear_taylor(tab, L, A, kmax)
    out = {"y1": [], "embedded": [], "dense": []}
    for k in range(1, kmax + 1):
        exact = np.linalg.matrix_power(L, k) / np.prod(np.arange(1, k + 1))
        y1 = np.einsum("i,ijk->jk", tab.b, U[k])
        out["y1"].append(np.max(np.abs(y1 - exact)))
        out["embedded"].append(
            np.max(np.abs(y1 - np.einsum("i,ijk->jk", tab.b_error, U[k]) - exact))
        )
        dense = []
        for th in (0.3, 0.7):
            inner = sum(th**m * np.einsum("i,ijk->jk", tab.H[m], U[k]) for m in range(len(tab.H)))
            dense.append(np.max(np.abs(th * y1 + th * (1 - th) * inner - th**k * exact)))
        out["dense"].append(max(dense))
    return {key: np.array(v) for key, v in out.items()}


def test_ros34pw2_tableau_order_conditions():
    # Linear W-order conditions with a random A that does not commute with L: every word in L
    # and A up to h^3 must match exp(hL) for y1, up to h^2 for the embedded method and the
    # dense output. (Nonlinear conditions: the convergence test below.)
    rng = np.random.default_rng(0)
    L, A = rng.normal(size=(2, 4, 4))
    tab = ROS34PW2.tableau
    err = _taylor_errors(tab, L, A, 4)
    assert np.all(err["y1"][:3] < 1e-12), err
    assert np.all(err["embedded"][:2] < 1e-12) and err["embedded"][2] > 1e-3, err
    assert np.all(err["dense"][:2] < 1e-12), err
    assert err["y1"][3] > 1e-3  # order exactly 3
    # With the exact Jacobian (A = L) still order 3, and Rodas5P order 5 ...
    assert np.all(_taylor_errors(tab, L, L, 3)["y1"] < 1e-12)
    assert np.all(_taylor_errors(Rodas5P.tableau, L, L, 5)["y1"] < 1e-9)
    # ... but Rodas5P is no W-method: with A != J it already fails at h^3.
    assert _taylor_errors(Rodas5P.tableau, L, A, 3)["y1"][2] > 1e-3
    # Stiffly accurate (y1 is the last stage input plus U_s) and L-stable: R(∞) = 0.
    np.testing.assert_allclose(tab.b[:-1], tab.a[-1, :-1], atol=1e-14)
    assert tab.b[-1] == 1.0
    z = -1e12
    U = [0.0] * 4
    for i in range(4):  # scalar y' = z y / h, A exact, y0 = 1
        r = z * (1 + sum(tab.a[i, j] * U[j] for j in range(i)))
        U[i] = (r + sum(tab.C[i, j] * U[j] for j in range(i))) / (1 / tab.gamma - z)
    assert abs(1 + tab.b @ np.array(U)) < 1e-9
    assert ROS34PW2().order(None) == 3 and ROS34PW2().error_order(None) == 3


def _stability(tab, z):
    """R(z) of the method with the exact Jacobian: one step of y' = λy, z = hλ, y0 = 1."""
    U = []
    for i in range(tab.num_stages):
        r = z * (1 + sum(tab.a[i, j] * U[j] for j in range(i)))
        U.append((r + sum(tab.C[i, j] * U[j] for j in range(i))) / (1 / tab.gamma - z))
    return 1 + np.asarray(tab.b) @ np.array(U)


def test_rodas5p_tableau_stiffly_accurate_l_stable_with_an_order_4_dense_output():
    """docs/solvers.md: Rodas5P is L-stable, stiffly accurate, with an order-4 dense output (the
    linear order conditions of the interpolant; Rodas4's for comparison: order 3)."""
    tab = Rodas5P.tableau
    # stiffly accurate: y1 is the last stage's input plus U_s
    np.testing.assert_array_equal(tab.b[:-1], tab.a[-1, :-1])
    assert tab.b[-1] == 1.0
    # L-stable: |R(iy)| <= 1 on the imaginary axis (the one pole, 1/γ, is in the right half
    # plane) and R(z) -> 0 as z -> -∞ (measured: |R(iy)| from 1.0 at y = 1e-3 down to 1.3e-7
    # at y = 1e8; R(-1e12) = -1.25e-11)
    ys = np.logspace(-3, 8, 400)
    assert max(abs(_stability(tab, 1j * y)) for y in ys) <= 1.0 + 1e-12
    assert tab.gamma > 0
    assert abs(_stability(tab, -1e12)) < 1e-10  # measured 1.25e-11
    # the dense output: every h^k, k <= 4, exact (measured <= 4.2e-14), h^5 not (6.3e-4)
    rng = np.random.default_rng(0)
    L = rng.normal(size=(4, 4))
    dense = _taylor_errors(tab, L, L, 5)["dense"]
    assert np.all(dense[:4] < 1e-12), dense
    assert dense[4] > 1e-4, dense
    assert _taylor_errors(Rodas4.tableau, L, L, 4)["dense"][3] > 1e-3  # the check can fail


# --- ROS34PW2: convergence with exact, perturbed and frozen Jacobians -------------------------

_E = jnp.array([[0.3, -0.7], [0.5, 0.2]])


class _Perturbed(ROS34PW2):
    """ROS34PW2 refreshing every step, but with J + E: a W-method must not care."""

    @staticmethod
    def _derivatives(f, t0, x0):
        jac, f_t = AbstractWMethod._derivatives(f, t0, x0)
        return jac + _E[: jac.shape[0], : jac.shape[1]], f_t


class _Rodas5PW(AbstractWMethod):
    """Rodas5P's tableau under the W-method driver: a negative control (not a W-method)."""

    tableau: ClassVar = dataclasses.replace(Rodas5P.tableau, w_order=5, w_embedded_order=4)


_FROZEN = dict(max_jacobian_age=10**9, step_ratio=float("inf"), refresh_on_rejection=False)


def _cycle(t, y, args):  # r' = r(1 - r^2), θ' = 1 (plus a t-dependent forcing when args)
    r2 = y[0] ** 2 + y[1] ** 2
    return jnp.stack([-y[1] + y[0] * (1 - r2), y[0] + y[1] * (1 - r2)])


def _cycle_exact(t, r0=0.5):
    r = 1 / np.sqrt(1 + (1 / r0**2 - 1) * np.exp(-2 * np.asarray(t)))
    return np.stack([r * np.cos(t), r * np.sin(t)], axis=-1)


def _forced(t, y, args):  # y' = -2 (y - cos t): non-autonomous, J constant, ∂f/∂t not
    return -2.0 * (y - jnp.cos(t))


def _forced_exact(t):  # y(0) = 0
    return (4 * np.cos(t) + 2 * np.sin(t)) / 5 - 0.8 * np.exp(-2 * t)


def _fixed_errors(solver, f, y0, exact, T, dts):
    @jax.jit
    def final(dt):
        sol = diffrax.diffeqsolve(diffrax.ODETerm(f), solver, 0.0, T, dt, y0, max_steps=1000)
        return sol.ys[-1]

    return np.array([float(jnp.max(jnp.abs(final(dt) - exact(T)))) for dt in dts])


@pytest.mark.parametrize(
    "solver, order",
    [
        (ROS34PW2(max_jacobian_age=1), 3),  # exact Jacobian every step
        (_Perturbed(max_jacobian_age=1), 3),  # a wrong one every step
        (ROS34PW2(**_FROZEN), 3),  # the one of t = 0 throughout
        (_Rodas5PW(**_FROZEN), None),  # control: Rodas5P (order 5) with a stale J is not
    ],
    ids=["exact", "perturbed", "frozen", "rodas5p-frozen"],
)
def test_w_convergence_with_any_jacobian(solver, order):
    dts = np.array([0.05, 0.025, 0.0125, 0.00625])
    errs = _fixed_errors(solver, _cycle, jnp.array([0.5, 0.0]), _cycle_exact, 3.0, dts)
    if order is None:  # (its W-order is 2: the test below can tell a W-method from a ROW one)
        assert _slope(dts, errs) < 2.6, errs
        return
    assert abs(_slope(dts, errs) - order) < 0.3, errs
    if solver.tableau is ROS34PW2.tableau:
        # Non-autonomous: ∂f/∂t is reused (stale) with the Jacobian.
        errs = _fixed_errors(solver, _forced, jnp.array([0.0]), _forced_exact, 2.0, dts)
        assert abs(_slope(dts, errs) - order) < 0.3, errs
        # The embedded estimate of one step is O(h^3) (embedded order 2) for any J.
        term = diffrax.ODETerm(_cycle)
        y0 = jnp.array([0.5, 0.0])
        st = solver.init(term, 0.0, 0.1, y0, None)
        st = dataclasses.replace(st, jac=st.jac + _E)  # a stale Jacobian in the state
        est = jax.jit(lambda h: solver.step(term, 0.0, h, y0, None, st, False)[1])
        hs = np.array([0.02, 0.01, 0.005, 0.0025])
        est = [float(jnp.max(jnp.abs(est(jnp.asarray(h))))) for h in hs]
        assert abs(_slope(hs, est) - 3) < 0.3, est


# --- ROS34PW2: the reuse policy ---------------------------------------------------------------


def _policy_step(solver, state, h, made_jump=False):
    term = diffrax.ODETerm(_cycle)
    return solver.step(term, 1.0, 1.0 + h, jnp.array([0.5, 0.1]), None, state, made_jump)[3]


def test_w_refresh_policy():
    term = diffrax.ODETerm(_cycle)
    y0 = jnp.array([0.5, 0.1])
    s = ROS34PW2(max_jacobian_age=3, step_ratio=2.0)
    st0 = s.init(term, 1.0, 1.1, y0, None)
    assert isinstance(st0, WState) and int(st0.age) == 0 and int(st0.num_jacobians) == 1
    aged = dataclasses.replace(
        st0, age=jnp.array(1), h_jac=jnp.asarray(0.1), h_prev=jnp.asarray(0.1)
    )

    def refreshed(state, h, solver=s, made_jump=False):
        new = _policy_step(solver, state, h, made_jump)
        did = int(new.num_jacobians) - int(state.num_jacobians)
        assert int(new.age) == (1 if did else int(state.age) + 1)
        assert float(new.h_prev) == pytest.approx(h)
        if did:  # the new Jacobian is the one at (t0, y0), and h_jac is this step's
            np.testing.assert_allclose(new.jac, jax.jacfwd(lambda y: _cycle(1.0, y, None))(y0))
            assert float(new.h_jac) == pytest.approx(h)
        return bool(did)

    assert not refreshed(st0, 0.1)  # fresh from init
    assert not refreshed(st0, 0.05)  # shorter, but the Jacobian is still fresh (age 0)
    assert not refreshed(aged, 0.1)  # same h, age 1 < 3
    assert not refreshed(aged, 0.19)  # grew within the ratio
    assert refreshed(aged, 0.21)  # grew beyond step_ratio = 2
    assert refreshed(dataclasses.replace(aged, age=jnp.array(3)), 0.1)  # max_jacobian_age
    assert refreshed(aged, 0.09)  # shorter than the last accepted step: a retry
    no_rej = ROS34PW2(max_jacobian_age=3, step_ratio=2.0, refresh_on_rejection=False)
    assert not refreshed(aged, 0.09, no_rej)
    assert refreshed(aged, 0.1, made_jump=jnp.array(True))
    assert not refreshed(aged, 0.1, made_jump=jnp.array(False))
    # FSAL: the returned f0 is f(t1, y1).
    y1, _, _, new, _ = s.step(term, 1.0, 1.1, y0, None, aged, False)
    np.testing.assert_allclose(new.f0, _cycle(1.1, y1, None), rtol=1e-14)


def _stiffening(t, y, args):
    # y' = -λ(t) (y - cos t) with λ growing from 1 to 1e4 over [0, 1]: a Jacobian frozen at
    # t = 0 misses the stiffness; only refreshes keep the steps large.
    return -(10.0 ** (4 * jnp.minimum(t, 1.0))) * (y - jnp.cos(t))


def _stiffening_solve(solver, max_steps=20_000):
    return diffrax.diffeqsolve(
        diffrax.ODETerm(_stiffening), solver, 0.0, 2.0, 1e-3, jnp.array([1.0, 0.5]),
        stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-9),
        saveat=diffrax.SaveAt(t1=True, solver_state=True), max_steps=max_steps, throw=False,
    )  # fmt: skip


class _Counting(ROS34PW2):
    """ROS34PW2 with a host-side count of the Jacobians actually evaluated."""

    count: ClassVar[list] = [0]

    @staticmethod
    def _derivatives(f, t0, x0):
        jax.debug.callback(lambda: _Counting.count.__setitem__(0, _Counting.count[0] + 1))
        return AbstractWMethod._derivatives(f, t0, x0)


def test_w_refresh_on_rejection_and_counts():
    never = dict(max_jacobian_age=10**6, step_ratio=float("inf"))
    with_rej = _stiffening_solve(ROS34PW2(**never))
    without = _stiffening_solve(ROS34PW2(**never, refresh_on_rejection=False))
    assert diffrax.is_successful(with_rej.result)
    n_with, n_without = int(with_rej.stats["num_steps"]), int(without.stats["num_steps"])
    # Without refreshing on a rejection the Jacobian of t = 0 is kept: the stiff solve then
    # needs explicit-size steps (or runs out of them).
    assert n_with < 1000 and n_without > 10 * n_with, (n_with, n_without)
    exact = np.cos(2.0) + 1e-4 * np.sin(2.0)  # slow manifold: y ≈ cos t - (cos t)'/λ
    np.testing.assert_allclose(with_rej.ys[-1], exact, rtol=2e-4)

    # The counters: Jacobians seen in the solver state vs the ones evaluated (host count).
    solver = _Counting()
    _Counting.count[0] = 0
    sol = _stiffening_solve(solver)
    jax.effects_barrier()
    st = rosenbrock_stats(solver, sol)
    true = _Counting.count[0]
    assert int(st["lu_factorisations"]) == int(st["steps"]) == int(sol.stats["num_steps"])
    assert 1 < int(st["jacobian_evaluations"]) <= true <= int(st["jacobian_evaluations_max"])
    # s = 4 per step, f0 of init, and the primal of each Jacobian's JVP in t
    rhs_true = 4 * int(st["steps"]) + 1 + true
    assert int(st["rhs_evaluations"]) <= rhs_true <= int(st["rhs_evaluations_max"])
    assert int(st["jacobian_evaluations"]) < int(st["steps_accepted"]) // 2  # reuse happened
    # Constant steps, nothing rejected: the count in the state is exact.
    _Counting.count[0] = 0
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_cycle), _Counting(max_jacobian_age=4), 0.0, 1.0, 0.05,
        jnp.array([0.5, 0.0]), saveat=diffrax.SaveAt(t1=True, solver_state=True),
    )  # fmt: skip
    jax.effects_barrier()
    st = rosenbrock_stats(solver, sol)
    assert int(st["jacobian_evaluations"]) == _Counting.count[0] == 5
    assert int(st["rhs_evaluations"]) == 4 * 20 + 1 + 5 == int(st["rhs_evaluations_max"])
    # Without the solver state the counts are unknown, not guessed.
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_cycle), ROS34PW2(), 0.0, 1.0, 0.05, jnp.array([0.5, 0.0])
    )
    st = rosenbrock_stats(ROS34PW2(), sol)
    assert st["jacobian_evaluations"] is None and st["rhs_evaluations"] is None


def test_w_robertson():
    def rober(t, y, args):
        return jnp.stack([
            -0.04 * y[0] + 1e4 * y[1] * y[2],
            0.04 * y[0] - 1e4 * y[1] * y[2] - 3e7 * y[1] ** 2,
            3e7 * y[1] ** 2,
        ])  # fmt: skip

    ts = jnp.array([1e-3, 1.0, 1e2, 1e4])
    ref = np.array([  # SciPy Radau, rtol 1e-12, atol 1e-16
        [9.9996000156e-01, 2.9169034945e-05, 1.0829401838e-05],
        [9.6645973733e-01, 3.0746265786e-05, 3.3509516401e-02],
        [6.1723488240e-01, 6.1535912746e-06, 3.8275896401e-01],
        [1.0730042854e-01, 4.8001669726e-07, 8.9269909145e-01],
    ])  # fmt: skip
    solver = ROS34PW2()
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rober), solver, 0.0, 1e4, 1e-6, jnp.array([1.0, 0.0, 0.0]),
        stepsize_controller=diffrax.PIDController(rtol=1e-7, atol=1e-12),
        saveat=diffrax.SaveAt(ts=ts, solver_state=True), max_steps=20_000,
    )  # fmt: skip
    np.testing.assert_allclose(sol.ys, ref, rtol=2e-5)
    st = rosenbrock_stats(solver, sol)
    assert int(st["jacobian_evaluations_max"]) < int(st["steps"]) // 2


def test_the_robertson_example_of_the_solvers_page():
    """docs/solvers.md's example as written (Robertson to 1e5, rtol 1e-6, atol 1e-10), run from
    the page's code block: the counts it quotes."""
    page = (Path(__file__).resolve().parent.parent / "docs" / "solvers.md").read_text()
    code = re.search(r"## Example\n\n```python\n(.*?)```", page, re.S).group(1)
    printed = []
    exec(code, {"print": lambda *a: printed.append(a)})  # noqa: S102 (the page's own code)
    (w_name, w_y, w), (r_name, r_y, r) = printed
    assert (w_name, r_name) == ("ROS34PW2", "Rodas5P")
    # measured: ROS34PW2 574 steps (65 rejected), 80 Jacobians (145 counting rejected steps'),
    # 574 LU; Rodas5P 100 steps, 100 Jacobians, 100 LU; the page's figures, held to ±15 %
    assert 490 <= w["steps"] <= 660, w
    assert w["lu_factorisations"] == w["steps"]
    assert 68 <= w["jacobian_evaluations"] <= 92 and 123 <= w["jacobian_evaluations_max"] <= 167
    assert 85 <= r["steps"] <= 115, r
    assert r["jacobian_evaluations"] == r["lu_factorisations"] == r["steps"]
    # both reach the same state at t = 1e5 (measured 2.6e-7 apart, relative)
    np.testing.assert_allclose(np.asarray(w_y), np.asarray(r_y), rtol=2e-6, atol=1e-12)


# --- diffrax features with every solver ------------------------------------------------------


@pytest.mark.parametrize("solver", slow_after(1, SOLVERS, IDS))
def test_event_steps_and_progress_meter(solver, capsys):
    term = diffrax.ODETerm(lambda t, y, args: -y)
    ctrl = diffrax.PIDController(rtol=1e-9, atol=1e-12)
    # A terminating event located on the dense output by a Newton root find: y = 0.5 at ln 2.
    event = diffrax.Event(
        lambda t, y, args, **kw: y[0] - 0.5, root_finder=optx.Newton(rtol=1e-12, atol=1e-12)
    )
    sol = diffrax.diffeqsolve(term, solver, 0.0, 5.0, 0.01, jnp.array([1.0, 2.0]),
                              stepsize_controller=ctrl, event=event)  # fmt: skip
    assert sol.result == diffrax.RESULTS.event_occurred
    assert abs(float(sol.ts[-1]) - np.log(2)) < 1e-7
    np.testing.assert_allclose(sol.ys[-1], [0.5, 1.0], rtol=1e-7)
    # SaveAt(steps=True): every accepted step, ending at t1, on the exact solution.
    sol = diffrax.diffeqsolve(term, solver, 0.0, 2.0, 0.01, jnp.array([1.0, 2.0]),
                              stepsize_controller=ctrl, saveat=diffrax.SaveAt(steps=True),
                              max_steps=4096)  # fmt: skip
    ts, ys = np.asarray(sol.ts), np.asarray(sol.ys)
    keep = np.isfinite(ts)
    assert keep.sum() == int(sol.stats["num_accepted_steps"]) and ts[keep][-1] == 2.0
    assert np.all(np.diff(ts[keep]) > 0)
    np.testing.assert_allclose(ys[keep], np.exp(-ts[keep])[:, None] * [1, 2], rtol=1e-7)
    # A progress meter changes nothing but the output.
    meter = diffrax.diffeqsolve(
        term,
        solver,
        0.0,
        2.0,
        0.01,
        jnp.array([1.0, 2.0]),
        stepsize_controller=ctrl,
        max_steps=4096,
        progress_meter=diffrax.TqdmProgressMeter(refresh_steps=2),
    )
    jax.effects_barrier()
    assert "100.00%" in capsys.readouterr().err
    assert int(meter.stats["num_steps"]) == int(sol.stats["num_steps"])
    np.testing.assert_allclose(meter.ys[-1], ys[keep][-1], rtol=1e-13)


def _vdp(t, y, args):
    mu, k = args
    return jnp.stack([y[1], mu * (1 - y[0] ** 2) * y[1] - y[0] + k * jnp.sin(t)])


@pytest.mark.parametrize("solver", slow_after(1, TWO, TWO_IDS))
def test_gradients_adjoints_and_t1(solver):
    def final(x, adjoint=None):  # x = (mu, k, y0[0], t1)
        adjoint = adjoint or diffrax.RecursiveCheckpointAdjoint()
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(_vdp), solver, 0.0, x[3], 0.01, jnp.stack([x[2], 0.0]), x[:2],
            stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
            adjoint=adjoint, max_steps=20_000,
        )  # fmt: skip
        return sol.ys[-1]

    def loss(x, adjoint=None):
        y = final(x, adjoint)
        return y[0] ** 2 + 0.5 * y[1]

    x = jnp.array([2.0, 0.3, 1.0, 1.5])
    g_rev = jax.jit(jax.grad(loss))(x)
    g_fwd = jax.jit(jax.jacfwd(lambda x: loss(x, diffrax.ForwardMode())))(x)
    eps = 1e-5 * jnp.eye(4)
    ys = jax.jit(jax.vmap(final))(jnp.concatenate([x[None], x + eps, x - eps]))
    losses = ys[:, 0] ** 2 + 0.5 * ys[:, 1]
    fd = (losses[1:5] - losses[5:]) / 2e-5
    np.testing.assert_allclose(g_rev, fd, rtol=1e-5)
    np.testing.assert_allclose(g_fwd, fd, rtol=1e-5)
    # Through t1 exactly: d loss/d t1 = ∂loss/∂y · f(t1, y(t1)).
    y1 = ys[0]
    np.testing.assert_allclose(g_rev[3], jnp.array([2 * y1[0], 0.5]) @ _vdp(x[3], y1, x[:2]),
                               rtol=1e-7)  # fmt: skip


class _StiffTracking(eqx.Module):
    """A stiff error-like system, e'' = -1e9 (e' + k e) + d(t), with ∫|e|² beside it."""

    k: jax.Array

    def __call__(self, t, y, args):
        (e, ed), _ = y
        edd = -1e9 * (ed + self.k * e) + jnp.sin(3 * t) + 0.3 * jnp.sin(11 * t) ** 2
        return (ed, edd), jnp.stack([e @ e])


@pytest.mark.slow  # 20 s of compiles, for the full suite (test-fast is over its budget)
def test_replayed_steps_keep_the_solution_and_give_the_forward_mode_gradient():
    """`solve_loop(replay=True)`: the adaptive solve without tangents, then its accepted steps
    replayed (`ReplaySteps`): the same value (measured to 0 ulp here), the adaptive solve's
    result and stats, and a reverse-mode gradient equal to forward mode's through the same
    adaptive steps (measured 2e-16) and to central differences (3e-10); a solve that runs out
    of steps still says so."""
    from pendax._closed_loop import solve_loop

    y0 = ((jnp.zeros(3), jnp.zeros(3)), jnp.zeros(1))
    kk = jnp.array([1.0, 1.5, 2.0])

    def J(k, replay=False, adjoint=None, max_steps=20_000):
        sol = solve_loop(
            _StiffTracking(k * kk), y0, 3.0, saveat=diffrax.SaveAt(t1=True), rtol=1e-9,
            atol=1e-20, dt0=1e-6, max_steps=max_steps, replay=replay, adjoint=adjoint,
        )  # fmt: skip
        return sol.ys[1][-1][0], sol

    k0 = jnp.asarray(10.0)
    f = jax.jit(J)
    val, sol = f(k0)
    val_r, sol_r = jax.jit(lambda k: J(k, replay=True))(k0)
    assert float(val_r) == pytest.approx(float(val), rel=1e-12)
    assert sol_r.result == diffrax.RESULTS.successful
    assert int(sol_r.stats["num_steps"]) == int(sol.stats["num_steps"])
    assert int(sol_r.stats["num_rejected_steps"]) == int(sol.stats["num_rejected_steps"]) > 0
    g_rep = jax.jit(jax.grad(lambda k: J(k, replay=True)[0]))(k0)
    g_fwd = jax.jit(jax.jacfwd(lambda k: J(k, adjoint=diffrax.ForwardMode())[0]))(k0)
    fd = (f(k0 + 1e-4)[0] - f(k0 - 1e-4)[0]) / 2e-4
    assert float(g_rep) == pytest.approx(float(g_fwd), rel=1e-12)
    assert float(g_rep) == pytest.approx(float(fd), rel=3e-9)
    short = jax.jit(lambda k: J(k, replay=True, max_steps=50)[1])(k0)
    assert short.result == diffrax.RESULTS.max_steps_reached


@pytest.mark.parametrize("solver", [Rodas4(), ROS34PW2()], ids=["Rodas4", "ROS34PW2"])
def test_vmap_initial_conditions_and_parameters(solver):  # Rodas5P: test_rosenbrock.py
    @jax.jit
    def solve(y0, params):
        return diffrax.diffeqsolve(
            diffrax.ODETerm(_vdp), solver, 0.0, 3.0, 0.01, y0, params,
            stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
            saveat=diffrax.SaveAt(ts=jnp.array([0.5, 3.0])),
        ).ys  # fmt: skip

    y0s = jnp.array([[1.0, 0.0], [0.5, 0.5], [2.0, -1.0]])
    ps_ = jnp.array([[1.0, 0.0], [5.0, 0.3], [20.0, 1.0]])  # the last one stiff-ish
    batched = jax.jit(jax.vmap(solve))(y0s, ps_)
    for i in range(3):
        np.testing.assert_allclose(batched[i], solve(y0s[i], ps_[i]), rtol=1e-12, atol=1e-14)


_DTYPE_TOL = {jnp.float16: 1e-2, jnp.float32: 1e-5, jnp.float64: 1e-9}


@pytest.mark.parametrize(
    "solver, dtype",
    slow_after(
        3,
        [(s, d) for s in TWO for d in (jnp.float16, jnp.float32, jnp.float64)]
        + [(Rodas4(), jnp.float16)],
        [f"{n}-{d}" for n in TWO_IDS for d in ("f16", "f32", "f64")] + ["Rodas4-f16"],
    ),
)
def test_dtypes_strict_promotion(solver, dtype):
    def f(t, y, args):
        return jnp.stack([-y[0] + jnp.sin(t), -2 * y[1] * y[0]])

    tol = _DTYPE_TOL[dtype]
    y0 = jnp.array([1.0, 0.5], dtype)
    t0, t1 = jnp.asarray(0.0, dtype), jnp.asarray(1.0, dtype)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with jax.numpy_dtype_promotion("strict"), jax.numpy_rank_promotion("raise"):
            ctrl = diffrax.PIDController(rtol=tol, atol=tol)
            sol = diffrax.diffeqsolve(diffrax.ODETerm(f), solver, t0, t1, jnp.asarray(0.1, dtype),
                                      y0, stepsize_controller=ctrl)  # fmt: skip
            same = diffrax.diffeqsolve(
                diffrax.ODETerm(f), solver, t0, t0, jnp.asarray(0.1, dtype), y0
            )  # t0 == t1
    ours = [w for w in caught if "cannot be met" in str(w.message)]
    if dtype == jnp.float64:
        assert not ours
    else:  # one clear warning per solve, naming the dtype and what to use instead
        assert ours and jnp.dtype(dtype).name in str(ours[0].message)
        assert "float64" in str(ours[0].message)
    assert sol.ys.dtype == dtype and sol.ts.dtype == dtype and same.ys.dtype == dtype
    np.testing.assert_array_equal(same.ys[-1], y0)
    integral = (1 - np.cos(1) - np.sin(1)) / 2 + 1.5 * (1 - np.exp(-1))  # of y[0] over [0, 1]
    exact = [(np.sin(1) - np.cos(1)) / 2 + 1.5 * np.exp(-1), 0.5 * np.exp(-2 * integral)]
    np.testing.assert_allclose(np.asarray(sol.ys[-1], np.float64), exact, rtol=30 * tol)


@pytest.mark.parametrize("solver", slow_after(1, SOLVERS, IDS))
def test_complex_linear_ode(solver):
    lam = np.array([[-1.0 + 2.0j, 0.5], [-0.3j, -20.0 - 1.0j]])
    y0 = np.array([1.0 + 0.5j, -0.2j])
    ts = np.array([0.5, 1.0, 2.0])
    exact = np.stack([scipy.linalg.expm(lam * t) @ y0 for t in ts])
    cases = [(jnp.complex128, 1e-9)]
    if isinstance(solver, ROS34PW2):  # (the Rodas use the same ravelling code)
        cases.append((jnp.complex64, 1e-5))
    for dtype, tol in cases:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # diffrax's complex notice, our float32 one
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(lambda t, y, args: args @ y), solver, 0.0, 2.0, 0.01,
                jnp.asarray(y0, dtype), jnp.asarray(lam, dtype),
                stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol),
                saveat=diffrax.SaveAt(ts=jnp.asarray(ts, jnp.finfo(dtype).dtype)),
            )  # fmt: skip
        assert sol.ys.dtype == dtype
        np.testing.assert_allclose(np.asarray(sol.ys), exact, rtol=100 * tol, atol=100 * tol)


@pytest.mark.parametrize("solver", slow_after(1, SOLVERS, IDS))
def test_vector_field_gets_the_time_dtype(solver):
    # float32 times, float64 state (diffrax keeps both): stage times stay float32, as with
    # diffrax's own solvers; the state is not downcast.
    seen = set()

    def f(t, y, args):
        seen.add((jnp.result_type(t).name, jnp.result_type(y).name))
        return -y * jnp.cos(t).astype(y.dtype)

    with jax.numpy_dtype_promotion("strict"):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(f), solver, jnp.float32(0), jnp.float32(1), jnp.float32(0.1),
            jnp.array([1.0, 2.0]), stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8),
        )  # fmt: skip
    assert seen == {("float32", "float64")} and sol.ys.dtype == jnp.float64
    np.testing.assert_allclose(sol.ys[-1], np.exp(-np.sin(1.0)) * np.array([1, 2]), rtol=1e-6)


def test_public_namespace():
    assert set(ps.__all__) >= {
        "AbstractRosenbrock", "AbstractWMethod", "ROS34PW2", "Rodas4", "Rodas5P",
        "RosenbrockInterpolation", "RosenbrockTableau", "WState", "rosenbrock_stats",
    }  # fmt: skip
    for name in ps.__all__:
        assert getattr(ps, name).__doc__, name
    # A zero-length step interpolates to its start, with finite values and gradients.
    y = jnp.array([1.0, 2.0])
    interp = ps.RosenbrockInterpolation(t0=1.0, t1=1.0, y0=y, y1=y, k=jnp.ones((1, 2)))
    np.testing.assert_array_equal(interp.evaluate(1.0), y)
    assert np.all(np.isfinite(jax.grad(lambda t: interp.evaluate(t).sum())(1.0)))


def _decay_with_steps(controller):
    """y' = -y from (1, 2) over [0, 5] by Rodas5P with `controller`, saved at every step."""
    return diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: -y), Rodas5P(), 0.0, 5.0, 1e-3, jnp.array([1.0, 2.0]),
        stepsize_controller=controller, saveat=diffrax.SaveAt(t1=True, steps=True),
    )  # fmt: skip


def test_monitored_steps_limit_the_monitor_and_keep_the_solution():
    """`MonitoredSteps` on y' = -y with the monitor log y (= -t): every accepted step changes
    it by at most the limit, so no step exceeds 0.01 s, while the plain controller's steps
    grow to ~0.2 s; the solution is the same to the tolerance (measured 1e-10 apart,
    rtol 1e-8), and a limit of inf changes nothing (the same steps)."""

    pid = diffrax.PIDController(rtol=1e-8, atol=1e-10)
    monitor = lambda t, y, args: jnp.log(y[0])  # noqa: E731
    plain = _decay_with_steps(pid)
    limited = _decay_with_steps(ps.MonitoredSteps(pid, monitor, jnp.asarray(0.01)))
    same = _decay_with_steps(ps.MonitoredSteps(pid, monitor, jnp.asarray(jnp.inf)))
    ts = np.asarray(limited.ts)
    h = np.diff(np.concatenate([[0.0], ts[np.isfinite(ts)]]))
    assert h.max() <= 0.01 * (1 + 1e-12) and h.size >= 500
    h_plain = np.diff(np.asarray(plain.ts)[np.isfinite(np.asarray(plain.ts))])
    assert h_plain.max() > 0.1
    y_end = np.asarray(limited.ys)[np.isfinite(ts)][-1]
    np.testing.assert_allclose(y_end, np.array([1.0, 2.0]) * np.exp(-5.0), rtol=1e-7)
    np.testing.assert_array_equal(np.asarray(same.ts), np.asarray(plain.ts))
    assert int(same.stats["num_steps"]) == int(plain.stats["num_steps"])


def test_quantized_steps_are_levels_that_round_off_does_not_move():
    """`QuantizedSteps` on y' = -y (Rodas5P, rtol 1e-8): a relative change of 1e-13 in the
    tolerance, as round-off moves an error estimate, changes every step of the plain
    controller (in the last digits) and none of the quantized one's; each quantized step is
    one of the 8 sizes per octave (to the rounding of t0 + h), the solution is within the
    tolerance (measured 2.6e-10 relative), and the quantized run takes at most 10 % more steps
    (measured 40 against 38)."""

    def times(sol):
        ts = np.asarray(sol.ts)
        return ts[np.isfinite(ts)]

    rtol = 1e-8
    rtols = [jnp.asarray(r) for r in (rtol, rtol * (1 + 1e-13))]  # traced: one program each
    plain = [_decay_with_steps(diffrax.PIDController(rtol=r, atol=1e-10)) for r in rtols]
    quant = [
        _decay_with_steps(ps.QuantizedSteps(diffrax.PIDController(rtol=r, atol=1e-10), 8))
        for r in rtols
    ]
    assert not np.array_equal(times(plain[0]), times(plain[1]))
    np.testing.assert_array_equal(times(quant[0]), times(quant[1]))
    t = times(quant[0])
    h = np.diff(np.concatenate([[0.0], t]))[:-1]  # the last step is clipped to t1
    level = np.exp2(np.round(8 * np.log2(h)) / 8)
    np.testing.assert_allclose(h, level, rtol=1e-9)
    y_end = np.asarray(quant[0].ys)[np.isfinite(np.asarray(quant[0].ts))][-1]
    np.testing.assert_allclose(y_end, np.array([1.0, 2.0]) * np.exp(-5.0), rtol=1e-9)
    n_q, n_p = int(quant[0].stats["num_steps"]), int(plain[0].stats["num_steps"])
    assert n_p <= n_q <= 1.1 * n_p
    with pytest.raises(ValueError, match="levels: must be a positive integer"):
        ps.QuantizedSteps(diffrax.PIDController(rtol=rtol, atol=1e-10), 0)
    with pytest.raises(ValueError, match="step_ts/jump_ts"):
        ps.QuantizedSteps(diffrax.PIDController(rtol=rtol, atol=1e-10, step_ts=[1.0]))
