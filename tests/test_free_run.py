"""The free (uncontrolled) pendulum, `simulate(p, None, ...)`, and the per-state measures on a
batch of states — on a pendulum that is not the paper's: four bodies cut from mixed polygons
(`helpers.polygon_pendulum`), every body with its own m, J, l, b and psi."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
from helpers import polygon_pendulum

import pendax as px

THETA0 = np.array([1.2, -0.4, 2.0, 0.3])
THETADOT0 = np.array([0.0, 1.0, -1.0, 0.5])
TIGHT = dict(rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def undamped_run():
    return px.simulate(polygon_pendulum(), None, THETA0, THETADOT0, 10.0, **TIGHT)


@pytest.fixture(scope="module")
def damped():
    return polygon_pendulum(c_hat=[0.05, 0.02, 0.03, 0.01], d_hat=[0.01, 0.0, 0.005, 0.002])


def test_the_pendulum_is_not_the_papers():
    p = polygon_pendulum()
    assert p.n == 4
    for field in ("m", "J", "l", "b", "psi"):  # every body its own value
        assert len(set(np.round(np.asarray(getattr(p, field)), 6))) == 4, field


def test_free_run_conserves_energy_without_damping(undamped_run):
    r = undamped_run
    assert bool(r.success) and r.message == ""
    E = np.asarray(r.energy)
    scale = float(np.max(np.abs(px.kinetic_energy(polygon_pendulum(), r.theta, r.thetadot))))
    drift = float(np.max(np.abs(E - E[0])))
    # measured: 3.5e-8 J over 10 s (rtol 1e-10, atol 1e-12, Rodas5P, 9,419 steps), against a
    # kinetic energy of up to 68 J (body 4 spins through 34 rad): the bound is 10x that
    assert drift <= 3.5e-7, drift
    assert scale > 10.0
    assert np.all(np.asarray(r.dissipation) == 0.0)
    # the run swings: it is a real test of the energy, not a pendulum at rest
    assert float(np.ptp(np.asarray(r.theta[:, 3]))) > 1.0


def test_the_model_pages_own_pendulum_conserves_energy():
    """docs/model.md's `mine` (its code as written) run free for 10 s from rest: E constant to
    about 3e-8 J, as the page says."""
    plate = px.polygon_body(
        [[0, 0], [0.3, 0], [0.3, 0.05], [0, 0.05]],
        upper_hinge=[0.0, 0.025], lower_hinge=[0.3, 0.025], thickness=0.01, density=2700,
    )  # fmt: skip
    tri = px.polygon_body(
        [[0, 0], [0.2, -0.1], [0.2, 0.1]],
        upper_hinge=[0, 0], lower_hinge=[0.2, 0.0], thickness=0.01, density=7850,
    )  # fmt: skip
    mine = px.Pendulum.from_bodies([plate, tri, plate, tri])
    free = px.simulate(mine, None, [1.2, -0.4, 2.0, 0.3], t1=10.0, rtol=1e-10, atol=1e-12)
    assert bool(free.success)
    E = np.asarray(px.energy(mine, free.theta, free.thetadot))
    drift = float(np.max(np.abs(E - E[0])))
    # measured 2.6e-8 J (15,877 steps), with a kinetic energy of up to 14.6 J
    assert drift <= 1e-7, drift
    assert float(np.max(np.asarray(px.kinetic_energy(mine, free.theta, free.thetadot)))) > 10.0


def test_free_run_controller_fields(undamped_run):
    r = undamped_run
    assert r.theta.shape == r.Q_c.shape == (1001, 4)
    for name in ("Q_c", "V", "norm_A", "lam", "residual", "slide"):
        assert np.all(np.asarray(getattr(r, name)) == 0.0), name
    for leaf in (r.theta, r.thetadot, r.energy, r.dissipation, r.V_error):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(r.V_error) == 0.0 and float(r.V_tol) == np.inf
    assert bool(r.constraint_held) and bool(r.solved)
    np.testing.assert_array_equal(r.theta[0], THETA0)
    np.testing.assert_array_equal(r.thetadot[0], THETADOT0)


def test_free_run_power_balance_with_damping(damped):
    # E(t) - E(0) = -int_0^t dissipation dt: the saved rate on a 1 ms grid, Simpson's rule
    r = px.simulate(damped, None, THETA0, THETADOT0, 3.0, dt_save=1e-3, **TIGHT)
    assert bool(r.success)
    E, D, t = (np.asarray(x) for x in (r.energy, r.dissipation, r.t))
    assert np.all(D >= 0)
    lost = E[0] - E
    idx = np.arange(0, len(t), 500)  # every 0.5 s (an even number of 1 ms intervals)
    integral = np.array([scipy.integrate.simpson(D[: i + 1], x=t[: i + 1]) if i else 0.0
                         for i in idx])  # fmt: skip
    err = np.max(np.abs(lost[idx] - integral)) / lost[-1]
    # measured: 1.6e-10 of the 33 J lost over 3 s (1,699 steps); the bound is 10x that
    assert lost[-1] > 10.0
    assert err <= 1.6e-9, err


def test_energy_of_a_batch_equals_the_per_state_loop(damped):
    rng = np.random.default_rng(7)
    th, thd = rng.normal(size=(2, 6, 4))
    p = damped
    per_state = {
        "energy": lambda i: px.energy(p, th[i], thd[i]),
        "kinetic_energy": lambda i: px.kinetic_energy(p, th[i], thd[i]),
        "potential_energy": lambda i: px.potential_energy(p, th[i]),
        "dissipation_rate": lambda i: px.dissipation_rate(p, thd[i]),
        "hinge_positions": lambda i: px.hinge_positions(p, th[i]),
        "cm_positions": lambda i: px.cm_positions(p, th[i]),
    }
    batched = {
        "energy": px.energy(p, th, thd),
        "kinetic_energy": px.kinetic_energy(p, th, thd),
        "potential_energy": px.potential_energy(p, th),
        "dissipation_rate": px.dissipation_rate(p, thd),
        "hinge_positions": px.hinge_positions(p, th),
        "cm_positions": px.cm_positions(p, th),
    }
    for name, fn in per_state.items():
        loop = np.stack([np.asarray(fn(i)) for i in range(6)])
        assert batched[name].shape == loop.shape, name
        np.testing.assert_allclose(batched[name], loop, rtol=1e-14, atol=1e-14, err_msg=name)
    # two leading axes, and one state broadcast against a batch
    E2 = px.energy(p, th.reshape(2, 3, 4), thd.reshape(2, 3, 4))
    np.testing.assert_allclose(E2.reshape(6), batched["energy"], rtol=1e-14)
    np.testing.assert_allclose(
        px.kinetic_energy(p, th[0], thd), [px.kinetic_energy(p, th[0], v) for v in thd], rtol=1e-14
    )
    # one state stays a scalar
    assert px.energy(p, th[0], thd[0]).shape == ()


def test_batched_measures_refuse_the_wrong_number_of_bodies():
    p = polygon_pendulum()
    with pytest.raises(
        ValueError, match=r"theta: expected shape \(n,\) or \(\.\.\., n\) with n = 4"
    ):
        px.energy(p, np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="thetadot: .* got \\(5, 5\\)"):
        px.kinetic_energy(p, np.zeros((5, 4)), np.zeros((5, 5)))
    with pytest.raises(ValueError, match="theta: "):
        px.potential_energy(p, 0.3)


def test_free_run_bad_input_is_refused_before_compute():
    p = polygon_pendulum()
    with pytest.raises(ValueError, match="save_steps: .*controller=None"):
        px.simulate(p, None, THETA0, t1=1.0, save_steps=True)
    with pytest.raises(ValueError, match=r"controller: must be a LyapunovController or None"):
        px.simulate(p, "none", THETA0, t1=1.0)
    with pytest.raises(ValueError, match=r"theta0: expected shape \(4,\)"):
        px.simulate(p, None, THETA0[:3], t1=1.0)
    with pytest.raises(ValueError, match="thetadot0: must be finite"):
        px.simulate(p, None, THETA0, np.array([0, np.nan, 0, 0]), t1=1.0)
    with pytest.raises(ValueError, match="t1: must be positive"):
        px.simulate(p, None, THETA0, t1=-1.0)
    with pytest.raises(ValueError, match="approach_limit: must be positive"):
        px.simulate(p, None, THETA0, t1=1.0, approach_limit=-0.1)
    with pytest.raises(ValueError, match="step_levels: must be a positive integer"):
        px.simulate(p, None, THETA0, t1=1.0, step_levels=0)


def test_controlled_run_energy_follows_the_torques_power(damped):
    # the same fields on a controlled run: dE/dt = thetadot . Q_c - dissipation
    V = px.QuadraticLyapunov(3 * np.pi / 4, a1=2.0, a2=1.0, a12=0.8, n=4)
    r = px.simulate(damped, px.LyapunovController(V), THETA0, t1=0.5, dt_save=1e-3, **TIGHT)
    assert bool(r.success)
    t, E = np.asarray(r.t), np.asarray(r.energy)
    power = np.sum(np.asarray(r.thetadot) * np.asarray(r.Q_c), axis=1) - np.asarray(r.dissipation)
    gained = scipy.integrate.simpson(power, x=t)
    # measured: 1.7e-11 of the 7.3 J that torque and hinges take out over 0.5 s (535 steps); the
    # bound is 10x that
    assert abs(gained) > 1.0
    assert abs(E[-1] - E[0] - gained) <= 1.7e-10 * abs(gained), (E[-1] - E[0], gained)


def test_simulate_under_a_jax_transformation_is_refused_with_the_way_to_a_gradient():
    """`simulate` and `simulate_uncertain` check their inputs and their run on the host, so a
    traced argument (`jax.grad`, `jit`, `vmap`) is refused before any compute with a one-line
    error that names it and points to the tuning problem, not JAX's ConcretizationTypeError
    from deep inside."""
    p = polygon_pendulum()
    ctrl = px.LyapunovController(px.QuadraticLyapunov(3 * np.pi / 4, n=4, a1=2.0, a2=1.0, a12=0.8))

    def run(a12):
        V = px.QuadraticLyapunov(3 * np.pi / 4, n=4, a1=2.0, a2=1.0, a12=a12)
        return px.simulate(p, px.LyapunovController(V), THETA0, t1=1.0).V[-1]

    with pytest.raises(ValueError, match=r"^controller: is traced .* make_problem\(p=") as e:
        jax.grad(run)(0.8)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match=r"^theta0: is traced .* simulate_uncertain"):
        jax.jit(lambda th: px.simulate_uncertain(p, p, ctrl, None, th, t1=1.0).V)(THETA0)
    with pytest.raises(ValueError, match=r"^t1: is traced"):
        jax.vmap(lambda t: px.simulate(p, None, THETA0, t1=t).theta)(jnp.array([1.0, 2.0]))
