"""The one sampler of actual systems (`UncertaintyModel.sample`, `.corners`), `propose_beta` on
it, and the run results as pytrees."""

import json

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


def test_specs_resolve_about_the_nominal_pendulum():
    """`FIELD=DIST` strings: widths about the nominal value (absolute, relative, `+-` or `±`,
    with or without `uniform:`), absolute ranges, normals truncated at 0 for a positive field
    (at 0 for the damping, not at all for psi); the paper's density spec draws the bits of
    `paper_uncertainty`."""
    p = px.paper_pendulum(3)
    l, psi = np.asarray(p.l), np.asarray(p.psi)
    m = px.parse_uncertainty(["l=uniform:±5%", "psi=+-0.01", "density=uniform:7000,8000",
                              "m=normal:6.28,0.1", "c_hat=normal:0.01,0.001",
                              "J=±2.5%", "b=uniform:±0.01"], p)  # fmt: skip
    d = m.dists
    np.testing.assert_array_equal(d["l"].low, l - l * 5 / 100)
    np.testing.assert_array_equal(d["l"].high, l + l * 5 / 100)
    np.testing.assert_array_equal(d["psi"].high, psi + 0.01)
    assert isinstance(d["density"], px.Uniform) and float(d["density"].low) == 7000.0
    assert isinstance(d["m"], px.Normal) and 0 < float(d["m"].low) < 1e-300
    assert float(d["c_hat"].low) == 0.0 and np.isinf(float(d["c_hat"].high))
    np.testing.assert_array_equal(d["J"].low, np.asarray(p.J) * (1 - 0.025))
    assert px.parse_uncertainty(["psi=normal:0.5,0.1"], p).dists["psi"].low == -np.inf
    vals, batch = m.sample(jax.random.PRNGKey(0), p, 200)
    assert np.all(vals["m"] > 0) and np.all(vals["c_hat"] >= 0)
    assert np.all((vals["l"] >= l * 0.95) & (vals["l"] <= l * 1.05))
    np.testing.assert_array_equal(batch.l, vals["l"])
    for hw in (150.0, 37.5):
        a = px.parse_uncertainty([f"density=uniform:±{hw}"], p).sample(jax.random.PRNGKey(3), p, 9)
        b = px.paper_uncertainty(3, hw).sample(jax.random.PRNGKey(3), p, 9)
        np.testing.assert_array_equal(a[0]["density"], b[0]["density"])
        np.testing.assert_array_equal(a[1].m, b[1].m)


@pytest.mark.parametrize(
    "token, message",
    [
        ("l", "expected FIELD=DIST"),
        ("l=", "expected FIELD=DIST"),
        ("mass=uniform:±5%", "unknown field 'mass'; choose from density, m, J"),
        ("l=gauss:1,2", "unknown distribution 'gauss'"),
        ("l=uniform:a,0.6", "LOW 'a' is not a finite number"),
        ("l=uniform:0.5,inf", "HIGH 'inf' is not a finite number"),
        ("l=uniform:±x%", "the width 'x' is not a finite number"),
        ("l=normal:0.57", "normal takes MEAN,STD"),
        ("l=uniform:1,2,3", "uniform takes LOW,HIGH"),
        ("l=normal:±5%", "normal takes MEAN,STD, not a width"),
        ("l=uniform:±0", "the width must be positive, got 0"),
        ("l=uniform:±-5%", "the width must be positive, got -5%"),
        ("l=uniform:±100%", "a relative width must be below 100 %"),
        ("psi=±150%", "a relative width must be below 100 %"),
        ("l=uniform:0.6,0.5", "needs LOW < HIGH, got 0.6 >= 0.5"),
        ("l=uniform:0.5,0.5", "needs LOW < HIGH"),
        ("l=normal:0.57,-0.005", "the std must be positive, got -0.005"),
        ("l=normal:0.57,0", "the std must be positive"),
        ("l=uniform:-0.1,0.6", "l is positive (> 0), but LOW is -0.1"),
        ("density=uniform:0,8000", "density is positive (> 0), but LOW is 0"),
        ("l=normal:-0.57,0.01", "l is positive (> 0), but the mean is -0.57"),
        ("c_hat=normal:-0.01,0.01", "c_hat is non-negative, but the mean is -0.01"),
        ("d_hat=uniform:-1,1", "d_hat is non-negative, but LOW is -1"),
    ],
)
def test_bad_specs_are_refused_naming_the_token(token, message):
    """Each bad spec: a one-line ValueError quoting the token, before any pendulum is needed."""
    with pytest.raises(ValueError) as err:
        px.UncertaintySpec.parse(token)
    text = str(err.value)
    assert "\n" not in text and text.startswith(repr(token)) and message in text, text


def test_specs_refused_against_the_nominal_pendulum():
    """Widths about the nominal value that reach a non-physical value, a relative width of a
    zero nominal value, and a field given twice are refused, naming the token (and the body)."""
    p = px.paper_pendulum(3)  # l = 0.570 m, c_hat = 0.01
    cases = {
        ("l=uniform:±0.6",): "'l=uniform:±0.6': l is positive (> 0), but nominal - width is "
        "-0.0299123 (body 1)",
        ("density=±7850",): "density is positive (> 0), but nominal - width is 0 (body 1)",
        ("c_hat=+-0.02",): "c_hat is non-negative, but nominal - width is -0.01 (body 1)",
        ("l=±5%", "l=uniform:0.5,0.6"): "'l=uniform:0.5,0.6': l is given twice (also 'l=±5%')",
    }
    for specs, message in cases.items():
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            px.parse_uncertainty(list(specs), p)
    free = eqx.tree_at(lambda q: q.c_hat, p, jnp.array([0.01, 0.0, 0.01]))
    with pytest.raises(ValueError, match=r"nominal c_hat of 0 \(body 2\)"):
        px.parse_uncertainty(["c_hat=±5%"], free)


def test_a_model_written_as_json_draws_the_same_samples():
    p = px.paper_pendulum(4)
    m = px.parse_uncertainty(["l=±5%", "density=normal:7850,50", "psi=normal:0.48,0.01",
                              "c_hat=uniform:0,0.02"], p)  # fmt: skip
    data = json.loads(json.dumps(m.to_json(), allow_nan=False))  # standard JSON: inf as null
    assert data["dists"]["density"]["high"] is None and data["dists"]["psi"]["low"] is None
    back = px.UncertaintyModel.from_json(data)
    a, b = (x.sample(jax.random.PRNGKey(5), p, 16) for x in (m, back))
    for k in a[0]:
        np.testing.assert_array_equal(a[0][k], b[0][k], err_msg=k)
    one = {k: v[3] for k, v in a[0].items()}
    got = back.actual(p, one)
    for f in ("m", "J", "l", "psi", "c_hat"):
        np.testing.assert_array_equal(getattr(got, f), getattr(a[1], f)[3], err_msg=f)
