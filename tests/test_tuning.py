"""Gradient-based gain tuning (pendax._tuning): gradients vs finite differences, the feasible
parametrisation, the tuner's improvement and its guards.

Every nominal test shares one compiled value-and-gradient (same problem structure, the same
`extra`), and so does every uncertain one: weights, scales and gains are traced arrays.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendax as tu
from pendax._tuning import _check_iteration

# slow: paper-scale solves or subprocesses, not in `make test-fast`; one xdist worker for the
# whole module, so its module-scoped solves are computed once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("tuning")]

N, T = 3, 0.5  # before the A = 0 grazing (t* ~ 0.64 s): the trajectory is smooth
# AD vs central FD, relative (the bound). Measured: nominal ~1e-8, uncertain <= 8e-6.
GRAD_RTOL = 1e-5
TIGHT = dict(rtol=1e-10, atol=1e-12)


def _nan_if_flagged(traj, gains):
    """A user objective term: 0, or NaN when beta > 1e8 (beta is unused by the nominal loop)."""
    return jnp.where(gains["beta"] > 1e8, jnp.nan, 0.0) * traj.V[0]


@pytest.fixture(scope="module")
def nominal():
    return tu.make_problem("i", N, T, **TIGHT)


@pytest.fixture(scope="module")
def uncertain():
    return tu.make_problem("i", N, T, uncertain=True, **TIGHT)


def _grad_vs_fd(problem, weights, gains, names, scales=None, h_rel=1e-5):
    """AD gradient w.r.t. the gains (chain rule through GainMap.to_z) and central FD."""
    gm = tu.GainMap()
    vg = tu.value_and_grad(problem, weights, gm, scales=scales, extra=_nan_if_flagged)

    def value(g):
        (v, aux), _ = vg(gm.to_z(g))
        assert bool(aux["ok"])
        return float(v)

    (_, aux), gz = vg(gm.to_z(gains))
    assert bool(aux["ok"])
    out = {}
    for nm in names:
        dz = jax.jacfwd(lambda x, nm=nm: gm.to_z({**gains, nm: x}))(jnp.asarray(gains[nm]))
        ad = sum(float(gz[k]) * float(dz[k]) for k in gz)
        h = h_rel * abs(gains[nm])
        fd = (value({**gains, nm: gains[nm] + h}) - value({**gains, nm: gains[nm] - h})) / (2 * h)
        out[nm] = (ad, fd)
    return out


def test_nominal_gradient_matches_finite_differences(nominal):
    gains = dict(a1=1.0, a2=1.0, a12=0.5)
    w = {"effort": 1.0, "terminal": 1.0, "settle": 1.0}
    sc = {"effort": 600.0, "terminal": 30.0, "settle": 1.0}
    for nm, (ad, fd) in _grad_vs_fd(nominal, w, gains, ("a1", "a2", "a12"), sc).items():
        assert abs(ad - fd) <= GRAD_RTOL * abs(fd), (nm, ad, fd)
        assert abs(fd) > 1e-3


def test_uncertain_gradient_matches_finite_differences(uncertain):
    # eps = 1, beta = 10 keep the tracking error (~1e-4) well above the solver's resolution of
    # theta_a (rtol * |theta| ~ 3e-10); the paper's 1e-4/1e5 put e at that noise floor.
    gains = dict(a1=1.0, a2=1.0, a12=0.5, k=10.0, eps=1.0, beta=10.0)
    w = {"track": 1.0, "Qu": 1.0}
    sc = {"track": 2e-7, "Qu": 1.0}
    # a wider FD step (1e-4 relative): the adaptive step sequence of the stiff coupled solve
    # makes the objective piecewise smooth at the 1e-9 level, which a 1e-5 step amplifies
    res = _grad_vs_fd(uncertain, w, gains, ("a1", "a2", "a12", "k"), sc, h_rel=1e-4)
    for nm, (ad, fd) in res.items():
        assert abs(ad - fd) <= GRAD_RTOL * abs(fd), (nm, ad, fd)
    assert abs(res["k"][1]) > 1e-4


def _feasible(g, free_alpha=False, bounds=None):
    g = {k: float(v) for k, v in g.items()}
    assert all(np.isfinite(v) for v in g.values()), g
    assert g["a1"] > 0 and g["a2"] > 0 and g["a12"] > 0, g
    assert g["a1"] * g["a2"] > g["a12"] ** 2, g
    assert g["k"] > 0 and g["eps"] > 0 and g["beta"] > 0, g
    ac = 2 * g["a12"] / g["a2"]
    assert 0 < g["alpha"] <= ac * (1 + 1e-12), g
    if not free_alpha:
        assert g["alpha"] == pytest.approx(ac, rel=1e-14)
    for nm, (lo, hi) in (bounds or {}).items():
        if nm in g:
            assert lo <= g[nm] <= hi, (nm, g[nm])


@pytest.mark.parametrize(
    "free_alpha,bounds",
    [(False, None), (True, None), (True, {"a1": (0.1, 10.0), "k": (1.0, 50.0), "rho": (0.2, 0.9)})],
)
def test_parametrisation_feasible_and_invertible(rng, free_alpha, bounds):
    gm = tu.GainMap(free_alpha=free_alpha, bounds=bounds)
    for scale in (1.0, 10.0, 100.0, 1e3):
        for _ in range(50):
            z = {k: jnp.asarray(scale * rng.standard_normal()) for k in tu.GAIN_NAMES}
            _feasible(gm.to_gains(z), free_alpha, bounds)
    # z -> gains -> z, for moderate z (large |z| saturates sigmoid/softplus by design)
    for _ in range(50):
        z = {k: jnp.asarray(rng.uniform(-5, 5)) for k in tu.GAIN_NAMES}
        if not free_alpha:
            z["alpha"] = jnp.asarray(0.0)
        z2 = gm.to_z(gm.to_gains(z))
        for k in tu.GAIN_NAMES:
            assert abs(float(z2[k]) - float(z[k])) <= 1e-10, (k, z[k], z2[k])
    # gains -> z -> gains for random feasible gains
    for _ in range(50):
        lo1, hi1 = (0.1, 10.0) if bounds else (1e-2, 1e2)
        a1 = float(np.exp(rng.uniform(np.log(lo1), np.log(hi1))))
        a2 = float(np.exp(rng.uniform(np.log(1e-2), np.log(1e2))))
        rlo, rhi = bounds["rho"] if bounds else (0.01, 0.99)
        a12 = rng.uniform(rlo, rhi) * np.sqrt(a1 * a2)
        klo, khi = bounds["k"] if bounds else (0.1, 100.0)
        g = dict(a1=a1, a2=a2, a12=a12, k=rng.uniform(klo, khi), eps=10 ** rng.uniform(-6, 0),
                 beta=10 ** rng.uniform(0, 6))  # fmt: skip
        if free_alpha:
            g["alpha"] = rng.uniform(0.01, 0.99) * 2 * a12 / a2
        g2 = gm.to_gains(gm.to_z(g))
        for k, v in g.items():
            assert abs(float(g2[k]) - v) <= 1e-10 * abs(v), (k, v, g2[k])


def test_parametrisation_rejects_infeasible_gains():
    gm = tu.GainMap()
    with pytest.raises(ValueError, match="a12"):
        gm.to_z(dict(a1=1.0, a2=1.0, a12=1.5))
    with pytest.raises(ValueError, match="k"):
        gm.to_z(dict(k=-1.0))
    with pytest.raises(ValueError, match="bounds"):
        tu.GainMap(bounds={"a12": (0.1, 0.2)})


def test_tuning_improves_nominal_and_keeps_the_lyapunov_decay(nominal):
    res = tu.tune(
        nominal, {"effort": 1.0, "terminal": 1.0}, steps=4, lr=0.05, extra=_nan_if_flagged,
        progress=False,
    )  # fmt: skip
    assert res.objective < res.initial_objective - 1e-3
    best = min(res.history, key=lambda h: h["objective"])
    assert best["gains"] != res.initial_gains
    assert best["checks"]["V_decay_error"] < 1e-6  # V = V0 exp(-alpha t) with the tuned gains
    assert len(res.history) == 5 and all("grad_norm" in h for h in res.history)


def test_tuning_improves_uncertain_and_keeps_eq45(uncertain):
    res = tu.tune(
        uncertain, {"track": 1.0}, names=("k",), steps=3, lr=0.1, extra=_nan_if_flagged,
        progress=False,
    )  # fmt: skip
    assert res.objective < res.initial_objective
    assert res.gains["k"] > 10.0
    best = min(res.history, key=lambda h: h["objective"])
    assert best["checks"]["eq45_e"] <= 1.0 and best["checks"]["eq45_edot"] <= 1.0
    assert best["checks"]["V_decay_error"] < 1e-6


def test_nonfinite_objective_is_rejected(nominal):
    with pytest.raises(tu.TuningError, match="non-finite") as err:
        tu.tune(
            nominal, {"effort": 1.0}, init_gains={"beta": 1e9}, steps=2, extra=_nan_if_flagged,
            normalize=False, progress=False,
        )  # fmt: skip
    assert isinstance(err.value, RuntimeError)
    assert "beta" in str(err.value) and err.value.gains["beta"] == pytest.approx(1e9)


def test_failed_solve_is_rejected():
    prob = tu.make_problem("i", N, T, max_steps=5)  # a primal-only check of the guard
    J = tu.make_objective(prob, {"effort": 1.0})
    _, aux = J(tu.GainMap().to_z({}))
    assert not bool(aux["ok"])
    with pytest.raises(tu.TuningError, match="solve failed"):
        _check_iteration(0, 1.0, aux, None, tu.GainMap().to_gains(tu.GainMap().to_z({})), [])


def test_run_tuning_report_writes_files(tmp_path):
    # same problem structure and `extra` as the `nominal` fixture: no new compilation of the
    # gradient (the before/after runs use pendax.simulate)
    s = tu.run_tuning_report(
        "effort", 1, str(tmp_path), T, n=N, extra=_nan_if_flagged, progress=False, **TIGHT
    )
    for f in ("history.json", "summary.json", "before_after.png"):
        assert (tmp_path / f).stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in ("initial_gains", "final_gains", "objective_before", "objective_after",
                "solve_time_before_s", "solve_time_after_s", "peak_torque_before",
                "peak_torque_after", "min_distance_A0_before", "min_distance_A0_after"):  # fmt: skip
        assert key in summary and key in s
    assert summary["objective_after"] < summary["objective_before"]
    assert len(json.loads((tmp_path / "history.json").read_text())) == 2


def test_bad_arguments():
    prob = tu.make_problem("i", N, T)
    with pytest.raises(ValueError, match="uncertain"):
        tu.tune(prob, {"track": 1.0}, progress=False)
    with pytest.raises(ValueError, match="unknown term"):
        tu.tune(prob, {"nope": 1.0}, progress=False)
    with pytest.raises(ValueError, match="alpha"):
        tu.tune(prob, {"effort": 1.0}, names=("alpha",), progress=False)


def test_checkpoints_option():
    assert tu.make_problem("i", N, T).checkpoints == 4096
    assert tu.make_problem("i", N, T, max_steps=500).checkpoints == 500
    assert tu.make_problem("i", N, T, uncertain=True, samples=2).checkpoints is None
    assert tu.make_problem("i", N, T, checkpoints=None).checkpoints is None
    assert tu.make_problem("i", N, T, checkpoints=64).checkpoints == 64
    for bad in (0, -3, 2.5, "all"):
        with pytest.raises(ValueError, match="checkpoints"):
            tu.make_problem("i", N, T, checkpoints=bad)


def test_robust_objective_is_the_mean_over_its_actual_pendulums():
    """A batched problem solves the nominal once and the tracking error of each actual pendulum
    against it: its objective and terms are the means of the single-pendulum problems' (to
    round-off: the batched program is its own compilation; the nominal term is the same in
    both), and its gradient the mean of theirs."""
    w = {"track": 1.0, "Qu": 1.0, "effort": 1.0}
    batch = tu.make_problem("i", N, T, uncertain=True, samples=2, seed=1, **TIGHT)
    gm = tu.GainMap()
    z = gm.to_z({"k": 8.0, "eps": 1.0, "beta": 10.0})
    # `extra` as in the `uncertain` fixture's tests (0 here): the single problems are that
    # fixture's program, compiled once for the module
    (v, aux), g = tu.value_and_grad(batch, w, gm, extra=_nan_if_flagged)(z)
    assert bool(aux["ok"])
    singles = []
    for i in range(2):
        pa = jax.tree_util.tree_map(lambda x, i=i: x[i], batch.p_actual)
        one = tu.make_problem("i", N, T, uncertain=True, p_actual=pa, **TIGHT)
        singles.append(tu.value_and_grad(one, w, gm, extra=_nan_if_flagged)(z))
    assert float(v) == pytest.approx(np.mean([float(s[0][0]) for s in singles]), rel=1e-10)
    for term in ("track", "Qu", "effort"):
        mean = np.mean([float(s[0][1]["terms"][term]) for s in singles])
        assert float(aux["terms"][term]) == pytest.approx(mean, rel=1e-10), term
    assert float(singles[0][0][1]["terms"]["effort"]) == float(singles[1][0][1]["terms"]["effort"])
    assert float(singles[0][0][1]["terms"]["track"]) != float(singles[1][0][1]["terms"]["track"])
    # the gradient through each program's own steps: measured 6.5e-8 apart (a1); bound 1e-6
    for nm in ("a1", "a12", "k"):
        mean = np.mean([float(s[1][nm]) for s in singles])
        assert float(g[nm]) == pytest.approx(mean, rel=1e-6), nm
