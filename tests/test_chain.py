"""The O(n) chain route (`pendax._chain`) against the dense route of `pendax._dynamics`.

The dense reference is `mass_matrix`, `generalized_forces` and their JVPs, with M solved in
extended precision (numpy longdouble), so that the comparison measures the O(n) route's error
and not the dense Cholesky's; the O(n) route must also be no less accurate than that Cholesky
(`pendax.forward_dynamics`). At n = 300 M's condition number is ~1e6, and the Cholesky's own
error ~1e-12 (values) and ~3e-12 (JVPs): there the tolerance is a tenth of cond(M) eps.
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_pendulum, slow_after

import pendax as px
from pendax import _chain

SIZES = [1, 2, 3, 7, 30, 100, 300]
TOL = 1e-12


def solve_tol(M):
    """TOL, or a tenth of the float64 forward-error bound cond(M) eps where that is larger
    (n = 300: cond ~ 1e6, where the dense Cholesky's own JVP error is ~3e-12)."""
    return max(TOL, 0.1 * float(np.linalg.cond(M)) * np.finfo(np.float64).eps)


def rel(a, b):
    """Norm-wise relative difference (Frobenius for matrices); absolute where b = 0."""
    a, b = np.asarray(a, dtype=np.longdouble), np.asarray(b, dtype=np.longdouble)
    nb = np.linalg.norm(b)
    return float(np.linalg.norm(a - b) / (nb if nb > 0 else 1.0))


def exact_solve(M, B):
    """M^{-1} B for SPD M by elimination in longdouble (plus refinement where that is double)."""
    M = np.asarray(M, dtype=np.longdouble)
    B = np.asarray(B, dtype=np.longdouble)
    vec = B.ndim == 1
    rhs = B[:, None] if vec else B

    def solve(r):
        A, r = M.copy(), r.copy()
        n = len(A)
        for k in range(n - 1):
            f = A[k + 1 :, k] / A[k, k]
            A[k + 1 :, k:] -= f[:, None] * A[k, k:]
            r[k + 1 :] -= f[:, None] * r[k]
        x = np.zeros_like(r)
        for k in range(n - 1, -1, -1):
            x[k] = (r[k] - A[k, k + 1 :] @ x[k + 1 :]) / A[k, k]
        return x

    x = solve(rhs)
    for _ in range(2):  # iterative refinement: matters where longdouble is plain double
        x = x + solve(rhs - M @ x)
    return x[:, 0] if vec else x


def random_state(rng, n, k=4):
    th = rng.uniform(-4, 4, n)
    thd = rng.uniform(-3, 3, n)
    tau = rng.normal(0, 5, n)
    V = rng.normal(size=(n, k))
    return th, thd, tau, V


@pytest.mark.parametrize("n", slow_after(4, SIZES))
def test_values_match_dense_route(rng, n):
    p = random_pendulum(rng, n, damped=True)
    th, thd, tau, V = random_state(rng, n)
    M = np.asarray(px.mass_matrix(p, th))
    # M v and M^{-1} v, one and several right-hand sides
    assert rel(_chain.mass_matrix_product(p, th, V), M @ V) <= TOL
    assert rel(_chain.mass_matrix_product(p, th, V[:, 0]), M @ V[:, 0]) <= TOL
    tol = solve_tol(M)
    X_ref = exact_solve(M, V)
    assert rel(_chain.mass_matrix_solve(p, th, V), X_ref) <= tol
    assert rel(_chain.mass_matrix_solve(p, th, V[:, 1]), X_ref[:, 1]) <= tol
    # Q (Coriolis + damping + gravity) and theta-double-dot, with and without tau
    Q = _chain.generalized_forces(p, th, thd)
    Q_ref = np.asarray(px.generalized_forces(p, th, thd))
    assert rel(Q, Q_ref) <= TOL
    for t in (tau, None):
        acc = _chain.forward_dynamics(p, th, thd, t)
        acc_ref = exact_solve(M, Q_ref + (0.0 if t is None else tau))
        acc_chol = px.forward_dynamics(p, th, thd, t)
        err, err_chol = rel(acc, acc_ref), rel(acc_chol, acc_ref)
        assert err <= tol, (err, err_chol)
        assert err <= max(1e-14, 4 * err_chol), (err, err_chol)  # no worse than Cholesky


def _directions(rng, p, n):
    """Tangents (p_dot, theta_dot, thetadot_dot, tau_dot, v_dot): theta; thetadot and tau;
    every physical parameter at once (m, J, l, b, psi, c_hat, d_hat, g)."""
    zp = jax.tree.map(jnp.zeros_like, p)
    z = np.zeros(n)
    rp = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=np.shape(x))) * x, p)
    return {
        "theta": (zp, rng.normal(size=n), z, z, np.zeros((n, 3))),
        "thetadot": (zp, z, rng.normal(size=n), rng.normal(size=n), rng.normal(size=(n, 3))),
        "params": (rp, z, z, z, np.zeros((n, 3))),
    }


