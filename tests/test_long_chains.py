"""Long chains: the route chosen by n (`CHAIN_MIN_N`), the O(n) Eq. (36) controller against
the dense one, and figures that stay readable at n = 100.

The dense controller (`method="dense"`: M, Q of Eqs. 4-8 and Cholesky) is the reference;
the O(n) one (`method="chain"`) must agree to 1e-12 relative in Q^C, the accelerations, V,
lambda and the residual, and in their JVPs.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_pendulum, slow_after

import pendax as px
from pendax import _chain, _dynamics

TOL = 1e-12
FIELDS = ("Q_c", "thetadd", "V", "lam", "residual", "A", "b", "norm_A")


def rel(a, b, scale=None):
    """Norm-wise relative difference of a from b (against `scale` where given)."""
    a, b = np.asarray(a), np.asarray(b)
    s = np.linalg.norm(b) if scale is None else scale
    return float(np.linalg.norm(a - b) / max(s, 1e-300))


def _setup(rng, n):
    p = random_pendulum(rng, n, damped=True)
    theta = rng.uniform(-np.pi, np.pi, n)
    thetadot = rng.normal(0.0, 1.0, n)
    V = px.QuadraticLyapunov(rng.uniform(-np.pi, np.pi, n), 1.0, 1.5, 0.6)
    return p, jnp.asarray(theta), jnp.asarray(thetadot), V


def _in_layer_delta(p, V, theta, thetadot):
    """delta with k = mu (sigma = 1/2): the exact guard's hand-over term at full weight."""
    M = np.asarray(px.mass_matrix(p, theta))
    A, _ = (np.asarray(x) for x in px.lyapunov_constraint(V, theta, thetadot))
    k = float(A @ np.linalg.solve(M, A))
    return k / float(V(theta, thetadot))


# --------------------------------------------------------------------------------------------
# the route chosen by n
# --------------------------------------------------------------------------------------------


def test_forward_dynamics_route_by_n(rng):
    m = _dynamics.CHAIN_MIN_N
    for n in sorted({1, 3, m, 40} | ({m - 1} if m > 1 else set())):
        p, theta, thetadot, _ = _setup(rng, n)
        tau = jnp.asarray(rng.normal(size=n))
        auto = px.forward_dynamics(p, theta, thetadot, tau)
        dense = px.forward_dynamics(p, theta, thetadot, tau, method="dense")
        chain = px.forward_dynamics(p, theta, thetadot, tau, method="chain")
        ref = chain if n >= m else dense
        np.testing.assert_array_equal(np.asarray(auto), np.asarray(ref))  # the chosen route
        np.testing.assert_array_equal(
            np.asarray(chain), np.asarray(_chain.forward_dynamics(p, theta, thetadot, tau))
        )
        assert rel(chain, dense) <= 1e-12
    with pytest.raises(ValueError, match="method"):
        px.forward_dynamics(p, theta, thetadot, method="sparse")
    with pytest.raises(ValueError, match="method"):
        px.LyapunovController(px.QuadraticLyapunov(np.zeros(2), 1.0, 1.0, 0.5), method="lu")


def test_controller_route_by_n(rng):
    m = _dynamics.CHAIN_MIN_N
    for n in (3, m):
        p, theta, thetadot, V = _setup(rng, n)
        out = {
            k: px.LyapunovController(V, method=k).diagnostics(p, theta, thetadot)
            for k in ("auto", "dense", "chain")
        }
        ref = out["chain" if n >= m else "dense"]
        for f in FIELDS:
            np.testing.assert_array_equal(
                np.asarray(getattr(out["auto"], f)), np.asarray(getattr(ref, f))
            )
    # a given weight N stays on the dense route (Eq. 34)
    N = np.eye(n) * 2.0
    a = px.LyapunovController(V, N=N, method="chain").diagnostics(p, theta, thetadot)
    b = px.LyapunovController(V, N=N, method="dense").diagnostics(p, theta, thetadot)
    np.testing.assert_array_equal(np.asarray(a.Q_c), np.asarray(b.Q_c))


# --------------------------------------------------------------------------------------------
# Eq. (36) in O(n) = Eq. (36) dense
# --------------------------------------------------------------------------------------------


def _compare(d_chain, d_dense):
    for f in ("Q_c", "thetadd", "V", "lam", "A", "b", "norm_A"):
        assert rel(getattr(d_chain, f), getattr(d_dense, f)) <= TOL, f
    # the residual A θ̈ - b is round-off of both routes: measured against |A||θ̈| + |b|
    scale = float(d_dense.norm_A * np.linalg.norm(d_dense.thetadd) + abs(d_dense.b))
    assert rel(d_chain.residual, d_dense.residual, scale) <= TOL
    assert abs(float(d_chain.residual)) <= TOL * scale


