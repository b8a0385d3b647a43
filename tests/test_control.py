"""The fundamental-equation Lyapunov controller (Sect. 3.1, Eqs. 30–36) and the sliding-mode
add-on's validation (Sect. 4.1).

Independent references: Eq. (36) written out by hand, the KKT system of the minimum-cost
problem (Eq. 33) solved with NumPy, and the hand derivation of A, b for quadratic and
quartic Lyapunov functions.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_pendulum, rel_err

import pendax as px

N_BODIES = (1, 3, 6)

# Tolerances: the comparisons with a closed form, a hand derivation or a NumPy solve measure at
# round-off here (jaxlib 0.12.0.1: rel_err 0 ... 7e-16, assert_allclose at most 4e-13 relative,
# the constraint residuals ≤ 2e-15 of their scale), so their 1e-9 ... 1e-15 bounds are left as
# they are: a factor for other LAPACK/XLA builds, not a measurement to tighten to.


def _random_state(rng, n):
    theta = rng.uniform(-np.pi, np.pi, n)
    thetadot = rng.normal(0.0, 1.5, n)
    return theta, thetadot


def _random_quadratic(rng, n):
    a1 = rng.uniform(0.5, 3.0)
    a2 = rng.uniform(0.5, 3.0)
    a12 = rng.uniform(0.1, 0.9) * np.sqrt(a1 * a2)
    theta_f = rng.uniform(-2 * np.pi, 2 * np.pi, n)
    return px.QuadraticLyapunov(theta_f, a1, a2, a12)


def _random_spd(rng, n):
    B = rng.normal(size=(n, n))
    return B @ B.T + n * np.eye(n)


def _MQ(p, theta, thetadot):
    M = np.asarray(px.mass_matrix(p, theta))
    Q = np.asarray(px.generalized_forces(p, theta, thetadot))
    return M, Q


def _kkt(M, Q, A, b, N):
    """min QcᵀNQc s.t. A M⁻¹(Qc + Q) = b, by the KKT system (NumPy)."""
    A = np.atleast_2d(A)
    b = np.atleast_1d(b)
    n, m = M.shape[0], A.shape[0]
    C = A @ np.linalg.inv(M)
    K = np.block([[2 * N, C.T], [C, np.zeros((m, m))]])
    rhs = np.concatenate([np.zeros(n), b - C @ Q])
    return np.linalg.solve(K, rhs)[:n], C


# --------------------------------------------------------------------------------------------
# Eq. (34) with N = M^-1 is Eq. (36)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", N_BODIES)
def test_eq34_with_inverse_mass_is_eq36(rng, n):
    for trial in range(4):
        p = random_pendulum(rng, n, damped=bool(trial % 2))
        V = _random_quadratic(rng, n)
        theta, thetadot = _random_state(rng, n)
        M, Q = _MQ(p, theta, thetadot)
        A, b = (np.asarray(x) for x in px.lyapunov_constraint(V, theta, thetadot))
        Minv = np.linalg.inv(M)
        Minv = 0.5 * (Minv + Minv.T)
        # Eq. (36) by hand
        q36 = A * (b - A @ np.linalg.solve(M, Q)) / (A @ np.linalg.solve(M, A))
        qc_none, _ = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), A, b)
        qc_n, _ = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), A, b, N=Minv)
        assert rel_err(qc_none, q36) <= 1e-10
        assert rel_err(qc_n, qc_none) <= 1e-10
        # and through the controller
        c_none = px.LyapunovController(V, delta=0.0)(p, theta, thetadot)
        c_n = px.LyapunovController(V, N=Minv, delta=0.0)
        # a constant N = M^-1(theta) only equals M^-1 at this theta
        assert rel_err(c_n(p, theta, thetadot), c_none) <= 1e-10
        assert rel_err(c_none, q36) <= 1e-10


# --------------------------------------------------------------------------------------------
# Minimum-cost property: Q_c solves the KKT system of Eq. (33)
# --------------------------------------------------------------------------------------------


def _check_min_cost(rng, qc, M, Q, A, b, N):
    qk, C = _kkt(M, Q, A, b, N)
    qc = np.asarray(qc)
    assert rel_err(qc, qk) <= 1e-9, (qc, qk)
    # feasible
    np.testing.assert_allclose(
        C @ (qc + Q), np.atleast_1d(b), rtol=1e-9, atol=1e-9 * np.abs(C @ Q).max()
    )
    # any other feasible force costs more: perturb in the null space of C
    _, _, vt = np.linalg.svd(C)
    null = vt[C.shape[0] :].T
    cost = qc @ N @ qc
    for _ in range(5):
        dq = null @ rng.normal(size=null.shape[1])
        dq *= 1e-3 * (1 + np.linalg.norm(qc)) / np.linalg.norm(dq)
        other = qc + dq
        assert np.allclose(
            C @ (other + Q), np.atleast_1d(b), rtol=1e-8, atol=1e-8 * (1 + np.abs(b).max())
        )
        assert other @ N @ other > cost


@pytest.mark.parametrize("n", (2, 4, 7))
def test_constant_N_is_kkt_minimum(rng, n):
    for _trial in range(3):
        p = random_pendulum(rng, n, damped=True)
        V = _random_quadratic(rng, n)
        theta, thetadot = _random_state(rng, n)
        N = _random_spd(rng, n)
        M, Q = _MQ(p, theta, thetadot)
        A, b = (np.asarray(x) for x in px.lyapunov_constraint(V, theta, thetadot))
        qc, _ = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), A, b, N=N)
        _check_min_cost(rng, qc, M, Q, A, b, N)
        ctrl = px.LyapunovController(V, N=N, delta=0.0)
        _check_min_cost(rng, ctrl(p, theta, thetadot), M, Q, A, b, N)


@pytest.mark.parametrize("m", (2, 3))
def test_several_constraints_kkt_minimum(rng, m):
    n = 6
    for _trial in range(3):
        p = random_pendulum(rng, n, damped=True)
        theta, thetadot = _random_state(rng, n)
        M, Q = _MQ(p, theta, thetadot)
        A = rng.normal(size=(m, n))
        b = rng.normal(size=m)
        for N in (None, _random_spd(rng, n)):
            qc, lam = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), A, b, N=N)
            assert np.asarray(lam).shape == (m,)
            Nn = np.linalg.inv(M) if N is None else N
            _check_min_cost(rng, qc, M, Q, A, b, 0.5 * (Nn + Nn.T))


def test_redundant_constraints_pseudo_inverse(rng):
    """A repeated (consistent) row makes K singular: Q_c is the K⁺ solution, the same as for
    the single row; a Tikhonov guard mu gives (K² + mu²)⁻¹K r."""
    n = 5
    p = random_pendulum(rng, n, damped=True)
    theta, thetadot = _random_state(rng, n)
    M, Q = _MQ(p, theta, thetadot)
    a = rng.normal(size=n)
    b = rng.normal()
    q1, _ = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), a, b)
    for N in (None, _random_spd(rng, n)):
        q1, _ = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), a, b, N=N)
        q2, lam2 = px.fundamental_control(
            jnp.asarray(M), jnp.asarray(Q), np.stack([a, 2 * a]), np.array([b, 2 * b]), N=N
        )
        assert np.all(np.isfinite(np.asarray(lam2)))
        assert rel_err(q2, q1) <= 1e-9
    # Tikhonov-guarded multi-row value against its formula
    A = rng.normal(size=(2, n))
    bb = rng.normal(size=2)
    mu = 0.3
    W = np.linalg.solve(M, A.T)
    K = A @ W
    r = bb - A @ np.linalg.solve(M, Q)
    lam_ref = np.linalg.solve(K @ K + mu**2 * np.eye(2), K @ r)
    qc, lam = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), A, bb, mu=mu)
    assert rel_err(lam, lam_ref) <= 1e-10
    assert rel_err(qc, A.T @ lam_ref) <= 1e-10
    # single row: λ = k r / (k² + mu²)
    k = a @ np.linalg.solve(M, a)
    r1 = b - a @ np.linalg.solve(M, Q)
    _, lam1 = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), a, b, mu=mu)
    np.testing.assert_allclose(float(lam1[0]), k * r1 / (k * k + mu**2), rtol=1e-12)


def test_state_dependent_N_is_kkt_minimum(rng):
    n = 5
    B = rng.normal(size=(n, n))

    def N_of(theta):
        # SPD for every theta
        D = jnp.diag(1.0 + jnp.sin(theta) ** 2)
        Bt = jnp.asarray(B) * jnp.cos(theta)[None, :]
        return Bt @ Bt.T + D

    for _trial in range(3):
        p = random_pendulum(rng, n, damped=True)
        V = _random_quadratic(rng, n)
        theta, thetadot = _random_state(rng, n)
        ctrl = px.LyapunovController(V, N=N_of, delta=0.0)
        qc = ctrl(p, theta, thetadot)
        M, Q = _MQ(p, theta, thetadot)
        A, b = (np.asarray(x) for x in px.lyapunov_constraint(V, theta, thetadot))
        N = np.asarray(N_of(jnp.asarray(theta)))
        _check_min_cost(rng, qc, M, Q, A, b, N)
        # it really depends on theta: a constant N frozen elsewhere gives another force
        other = px.LyapunovController(V, N=np.asarray(N_of(jnp.asarray(theta) + 0.7)), delta=0.0)
        assert rel_err(other(p, theta, thetadot), qc) > 1e-6


def test_kkt_check_detects_wrong_sign(rng):
    """The KKT reference is sharp: −Q_c (a sign error) and Q_c from another N both fail it."""
    n = 4
    p = random_pendulum(rng, n, damped=True)
    V = _random_quadratic(rng, n)
    theta, thetadot = _random_state(rng, n)
    M, Q = _MQ(p, theta, thetadot)
    A, b = (np.asarray(x) for x in px.lyapunov_constraint(V, theta, thetadot))
    N = _random_spd(rng, n)
    qc, _ = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), A, b, N=N)
    qk, _ = _kkt(M, Q, A, b, N)
    assert rel_err(qc, qk) <= 1e-9
    assert rel_err(-np.asarray(qc), qk) > 1e-3
    qc_other, _ = px.fundamental_control(jnp.asarray(M), jnp.asarray(Q), A, b, N=np.eye(n))
    assert rel_err(qc_other, qk) > 1e-3


# --------------------------------------------------------------------------------------------
# Lyapunov functions: A, b by hand
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", N_BODIES)
def test_quadratic_lyapunov_hand_derivation(rng, n):
    for _ in range(4):
        a1, a2 = rng.uniform(0.3, 3.0, 2)
        a12 = rng.uniform(-0.9, 0.9) * np.sqrt(a1 * a2)
        theta_f = rng.uniform(-4, 4, n)
        alpha = rng.uniform(0.2, 3.0)
        theta, thetadot = _random_state(rng, n)
        e = theta - theta_f
        Vhand = 0.5 * a1 * e @ e + 0.5 * a2 * thetadot @ thetadot + a12 * thetadot @ e
        c = a1 * a2 - a12**2
        for al in (None, alpha):
            if al is None and a12 <= 0:
                continue
            V = px.QuadraticLyapunov(theta_f, a1, a2, a12, alpha=al)
            alpha_used = 2 * a12 / a2 if al is None else al
            np.testing.assert_allclose(float(V.alpha), alpha_used, rtol=1e-15)
            v = float(V(jnp.asarray(theta), jnp.asarray(thetadot)))
            np.testing.assert_allclose(v, Vhand, rtol=1e-13, atol=1e-13)
            A, b = px.lyapunov_constraint(V, theta, thetadot)
            A_hand = a2 * thetadot + a12 * e
            b_hand = -(a1 * e + a12 * thetadot) @ thetadot - alpha_used * Vhand
            np.testing.assert_allclose(np.asarray(A), A_hand, rtol=1e-13, atol=1e-13)
            np.testing.assert_allclose(float(b), b_hand, rtol=1e-12, atol=1e-12 * (1 + abs(Vhand)))
            # a2 V = |A|^2/2 + c|e|^2/2 (docs/paper-notes.md, 'The singular manifold')
            np.testing.assert_allclose(a2 * v, 0.5 * A_hand @ A_hand + 0.5 * c * e @ e, rtol=1e-12)
            np.testing.assert_allclose(float(V.c), c, rtol=1e-14)


def test_quadratic_alpha_default_and_consistency(rng):
    """α = 2a12/a2 makes b = 0 wherever A = 0 (the consistency argument of Sect. 3.2)."""
    n = 5
    V = px.QuadraticLyapunov(rng.normal(size=n), 1.3, 0.7, 0.4)
    np.testing.assert_allclose(float(V.alpha), 2 * 0.4 / 0.7, rtol=1e-15)
    theta = rng.normal(size=n)
    thetadot = -(0.4 / 0.7) * (theta - np.asarray(V.theta_f))
    A, b = px.lyapunov_constraint(V, theta, thetadot)
    assert np.max(np.abs(np.asarray(A))) < 1e-14
    assert abs(float(b)) < 1e-13 * float(V(theta, thetadot)) + 1e-15
    # any other alpha is inconsistent there: b = (α_default − α) V ≠ 0
    V2 = px.QuadraticLyapunov(V.theta_f, 1.3, 0.7, 0.4, alpha=2.0)
    _, b2 = px.lyapunov_constraint(V2, theta, thetadot)
    np.testing.assert_allclose(
        float(b2), (2 * 0.4 / 0.7 - 2.0) * float(V(theta, thetadot)), rtol=1e-12
    )


def test_scalar_theta_f_broadcast():
    V = px.QuadraticLyapunov(np.pi, n=4)
    np.testing.assert_array_equal(np.asarray(V.theta_f), np.full(4, np.pi))


@pytest.mark.parametrize("n", (2, 5))
def test_custom_lyapunov_hand_derivation(rng, n):
    w = rng.uniform(0.5, 2.0, n)
    a1, a2, a12 = 1.5, 1.0, 0.4
    theta_f = rng.normal(size=n)
    alpha = 0.9

    def weighted(theta, thetadot, params):
        e = theta - params["theta_f"]
        return (
            0.5 * a1 * e @ (params["w"] * e) + 0.5 * a2 * thetadot @ thetadot + a12 * thetadot @ e
        )

    def quartic(theta, thetadot):
        e = theta - theta_f
        return (
            0.5 * a1 * e @ e + 0.5 * a2 * thetadot @ thetadot + a12 * thetadot @ e
            + 0.25 * jnp.sum(e**4)
        )  # fmt: skip

    Vw = px.CustomLyapunov(
        weighted, alpha, params={"w": jnp.asarray(w), "theta_f": jnp.asarray(theta_f)}
    )
    Vq = px.CustomLyapunov(quartic, alpha)
    for _ in range(4):
        theta, thetadot = _random_state(rng, n)
        e = theta - theta_f
        # weighted quadratic
        vw = 0.5 * a1 * e @ (w * e) + 0.5 * a2 * thetadot @ thetadot + a12 * thetadot @ e
        A, b = px.lyapunov_constraint(Vw, theta, thetadot)
        np.testing.assert_allclose(np.asarray(A), a2 * thetadot + a12 * e, rtol=1e-13, atol=1e-13)
        dVdth = a1 * w * e + a12 * thetadot
        np.testing.assert_allclose(float(b), -dVdth @ thetadot - alpha * vw, rtol=1e-12, atol=1e-12)
        # quartic term
        vq = (
            0.5 * a1 * e @ e
            + 0.5 * a2 * thetadot @ thetadot
            + a12 * thetadot @ e
            + 0.25 * np.sum(e**4)
        )
        A, b = px.lyapunov_constraint(Vq, theta, thetadot)
        np.testing.assert_allclose(np.asarray(A), a2 * thetadot + a12 * e, rtol=1e-13, atol=1e-13)
        dVdth = a1 * e + e**3 + a12 * thetadot
        np.testing.assert_allclose(float(b), -dVdth @ thetadot - alpha * vq, rtol=1e-12, atol=1e-12)
        # and the controller enforces it
        p = random_pendulum(rng, n, damped=True)
        d = px.LyapunovController(Vq, delta=0.0).diagnostics(p, theta, thetadot)
        M, Q = _MQ(p, theta, thetadot)
        thdd = np.linalg.solve(M, Q + np.asarray(d.Q_c))
        scale = np.linalg.norm(A) * np.linalg.norm(thdd) + abs(float(b))
        assert abs(np.asarray(A) @ thdd - float(b)) <= 1e-10 * scale


# --------------------------------------------------------------------------------------------
# The constraint A θ̈ = b is enforced
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", (1, 3, 10))
def test_constraint_enforced(rng, n):
    for trial in range(5):
        p = px.paper_pendulum(n) if trial == 0 else random_pendulum(rng, n, damped=True)
        V = _random_quadratic(rng, n)
        theta, thetadot = _random_state(rng, n)
        A, b = (np.asarray(x) for x in px.lyapunov_constraint(V, theta, thetadot))
        assert np.linalg.norm(A) > 1e-3  # far from A = 0
        for delta in (0.0, 1e-15):
            d = px.LyapunovController(V, delta=delta).diagnostics(p, theta, thetadot)
            M, Q = _MQ(p, theta, thetadot)
            thdd = np.linalg.solve(M, Q + np.asarray(d.Q_c))
            v = float(V(theta, thetadot))
            scale = np.linalg.norm(A) * np.linalg.norm(thdd) + abs(b) + float(V.alpha) * v
            assert abs(A @ thdd - b) <= 1e-10 * scale
            np.testing.assert_allclose(
                np.asarray(d.thetadd), thdd, rtol=1e-10, atol=1e-10 * np.abs(thdd).max()
            )
            assert abs(float(d.residual)) <= 1e-10 * scale
            np.testing.assert_allclose(float(d.V), v, rtol=1e-14)
            np.testing.assert_allclose(float(d.norm_A), np.linalg.norm(A), rtol=1e-14)
            # off the sliding band (σ = 0) the default guard's force is Eq. (36): the Tikhonov
            # guard's with the same δ, to round-off (docs/control.md). Measured: bit for bit at
            # n = 1, 3 and for 3 of the 5 pendulums at n = 10, the others 4.5e-16 (Q_c) and
            # 1.0e-15 (θ̈) apart: the two guards' programs round differently, not "to the bit"
            t = px.LyapunovController(V, delta=delta, guard="tikhonov").diagnostics(
                p, theta, thetadot
            )
            assert float(d.slide) == 0.0
            assert rel_err(d.Q_c, t.Q_c) <= 5e-15
            assert rel_err(d.thetadd, t.thetadd) <= 5e-15
            # Eq. (36)'s multiplier: Q_c = A^T λ
            np.testing.assert_allclose(
                np.asarray(d.Q_c), A * float(d.lam), rtol=1e-12, atol=1e-12 * np.abs(d.Q_c).max()
            )


# --------------------------------------------------------------------------------------------
# Finite values and gradients at and near A = 0
# --------------------------------------------------------------------------------------------


def _qc_objective(p, delta):
    def f(theta, thetadot, gains, theta_f):
        a1, a2, a12 = gains
        V = px.QuadraticLyapunov(theta_f, a1, a2, a12)
        qc = px.LyapunovController(V, delta=delta)(p, theta, thetadot)
        return jnp.sum(qc**2)

    return jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2)))


def _singular_states(rng, n, gains):
    a1, a2, a12 = gains
    theta_f = rng.uniform(-4, 4, n)
    zero = np.zeros(n)
    th = rng.normal(size=n)
    on_manifold = -(a12 / a2) * (th - theta_f)
    u = rng.normal(size=n)
    u /= np.linalg.norm(u)
    return theta_f, {
        "target": (theta_f.copy(), zero),
        "near_target": (theta_f + 1e-8 * u, 1e-8 * rng.normal(size=n)),
        "manifold": (th, on_manifold),
        "near_manifold": (th, on_manifold + 1e-10 * u),
    }


@pytest.mark.parametrize("delta", (0.0, 1e-15, 1e-12))
@pytest.mark.parametrize("n", (1, 4))
def test_finite_values_and_gradients_at_singular_manifold(rng, n, delta):
    gains = (1.0, 1.0, 0.5)
    p = random_pendulum(rng, n, damped=True)
    f = _qc_objective(p, delta)
    theta_f, states = _singular_states(rng, n, gains)
    for name, (theta, thetadot) in states.items():
        V = px.QuadraticLyapunov(theta_f, *gains)
        A, _ = px.lyapunov_constraint(V, theta, thetadot)
        if name == "manifold":
            assert np.max(np.abs(np.asarray(A))) < 1e-14 and float(V(theta, thetadot)) > 0.01
        val, (g_th, g_thd, g_gains) = f(
            jnp.asarray(theta),
            jnp.asarray(thetadot),
            tuple(jnp.asarray(g) for g in gains),
            jnp.asarray(theta_f),
        )
        for what, x in (
            ("value", val),
            ("d/dtheta", g_th),
            ("d/dthetadot", g_thd),
            ("d/dgains", g_gains),
        ):
            assert np.all(np.isfinite(np.asarray(x))), f"{name}: {what} not finite: {x}"
        d = px.LyapunovController(V, delta=delta).diagnostics(p, theta, thetadot)
        for field in ("V", "A", "b", "norm_A", "lam", "Q_c", "thetadd", "residual"):
            assert np.all(np.isfinite(np.asarray(getattr(d, field)))), (name, field)


def test_control_near_manifold_is_bounded(rng):
    """Just off A = 0 the control stays bounded (0/0 with a finite limit), not blowing up:
    10^-4 and 10^-6 off the manifold it is within a few % of the control 10^-3 off it."""
    n = 4
    p = random_pendulum(rng, n, damped=True)
    theta_f, states = _singular_states(rng, n, (1.0, 1.0, 0.5))
    V = px.QuadraticLyapunov(theta_f, 1.0, 1.0, 0.5)
    theta, thd = states["manifold"]
    u = rng.normal(size=n)
    ref = px.LyapunovController(V, delta=0.0)(p, theta, thd + 1e-3 * u)
    for h in (1e-4, 1e-6):
        qc = px.LyapunovController(V, delta=1e-15)(p, theta, thd + h * u)
        assert np.all(np.isfinite(np.asarray(qc)))
        # measured 3.5e-2 (h = 1e-4) and 3.9e-2 (1e-6): max |Q_c| 160.7 and 160.0 against
        # 166.4 at h = 1e-3, and 160.017 on A = 0 itself (the bound was max |Q_c| < 1e3 (1 +
        # max |ref|), 6,000 times the measured 0.96 (1 + max |ref|))
        assert rel_err(qc, ref) <= 0.1, rel_err(qc, ref)


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


def test_quadratic_lyapunov_bad_input():
    with pytest.raises(ValueError, match="a1"):
        px.QuadraticLyapunov(np.zeros(3), a1=0.0)
    with pytest.raises(ValueError, match="a1"):
        px.QuadraticLyapunov(np.zeros(3), a1=-1.0)
    with pytest.raises(ValueError, match=r"a1\*a2 > a12\*\*2"):
        px.QuadraticLyapunov(np.zeros(3), a1=1.0, a2=1.0, a12=1.0)
    with pytest.raises(ValueError, match=r"a1\*a2 > a12\*\*2"):
        px.QuadraticLyapunov(np.zeros(3), a1=1.0, a2=1.0, a12=-2.0)
    with pytest.raises(ValueError, match=r"a1\*a2|a2"):
        px.QuadraticLyapunov(np.zeros(3), a1=1.0, a2=-1.0, a12=0.0)
    with pytest.raises(ValueError, match=r"theta_f.*\(10,\).*\(9,\)"):
        px.QuadraticLyapunov(np.zeros(9), n=10)
    with pytest.raises(ValueError, match="theta_f"):
        px.QuadraticLyapunov(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="theta_f.*finite"):
        px.QuadraticLyapunov(np.array([0.0, np.nan, 1.0]))
    with pytest.raises(ValueError, match="theta_f.*finite"):
        px.QuadraticLyapunov(np.array([0.0, np.inf]))
    with pytest.raises(ValueError, match="alpha"):
        px.QuadraticLyapunov(np.zeros(3), alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
        px.QuadraticLyapunov(np.zeros(3), alpha=-1.0)
    # the default alpha = 2 a12 / a2 is not positive for a12 <= 0: must be rejected
    with pytest.raises(ValueError, match="alpha"):
        px.QuadraticLyapunov(np.zeros(3), a12=-0.5)
    with pytest.raises(ValueError, match="alpha"):
        px.CustomLyapunov(lambda th, thd: th @ th + thd @ thd, alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
        px.CustomLyapunov(lambda th, thd: th @ th + thd @ thd, alpha=np.nan)
    with pytest.raises(ValueError, match="fn"):
        px.CustomLyapunov("not callable", alpha=1.0)


def test_controller_bad_input(rng):
    V = px.QuadraticLyapunov(np.zeros(3))
    N = _random_spd(rng, 3)
    bad = N.copy()
    bad[0, 1] += 0.1
    with pytest.raises(ValueError, match="N.*not symmetric"):
        px.LyapunovController(V, N=bad)
    with pytest.raises(ValueError, match="N.*eigenvalue"):
        px.LyapunovController(V, N=np.diag([1.0, -1.0, 2.0]))
    with pytest.raises(ValueError, match="N.*eigenvalue"):
        px.LyapunovController(V, N=np.diag([1.0, 0.0, 2.0]))
    with pytest.raises(ValueError, match="N.*square"):
        px.LyapunovController(V, N=np.ones((3, 2)))
    with pytest.raises(ValueError, match="delta"):
        px.LyapunovController(V, delta=-1e-12)
    with pytest.raises(ValueError, match="delta"):
        px.LyapunovController(V, delta=np.nan)
    with pytest.raises(ValueError, match="V"):
        px.LyapunovController(lambda th, thd: th @ th)
    # valid ones construct
    px.LyapunovController(V, N=N)
    px.LyapunovController(V, delta=0.0)


@pytest.mark.parametrize("name", ("k", "eps", "beta"))
@pytest.mark.parametrize("value", (0.0, -1.0, np.inf, np.nan))
def test_sliding_mode_bad_input(name, value):
    with pytest.raises(ValueError, match=name):
        px.SlidingModeController(**{name: value})


def test_sliding_mode_law(rng):
    smc = px.SlidingModeController(k=7.0, eps=2e-4, beta=3e3)
    e, edot = rng.normal(size=4), rng.normal(size=4)
    np.testing.assert_allclose(
        np.asarray(smc.sliding_variable(e, edot)), edot + 7.0 * e, rtol=1e-15
    )
    np.testing.assert_allclose(np.asarray(smc(e, edot)), -3e3 / 2e-4 * (edot + 7.0 * e), rtol=1e-14)
    np.testing.assert_allclose(float(smc.bound_e), 2e-4 / 7.0, rtol=1e-15)
    np.testing.assert_allclose(float(smc.bound_edot), 4e-4, rtol=1e-15)
    d = px.SlidingModeController()
    assert (float(d.k), float(d.eps), float(d.beta)) == (10.0, 1e-4, 1e5)


def test_state_dependent_N_not_spd_raises():
    p = px.paper_pendulum(3)
    V = px.QuadraticLyapunov(np.pi, n=3)
    ctrl = px.LyapunovController(V, N=lambda th: -jnp.eye(3))
    with pytest.raises(Exception, match="not SPD"):
        jax.block_until_ready(ctrl(p, jnp.zeros(3), jnp.zeros(3)))


def test_numerical_inverse_mass_accepted_as_N():
    """Eq. (34) with N = M⁻¹ computed numerically (the paper pendulum at its static
    equilibrium) must be accepted and reproduce Eq. (36)."""
    p = px.paper_pendulum()
    theta = px.static_equilibrium(p)
    thetadot = jnp.zeros(10)
    Minv = np.linalg.inv(np.asarray(px.mass_matrix(p, theta)))
    assert np.max(np.abs(Minv - Minv.T)) <= 1e-15 * np.max(np.abs(Minv))  # symmetric to round-off
    V = px.QuadraticLyapunov(np.pi, n=10)
    ctrl = px.LyapunovController(V, N=Minv)
    ref = px.LyapunovController(V)(p, theta, thetadot)
    assert rel_err(ctrl(p, theta, thetadot), ref) <= 1e-10


def test_default_delta():
    V = px.QuadraticLyapunov(np.zeros(2))
    assert float(px.LyapunovController(V).delta) == 1e-15


# --------------------------------------------------------------------------------------------
# The exact guard: A θ̈ = b to round-off inside the guarded layer, Eq. (36) outside it
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("weighted", (False, True))
def test_exact_guard_keeps_the_constraint_on_and_near_the_manifold(rng, weighted):
    n = 4
    p = random_pendulum(rng, n, damped=True)
    theta_f, states = _singular_states(rng, n, (1.0, 1.0, 0.5))
    V = px.QuadraticLyapunov(theta_f, 1.0, 1.0, 0.5)
    N = _random_spd(rng, n) if weighted else None
    theta, thd = states["manifold"]
    u = rng.normal(size=n)
    u /= np.linalg.norm(u)
    delta = 1e-12
    for h in (0.0, 1e-12, 1e-9, 1e-7, 1e-3):
        x = thd + h * u
        v = float(V(theta, x))
        ex = px.LyapunovController(V, N=N, delta=delta, guard="exact").diagnostics(p, theta, x)
        tk = px.LyapunovController(V, N=N, delta=delta, guard="tikhonov").diagnostics(p, theta, x)
        M, Q = _MQ(p, theta, x)
        A, b = (np.asarray(y) for y in px.lyapunov_constraint(V, theta, x))
        thdd = np.linalg.solve(M, Q + np.asarray(ex.Q_c))
        # A θ̈ - b, relative to α V (b ~ αV - αV cancels near A = 0)
        assert abs(A @ thdd - b) <= 1e-10 * v, (h, A @ thdd - b)
        assert abs(float(ex.residual)) <= 1e-10 * v
        assert np.all(np.isfinite(np.asarray(ex.Q_c)))
        k = float(A @ np.linalg.solve(M, A if N is None else np.linalg.solve(N, A)))
        if 0 < k <= 1e-3 * delta * v:  # deep in the layer: Tikhonov lets the constraint go
            assert abs(float(tk.residual)) > 1e3 * abs(float(ex.residual)) + 1e-14 * v
        if k >= 1e6 * delta * v:  # outside it: the minimum-norm force of Eq. (34)
            np.testing.assert_allclose(np.asarray(ex.Q_c), np.asarray(tk.Q_c), rtol=1e-9)


def test_exact_guard_finite_gradients_and_fallbacks(rng):
    n = 3
    p = random_pendulum(rng, n, damped=True)
    theta_f, states = _singular_states(rng, n, (1.0, 1.0, 0.5))

    def f(theta, thetadot, a12):
        V = px.QuadraticLyapunov(theta_f, 1.0, 1.0, a12)
        return jnp.sum(px.LyapunovController(V, guard="exact")(p, theta, thetadot) ** 2)

    g = jax.jit(jax.grad(f, argnums=(0, 1, 2)))
    for theta, thd in states.values():
        out = g(jnp.asarray(theta), jnp.asarray(thd), jnp.asarray(0.5))
        assert all(np.all(np.isfinite(np.asarray(x))) for x in out)
    # a user V has no split: the exact guard falls back to Tikhonov (same force)
    Vc = px.CustomLyapunov(lambda th, thd: 0.5 * jnp.sum((th - theta_f) ** 2 + thd**2), alpha=1.0)
    theta, thd = states["near_manifold"]
    a = px.LyapunovController(Vc, guard="exact")(p, theta, thd)
    b = px.LyapunovController(Vc, guard="tikhonov")(p, theta, thd)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="guard"):
        px.LyapunovController(px.QuadraticLyapunov(theta_f), guard="clip")
    with pytest.raises(ValueError, match="guard"):
        px.fundamental_control(jnp.eye(2), jnp.ones(2), jnp.ones(2), 1.0, guard="clip")