def test_largest_mass_eigenvalue_is_eigvalsh_s_last(rng):
    """Eq. (53)'s λ_max(M_a) in O(n) (`largest_mass_eigenvalue`: Laguerre's iteration on the
    pivots of M - λI from the tip recursion) against `eigvalsh` of the dense Eqs. (4)-(5)
    matrix: random pendulums at random angles (n = 1 ... 300, batched) and the paper's at its
    start, upright and at its targets, to 1e-14 relative (measured ≤ 8.9e-16)."""
    cases = []
    for n in (1, 2, 3, 10, 30, 300):
        cases.append((random_pendulum(rng, n), rng.uniform(-3, 3, (8, n))))
    paper = px.paper_case("i")
    targets = [px.paper_case(c).controller.V.theta_f for c in ("i", "ii", "iii")]
    cases.append((paper.p, np.stack([paper.theta0, np.zeros(10), np.full(10, np.pi), *targets])))
    for p, th in cases:
        got = jax.jit(jax.vmap(lambda t, p=p: _chain.largest_mass_eigenvalue(p, t)))(th)
        ms = np.asarray(jax.vmap(lambda t, p=p: px.mass_matrix(p, t))(jnp.asarray(th)))
        np.testing.assert_allclose(got, np.linalg.eigvalsh(ms)[:, -1], rtol=1e-14)


@pytest.mark.parametrize("n", slow_after(4, SIZES))
def test_jvps_match_dense_route(rng, n):
    p = random_pendulum(rng, n, damped=True)
    th, thd, tau, V = random_state(rng, n, k=3)
    M = np.asarray(px.mass_matrix(p, th))
    X = exact_solve(M, V)
    Q = np.asarray(px.generalized_forces(p, th, thd))
    acc = exact_solve(M, Q + tau)
    tol = solve_tol(M)
    for name, (dp, dth, dthd, dtau, dV) in _directions(rng, p, n).items():
        _, dM = jax.jvp(px.mass_matrix, (p, th), (dp, dth))
        _, dQ = jax.jvp(px.generalized_forces, (p, th, thd), (dp, dth, dthd))
        dM, dQ = np.asarray(dM), np.asarray(dQ)

        _, d = jax.jvp(_chain.mass_matrix_product, (p, th, V), (dp, dth, dV))
        assert rel(d, dM @ V + M @ dV) <= TOL, name
        _, d = jax.jvp(_chain.mass_matrix_solve, (p, th, V), (dp, dth, dV))
        assert rel(d, exact_solve(M, dV - dM @ X)) <= tol, name
        _, d = jax.jvp(_chain.generalized_forces, (p, th, thd), (dp, dth, dthd))
        assert rel(d, dQ) <= TOL, name

        _, d = jax.jvp(_chain.forward_dynamics, (p, th, thd, tau), (dp, dth, dthd, dtau))
        d_ref = exact_solve(M, dQ + dtau - dM @ acc)
        _, d_chol = jax.jvp(px.forward_dynamics, (p, th, thd, tau), (dp, dth, dthd, dtau))
        err, err_chol = rel(d, d_ref), rel(d_chol, d_ref)
        assert err <= tol, (name, err, err_chol)
        assert err <= max(1e-14, 4 * err_chol), (name, err, err_chol)