@pytest.mark.parametrize("n", slow_after(2, (3, 30, 100)))
@pytest.mark.parametrize("guard", ("tikhonov", "exact"))
def test_chain_controller_matches_dense(rng, n, guard):
    for _ in range(2):
        p, theta, thetadot, V = _setup(rng, n)
        delta = _in_layer_delta(p, V, theta, thetadot) if guard == "exact" else 1e-15
        ctrl = {
            k: px.LyapunovController(V, delta=delta, guard=guard, method=k)
            for k in ("chain", "dense")
        }
        d = {k: c.diagnostics(p, theta, thetadot) for k, c in ctrl.items()}
        _compare(d["chain"], d["dense"])
        if guard == "exact":  # the hand-over term is at full weight: it is being tested
            plain = px.LyapunovController(V, delta=delta, method="chain")
            assert rel(plain(p, theta, thetadot), d["chain"].Q_c) > 1e-3


@pytest.mark.parametrize("n", slow_after(2, (3, 30, 100)))
@pytest.mark.parametrize("guard", ("tikhonov", "exact"))
def test_chain_controller_jvps_match_dense(rng, n, guard):
    p, theta, thetadot, V = _setup(rng, n)
    delta = _in_layer_delta(p, V, theta, thetadot) if guard == "exact" else 1e-15
    dth, dthd = (jnp.asarray(rng.normal(size=n)) for _ in range(2))

    def f(method):
        c = px.LyapunovController(V, delta=delta, guard=guard, method=method)
        return jax.jit(
            lambda th, thd: jax.jvp(lambda a, b: c.diagnostics(p, a, b), (th, thd), (dth, dthd))
        )

    (_, tc), (_, td) = f("chain")(theta, thetadot), f("dense")(theta, thetadot)
    for fld in ("Q_c", "thetadd", "V", "lam"):
        assert rel(getattr(tc, fld), getattr(td, fld)) <= TOL, fld


# --------------------------------------------------------------------------------------------
# figures at n = 3 and n = 100
# --------------------------------------------------------------------------------------------


def _labelled(fig):
    """Every axis labelled; a colour bar by its quantity (with units)."""
    for ax in fig.axes:
        if hasattr(ax, "_colorbar"):
            assert "(" in ax.get_ylabel(), ax.get_ylabel()
        else:
            assert ax.get_xlabel() and ax.get_ylabel(), ax.get_title()


@pytest.mark.parametrize("n", (3, 100))
def test_time_histories_readable_for_any_n(n, tmp_path):
    from pendax import plots

    t = np.linspace(0.0, 25.0, 60)
    theta = np.sin(np.outer(t, np.arange(1, n + 1)) / n)
    figs = (
        plots.plot_angles(t, theta),
        plots.plot_torques(t, 10 * theta),
        plots.plot_errors(t, theta, np.zeros(n)),
    )
    for fig in figs:
        _labelled(fig)
        maps = [c for ax in fig.axes for c in ax.collections if hasattr(c, "get_array")]
        lines = [ln for ax in fig.axes for ln in ax.get_lines()]
        if n > 10:  # one colour map over body index and t, not 100 lines
            assert fig.axes[0].get_ylabel() == "body index" and maps and not lines
            assert maps[0].get_array().size == len(t) * n
        else:
            assert lines and not maps
        plots.plt.close(fig)
    fig = plots.plot_tracking(t, 1e-6 * theta, 1e-5 * theta, 1e-5, 2e-4)  # bodies 1, 5, 10
    _labelled(fig)
    assert fig.axes[0].get_lines()
    plots.plt.close(fig)


@pytest.mark.parametrize("n", (3, 100))
def test_configuration_and_gif_draw_every_body(n, tmp_path):
    from pendax import plots

    p = px.paper_pendulum(n)
    theta = np.linspace(0.0, 2.5, n)  # a curled chain
    fig = plots.plot_configuration(p, theta)
    _labelled(fig)
    ax = fig.axes[0]
    assert len(ax.patches) == n  # every L-body
    hinges = np.asarray(px.hinge_positions(p, theta))
    for pts in [hinges, *(np.asarray(q.get_xy()) for q in ax.patches)]:
        lo, hi = (
            np.array([ax.get_xlim()[0], ax.get_ylim()[0]]),
            np.array([ax.get_xlim()[1], ax.get_ylim()[1]]),
        )
        assert np.all(pts >= lo) and np.all(pts <= hi)
    # the straight chain spans the whole frame's scale (limits grow with the length)
    assert ax.get_xlim()[1] >= float(np.sum(np.asarray(p.l)))
    plots.plt.close(fig)
    plots.animate(p, np.linspace(0, 0.2, 3), np.tile(theta, (3, 1)), tmp_path / "a.gif", fps=5)
    assert (tmp_path / "a.gif").stat().st_size > 0
