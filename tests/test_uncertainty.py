"""The one sampler of actual systems (`UncertaintyModel.sample`, `.corners`), `propose_beta` on
it, and the run results as pytrees."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendax as px


def test_corners_sit_on_the_box_and_scale_mass_and_inertia():
    p = px.paper_pendulum(4)
    model = px.paper_uncertainty(4, 150.0)
    vals, actuals = model.corners(p)
    rho = np.asarray(vals["density"])
    lo, hi = px.PAPER_DENSITY - 150.0, px.PAPER_DENSITY + 150.0
    np.testing.assert_array_equal(rho[0], hi)
    np.testing.assert_array_equal(rho[1], lo)
    np.testing.assert_array_equal(rho[2], [hi, lo, hi, lo])
    np.testing.assert_array_equal(rho[3], [lo, hi, lo, hi])
    scale = rho / px.PAPER_DENSITY
    np.testing.assert_allclose(actuals.m, p.m * scale, rtol=1e-15)
    np.testing.assert_allclose(actuals.J, p.J * scale, rtol=1e-15)
    np.testing.assert_array_equal(actuals.l, np.broadcast_to(p.l, (4, 4)))


def test_corners_need_finite_bounds():
    model = px.UncertaintyModel({"l": px.Normal(0.5, 0.01, low=0.1)})
    with pytest.raises(ValueError, match="finite"):
        model.corners(px.paper_pendulum(3))


def test_sample_does_not_depend_on_the_count():
    p = px.paper_pendulum(3)
    model = px.paper_uncertainty(3)
    key = jax.random.PRNGKey(5)
    few, _ = model.sample(key, p, 3)
    many, _ = model.sample(key, p, 10)
    np.testing.assert_array_equal(few["density"], many["density"][:3])
    np.testing.assert_array_equal(
        px.sample_actual_pendulums(3, 4, seed=5).m, model.sample(key, p, 4)[1].m
    )


def test_propose_beta_is_the_worst_eq53_over_corners_and_draws():
    case = px.paper_case("i", n=3)
    nominal = px.simulate(case.p, case.controller, case.theta0, t1=1.0, dt_save=0.05)
    model = px.paper_uncertainty(3)
    prop = px.propose_beta(case.p, nominal, k=10.0, model=model, samples=3, seed=2, safety=10.0)
    assert prop["samples"] == 4 + 3
    # independently: Eq. (53) along the run for each draw, one state at a time
    vals, pas = model.corners(case.p)
    drawn, more = model.sample(jax.random.PRNGKey(2), case.p, 3)
    dens = np.concatenate([vals["density"], drawn["density"]])
    worst = []
    for rho in dens:
        pa = case.p.with_densities(rho, px.PAPER_DENSITY)
        worst.append(
            max(
                float(px.beta_required(case.p, pa, 10.0, q, th, thd, th, thd))
                for q, th, thd in zip(nominal.Q_c, nominal.theta, nominal.thetadot, strict=True)
            )
        )
    j = int(np.argmax(worst))
    assert prop["beta_worst_estimate"] == pytest.approx(worst[j], rel=1e-12)
    assert prop["beta"] == pytest.approx(10.0 * worst[j], rel=1e-12)
    np.testing.assert_array_equal(prop["worst_params"]["density"], dens[j])


def test_results_are_pytrees_that_pass_through_jit():
    case = px.paper_case("i", n=3)
    res = px.simulate(case.p, case.controller, case.theta0, t1=0.3)
    leaves = jax.tree_util.tree_leaves(res)
    assert any(leaf is res.stats["steps"] for leaf in leaves)
    back = eqx.filter_jit(lambda r: r)(res)
    assert bool(back.success) and int(back.stats["steps"]) == int(res.stats["steps"])
    np.testing.assert_array_equal(back.V, res.V)
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), res, res)
    assert stacked.success.shape == (2,) and bool(jnp.all(stacked.success))