@pytest.mark.parametrize("n", [7])
def test_grad_jacfwd_vmap_match_dense(rng, n):
    p = random_pendulum(rng, n, damped=True)
    th, thd, tau, _ = random_state(rng, n)

    def loss(fd):
        return lambda p, a, b: jnp.sum(jnp.sin(fd(p, a, b, tau)) * jnp.arange(1.0, n + 1))

    g = jax.grad(loss(_chain.forward_dynamics), argnums=(0, 1, 2))(p, th, thd)
    g_ref = jax.grad(loss(px.forward_dynamics), argnums=(0, 1, 2))(p, th, thd)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref), strict=True):
        assert rel(a, b) <= TOL or float(jnp.max(jnp.abs(a - b))) <= 1e-14
    J = jax.jacfwd(_chain.forward_dynamics, argnums=(1, 2))(p, th, thd)
    J_ref = jax.jacfwd(px.forward_dynamics, argnums=(1, 2))(p, th, thd)
    for a, b in zip(J, J_ref, strict=True):
        assert rel(a, b) <= TOL
    # vmap over states, and over pendulums
    ths, thds = rng.uniform(-3, 3, (5, n)), rng.uniform(-2, 2, (5, n))
    out = jax.vmap(_chain.forward_dynamics, in_axes=(None, 0, 0))(p, ths, thds)
    ref = jax.vmap(px.forward_dynamics, in_axes=(None, 0, 0))(p, ths, thds)
    assert rel(out, ref) <= TOL
    ps = jax.tree.map(lambda *x: jnp.stack(x), *[random_pendulum(rng, n, True) for _ in range(3)])
    out = jax.vmap(_chain.forward_dynamics, in_axes=(0, None, None))(ps, th, thd)
    ref = jax.vmap(px.forward_dynamics, in_axes=(0, None, None))(ps, th, thd)
    assert rel(out, ref) <= TOL


def test_long_chain_program_size_and_residual(rng):
    """The program does not grow with n (scans, no unrolling); n = 1000 is backward stable."""

    def hlo_size(n):
        p, z = random_pendulum(rng, n), jnp.zeros(n)
        jvp = jax.jit(lambda p, a: jax.jvp(_chain.forward_dynamics, (p, a, a), (p, a, a)))
        return len(jvp.lower(p, z).as_text())

    assert hlo_size(1000) <= 1.05 * hlo_size(10)
    n = 1000
    p = random_pendulum(rng, n, damped=True)
    th, thd, tau, _ = random_state(rng, n)
    acc = _chain.forward_dynamics(p, th, thd, tau)
    b = px.generalized_forces(p, th, thd) + tau
    M = px.mass_matrix(p, th)
    resid = float(jnp.linalg.norm(M @ acc - b) / (jnp.linalg.norm(M) * jnp.linalg.norm(acc)))
    assert resid <= 1e-15
    assert rel(acc, px.forward_dynamics(p, th, thd, tau)) <= 1e-9  # cond(M) ~ 1e7 here


def test_energy_conserved_undamped_n100(rng):
    n = 100
    p = random_pendulum(rng, n)
    th0 = rng.uniform(-1.0, 1.0, n)
    thd0 = rng.uniform(-1.0, 1.0, n)

    def f(t, y, args):
        th, thd = y
        return thd, _chain.forward_dynamics(p, th, thd)

    ts = jnp.linspace(0.0, 0.5, 11)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(f),
        diffrax.Tsit5(),
        0.0,
        0.5,
        1e-3,
        (jnp.asarray(th0), jnp.asarray(thd0)),
        stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-11),
        saveat=diffrax.SaveAt(ts=ts),
        max_steps=100_000,
    )
    E = jax.vmap(lambda a, b: px.energy(p, a, b))(*sol.ys)
    T = jax.vmap(lambda a, b: px.kinetic_energy(p, a, b))(*sol.ys)
    assert float(T.min()) < 0.5 * float(T.max())  # a non-trivial motion: T <-> U
    assert float(jnp.max(jnp.abs(E - E[0]))) <= 1e-9 * float(T.max())


def test_power_balance_n100(rng):
    """dE/dt = thetadot . tau - dissipation_rate along the O(n) accelerations."""
    n = 100
    p = random_pendulum(rng, n, damped=True)
    ths, thds = rng.uniform(-3, 3, (8, n)), rng.uniform(-2, 2, (8, n))
    taus = rng.normal(0, 5, (8, n))

    def balance(th, thd, tau):
        acc = _chain.forward_dynamics(p, th, thd, tau)
        _, dE = jax.jvp(lambda a, b: px.energy(p, a, b), (th, thd), (thd, acc))
        power = thd @ tau - px.dissipation_rate(p, thd)
        scale = jnp.abs(thd) @ jnp.abs(px.mass_matrix(p, th) @ acc) + jnp.abs(thd) @ jnp.abs(tau)
        return dE, power, scale

    dE, power, scale = jax.vmap(balance)(ths, thds, taus)
    assert float(jnp.min(jnp.abs(power) / scale)) > 1e-4  # not trivially ~0
    np.testing.assert_array_less(jnp.abs(dE - power), 1e-13 * scale)
