"""Sect. 2 against routes that share no code with the closed-form M, S, F."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_pendulum, rel_err, slow_after

import pendax as px


def cm_coordinates(p, theta):
    """CM coordinates of every body, Eq. (12) generalised, written as an explicit recursion."""
    xs, ys = [], []
    hx = hy = 0.0
    for i in range(p.n):
        phi = theta[i] + p.psi[i]
        xs.append(hx + p.b[i] * p.l[i] * jnp.sin(phi))
        ys.append(hy - p.b[i] * p.l[i] * jnp.cos(phi))
        hx = hx + p.l[i] * jnp.sin(theta[i])
        hy = hy - p.l[i] * jnp.cos(theta[i])
    return jnp.stack(xs), jnp.stack(ys)


def lagrangian(p, theta, thetadot):
    (x, y), (vx, vy) = jax.jvp(lambda th: cm_coordinates(p, th), (theta,), (thetadot,))
    T = 0.5 * jnp.sum(p.m * (vx**2 + vy**2)) + 0.5 * jnp.sum(p.J * thetadot**2)
    U = p.g * jnp.sum(p.m * y)
    return T - U


@eqx.filter_jit
def euler_lagrange_terms(p, theta, thetadot):
    """M = d2L/dqdot2 and the velocity + gravity terms h = (d2L/dqdot dq) qdot - dL/dq."""
    M = jax.hessian(lagrangian, argnums=2)(p, theta, thetadot)
    dLdqd = lambda th: jax.grad(lagrangian, argnums=2)(p, th, thetadot)
    h = jax.jacfwd(dLdqd)(theta) @ thetadot - jax.grad(lagrangian, argnums=1)(p, theta, thetadot)
    return M, h


@pytest.mark.parametrize("n", slow_after(4, [1, 2, 3, 5, 8, 12]))
def test_M_S_F_against_lagrangian(rng, n):
    for _ in range(3):
        p = random_pendulum(rng, n)
        theta = rng.uniform(-4, 4, n)
        thetadot = rng.uniform(-3, 3, n)
        M_ref, h_ref = euler_lagrange_terms(p, theta, thetadot)
        M = px.mass_matrix(p, theta)
        S = px.coriolis_matrix(p, theta)
        F = px.gravity_forces(p, theta)
        assert rel_err(M, M_ref) <= 1e-12
        assert rel_err(S @ thetadot**2 + F, h_ref) <= 1e-12
        _, F_ref = euler_lagrange_terms(p, theta, jnp.zeros(n))
        assert rel_err(F, F_ref) <= 1e-12
        # S column by column: h(e_j) - F = S e_j
        _, h_cols = jax.vmap(euler_lagrange_terms, in_axes=(None, None, 0))(p, theta, jnp.eye(n))
        S_ref = (h_cols - F_ref).T
        assert float(jnp.max(jnp.abs(S - S_ref))) <= 1e-12 * float(jnp.max(jnp.abs(M_ref)))


@pytest.mark.parametrize("n", [1, 4, 12])
def test_structure_spd_and_skew(rng, n):
    for _ in range(5):
        p = random_pendulum(rng, n)
        theta = rng.uniform(-10, 10, n)
        M = np.asarray(px.mass_matrix(p, theta))
        S = np.asarray(px.coriolis_matrix(p, theta))
        np.testing.assert_allclose(M, M.T, rtol=0, atol=1e-15 * np.abs(M).max())
        assert np.linalg.eigvalsh(M).min() > 0
        np.testing.assert_allclose(S, -S.T, rtol=0, atol=1e-15 * np.abs(M).max())
        np.testing.assert_array_equal(np.diag(S), 0)


def test_single_body_is_eq1(rng):
    p = random_pendulum(rng, 1)
    th = rng.uniform(-3, 3, 1)
    bl = p.b[0] * p.l[0]
    assert float(px.mass_matrix(p, th)[0, 0]) == pytest.approx(
        float(p.J[0] + p.m[0] * bl**2), rel=1e-14
    )
    f = p.m[0] * p.g * bl * jnp.sin(th[0] + p.psi[0])
    assert float(px.gravity_forces(p, th)[0]) == pytest.approx(float(f), rel=1e-14)
    assert float(px.coriolis_matrix(p, th)[0, 0]) == 0.0


def test_straight_links_remark2(rng):
    n = 6
    p = random_pendulum(rng, n)
    p = eqx.tree_at(lambda q: q.psi, p, jnp.zeros(n))
    th = rng.uniform(-3, 3, n)
    m, l, b = np.asarray(p.m), np.asarray(p.l), np.asarray(p.b)
    mbar = np.array([m[i + 1 :].sum() for i in range(n)])
    M = np.empty((n, n))
    S = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            lo, hi = min(i, j), max(i, j)
            coef = l[lo] * l[hi] * (m[hi] * b[hi] + mbar[hi])
            M[i, j] = coef * np.cos(th[i] - th[j])
            S[i, j] = coef * np.sin(th[i] - th[j])
        M[i, i] = p.J[i] + l[i] ** 2 * (m[i] * b[i] ** 2 + mbar[i])
    F = float(p.g) * l * (m * b + mbar) * np.sin(th)
    np.testing.assert_allclose(px.mass_matrix(p, th), M, rtol=1e-13)
    np.testing.assert_allclose(px.coriolis_matrix(p, th), S, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(px.gravity_forces(p, th), F, rtol=1e-13)


def _remark1_pair():
    p = px.paper_pendulum(4)
    psi_n, bl_n = float(p.psi[-1]), float(p.b[-1] * p.l[-1])
    q = eqx.tree_at(
        lambda r: (r.l, r.b, r.psi),
        p,
        (p.l.at[-1].set(bl_n), p.b.at[-1].set(1.0), p.psi.at[-1].set(0.0)),
    )
    return p, q, psi_n


def test_remark1_reparametrisation_pointwise(rng):
    p, q, psi_n = _remark1_pair()
    for _ in range(5):
        th = rng.uniform(-3, 3, 4)
        thd = rng.uniform(-2, 2, 4)
        tau = rng.uniform(-5, 5, 4)
        th_q = th.copy()
        th_q[-1] += psi_n  # theta_n now measures the hinge -> CM line
        np.testing.assert_allclose(
            px.forward_dynamics(p, th, thd, tau), px.forward_dynamics(q, th_q, thd, tau), rtol=1e-12
        )
        assert float(px.energy(p, th, thd)) == pytest.approx(
            float(px.energy(q, th_q, thd)), rel=1e-13
        )


def _solve(p, th0, thd0, t1, rtol=1e-12, atol=1e-12, extra=None, saveat=None):
    def f(t, y, args):
        th, thd = y[0], y[1]
        out = (thd, px.forward_dynamics(p, th, thd))
        if extra is not None:
            out = out + (extra(th, thd),)
        return out

    y0 = (jnp.asarray(th0), jnp.asarray(thd0)) + ((jnp.zeros(()),) if extra is not None else ())
    return diffrax.diffeqsolve(
        diffrax.ODETerm(f),
        diffrax.Dopri8(),
        0.0,
        t1,
        1e-3,
        y0,
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        saveat=saveat or diffrax.SaveAt(t1=True),
        max_steps=200_000,
    )


def test_remark1_same_motion():
    p, q, psi_n = _remark1_pair()
    th0 = jnp.array([0.3, -0.5, 1.0, 2.0])
    thd0 = jnp.array([0.0, 1.0, -1.0, 0.5])
    a = _solve(p, th0, thd0, 2.0, rtol=1e-11, atol=1e-11)
    b = _solve(q, th0.at[-1].add(psi_n), thd0, 2.0, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(a.ys[0][-1, :-1], b.ys[0][-1, :-1], atol=1e-7)
    assert float(a.ys[0][-1, -1] + psi_n) == pytest.approx(float(b.ys[0][-1, -1]), abs=1e-7)


def test_energy_conserved_undamped_paper_pendulum():
    p = px.paper_pendulum(10, c_hat=0.0, d_hat=0.0)
    th0 = jnp.linspace(0.2, 1.6, 10)
    thd0 = jnp.zeros(10).at[0].set(1.0)
    ts = jnp.linspace(0, 10, 201)
    sol = _solve(p, th0, thd0, 10.0, saveat=diffrax.SaveAt(ts=ts))
    E = jax.vmap(lambda th, thd: px.energy(p, th, thd))(*sol.ys)
    T = jax.vmap(lambda th, thd: px.kinetic_energy(p, th, thd))(*sol.ys)
    assert float(T.max()) > 100.0  # a non-trivial motion
    assert float(jnp.max(jnp.abs(E - E[0]))) <= 1e-9 * float(T.max())


def test_power_balance_pointwise(rng):
    p = random_pendulum(rng, 7, damped=True)
    for _ in range(5):
        th, thd = rng.uniform(-3, 3, 7), rng.uniform(-3, 3, 7)
        thdd = px.forward_dynamics(p, th, thd)
        _, dE = jax.jvp(lambda a, b: px.energy(p, a, b), (th, thd), (thd, thdd))
        w = np.diff(np.concatenate([[0.0], thd]))
        diss = np.sum(np.asarray(p.c_hat) * w**2 + np.asarray(p.d_hat) * w**4)
        assert float(dE) == pytest.approx(-diss, rel=1e-11)
        assert float(px.dissipation_rate(p, thd)) == pytest.approx(diss, rel=1e-13)


def test_power_balance_along_trajectory():
    p = px.paper_pendulum(5, c_hat=0.3, d_hat=0.05)
    th0, thd0 = jnp.linspace(0.5, 2.0, 5), jnp.array([2.0, -1.0, 0.0, 1.0, -2.0])
    sol = _solve(
        p, th0, thd0, 3.0, rtol=1e-11, atol=1e-11, extra=lambda th, thd: px.dissipation_rate(p, thd)
    )
    th1, thd1, dissipated = (y[-1] for y in sol.ys)
    E0, E1 = px.energy(p, th0, thd0), px.energy(p, th1, thd1)
    assert float(dissipated) > 1.0
    assert float(E1 - E0) == pytest.approx(-float(dissipated), rel=1e-8)


def test_damping_matches_eqs_26_27(rng):
    p = random_pendulum(rng, 6, damped=True)
    thd = rng.uniform(-3, 3, 6)
    c, d = np.asarray(p.c_hat), np.asarray(p.d_hat)
    n = 6
    C = np.zeros((n, n))
    D = np.zeros(n)
    for i in range(n):
        c_next = c[i + 1] if i + 1 < n else 0.0
        C[i, i] = c[i] + c_next
        if i + 1 < n:
            C[i, i + 1] = C[i + 1, i] = -c[i + 1]
        w_i = thd[i] - (thd[i - 1] if i > 0 else 0.0)
        w_next = thd[i + 1] - thd[i] if i + 1 < n else 0.0
        D[i] = d[i] * w_i**3 - (d[i + 1] if i + 1 < n else 0.0) * w_next**3
    np.testing.assert_allclose(px.damping_matrix(p), C, rtol=1e-15)
    np.testing.assert_allclose(px.cubic_damping(p, thd), D, rtol=1e-13)
    np.testing.assert_allclose(px.damping_forces(p, thd), C @ thd + D, rtol=1e-12)


def test_generalized_forces_and_forward_dynamics(rng):
    p = random_pendulum(rng, 5, damped=True)
    th, thd, tau = rng.uniform(-3, 3, 5), rng.uniform(-3, 3, 5), rng.uniform(-3, 3, 5)
    S, M = px.coriolis_matrix(p, th), px.mass_matrix(p, th)
    Q = -(
        S @ thd**2
        + px.damping_matrix(p) @ thd
        + px.cubic_damping(p, thd)
        + px.gravity_forces(p, th)
    )
    np.testing.assert_allclose(px.generalized_forces(p, th, thd), Q, rtol=1e-12)
    np.testing.assert_allclose(
        px.forward_dynamics(p, th, thd, tau), np.linalg.solve(M, Q + tau), rtol=1e-10
    )


def test_spd_solve_derivatives(rng):
    n = 6
    a0 = rng.normal(size=(n, n))
    a = a0 @ a0.T + n * np.eye(n)
    r = rng.normal(size=n)
    da, dr = rng.normal(size=(n, n)), rng.normal(size=n)
    da = da + da.T
    _, tan = jax.jvp(px.spd_solve, (a, r), (da, dr))
    h = 1e-6
    fd = (np.linalg.solve(a + h * da, r + h * dr) - np.linalg.solve(a - h * da, r - h * dr)) / (
        2 * h
    )
    np.testing.assert_allclose(tan, fd, rtol=1e-7)
    g = jax.grad(lambda a, r: jnp.sum(px.spd_solve(a, r) ** 2), argnums=(0, 1))(a, r)
    assert all(np.all(np.isfinite(x)) for x in g)


def test_positions_consistent_with_energy(rng):
    p = random_pendulum(rng, 4)
    th = rng.uniform(-3, 3, 4)
    hinges = px.hinge_positions(p, th)
    assert hinges.shape == (5, 2)
    np.testing.assert_allclose(np.linalg.norm(np.diff(hinges, axis=0), axis=1), p.l, rtol=1e-14)
    x, y = cm_coordinates(p, th)
    np.testing.assert_allclose(px.cm_positions(p, th), np.stack([x, y], 1), rtol=1e-13, atol=1e-15)
    assert float(px.potential_energy(p, th)) == pytest.approx(
        float(p.g * jnp.sum(p.m * y)), rel=1e-13
    )


def test_no_retrace_on_new_values(rng):
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def rhs(p, th, thd):
        return px.forward_dynamics(p, th, thd), px.energy(p, th, thd)

    for _ in range(4):
        p = random_pendulum(rng, 5, damped=True)
        rhs(p, rng.uniform(-1, 1, 5), rng.uniform(-1, 1, 5))
    size = px.mass_matrix._cache_size()
    for _ in range(3):
        px.mass_matrix(random_pendulum(rng, 5), jnp.asarray(rng.uniform(-1, 1, 5)))
    assert px.mass_matrix._cache_size() <= size + 1


def test_vmap_over_states_and_pendulums(rng):
    p = random_pendulum(rng, 3, damped=True)
    th, thd = rng.uniform(-1, 1, (8, 3)), rng.uniform(-1, 1, (8, 3))
    batched = jax.vmap(px.forward_dynamics, in_axes=(None, 0, 0))(p, th, thd)
    for k in range(8):
        np.testing.assert_allclose(batched[k], px.forward_dynamics(p, th[k], thd[k]), rtol=1e-14)
    dens = jnp.linspace(7000.0, 8000.0, 4)
    pp = jax.vmap(lambda r: px.paper_pendulum(3, densities=r))(dens)
    assert pp.m.shape == (4, 3)
    np.testing.assert_allclose(pp.m[:, 0], 0.08 * 0.01 * dens, rtol=1e-14)
