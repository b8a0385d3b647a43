"""`make_problem` for a pendulum of one's own (issue 25): the 4-body polygon pendulum of
`helpers.polygon_pendulum` (not the paper's), swung towards 3π/4 for every body by its own
`LyapunovController` (a1 = 2, a2 = 1, a12 = 0.8), over T = 0.75 s (past its arrival on A = 0,
so the sliding guard's hand-over is inside the horizon).

The objective's gradient against central finite differences, its terms against what
`simulate` gives for the same gains, `tune` starting from the controller's gains, and the
`ValueError`s that name the argument at fault; and the paper's cases as the shortcut for the
same problem given part by part."""

import dataclasses

import jax
import numpy as np
import pytest
import scipy.integrate
from helpers import polygon_pendulum

import pendax as px
from pendax._objectives import (
    TUNE_APPROACH_LIMIT,
    TUNE_ATOL,
    TUNE_RTOL,
    TUNE_STEP_LEVELS,
    start_gains,
)

# slow: compiling the reverse-mode objective of a new problem structure takes 20-100 s on two
# cores; one xdist worker for the module, so its fixtures are computed once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("custom_problem")]

TARGET, T = 3 * np.pi / 4, 0.75
GAINS = dict(a1=2.0, a2=1.0, a12=0.8)
WEIGHTS = {"effort": 1.0, "terminal": 1.0, "settle": 1.0, "peak": 1.0}


def _controller(**gains):
    return px.LyapunovController(px.QuadraticLyapunov(TARGET, n=4, **gains))


@pytest.fixture(scope="module")
def pendulum():
    return polygon_pendulum(c_hat=0.01, d_hat=0.001)


@pytest.fixture(scope="module")
def problem(pendulum):
    return px.make_problem(p=pendulum, controller=_controller(**GAINS), t1=T)


@pytest.fixture(scope="module")
def at_start(problem):
    """`((value, aux), grad)` at the controller's gains, and the objective `J`."""
    z0 = px.GainMap().to_z(start_gains(problem))
    return z0, px.value_and_grad(problem, WEIGHTS)(z0), px.make_objective(problem, WEIGHTS)


def test_the_problem_is_the_users(problem, pendulum):
    assert problem.p is pendulum and problem.p_actual is None
    np.testing.assert_array_equal(problem.theta_f, np.full(4, TARGET))
    np.testing.assert_array_equal(problem.theta0, px.static_equilibrium(pendulum))
    assert start_gains(problem) == GAINS
    assert problem.controller is not None and float(problem.t1) == T
    assert (float(problem.rtol), float(problem.atol)) == (TUNE_RTOL, TUNE_ATOL)
    assert float(problem.approach_limit) == TUNE_APPROACH_LIMIT
    assert problem.step_levels == TUNE_STEP_LEVELS
    # the same problem with the target given explicitly (and the controller's agreeing)
    same = px.make_problem(p=pendulum, theta_f=TARGET, controller=_controller(**GAINS), t1=T)
    np.testing.assert_array_equal(same.theta_f, problem.theta_f)


def test_a_paper_case_is_the_shortcut_for_its_parts():
    for case, n, kw in (
        ("ii", 3, {}),
        ("i", 2, dict(uncertain=True, p_actual=px.paper_pendulum(2))),
    ):
        short = px.make_problem(case, n, 0.5, **kw)
        p = px.paper_pendulum(n)
        parts = px.make_problem(
            t1=0.5, p=p, theta0=px.static_equilibrium(p), theta_f=px.PAPER_CASES[case], **kw
        )
        leaves_s, tree_s = jax.tree_util.tree_flatten(short)
        leaves_p, tree_p = jax.tree_util.tree_flatten(parts)
        assert tree_s == tree_p
        for a, b in zip(leaves_s, leaves_p, strict=True):
            np.testing.assert_array_equal(a, b)
        assert short.controller is None


def test_gradient_matches_central_differences(at_start):
    z0, ((value, aux), grad), J = at_start
    assert bool(aux["ok"])
    v, _ = J(z0)
    assert abs(float(v) - float(value)) <= 1e-9 * abs(float(value))
    h = 1e-4  # in the GainMap's coordinates z
    for nm in ("a1", "a2", "a12"):
        fd = (float(J({**z0, nm: z0[nm] + h})[0]) - float(J({**z0, nm: z0[nm] - h})[0])) / (2 * h)
        # measured: a1 5e-9, a2 9e-7, a12 8.9e-6 relative (grads 452, -659, 92)
        assert abs(float(grad[nm]) - fd) <= 1e-4 * abs(fd), (nm, float(grad[nm]), fd)
        assert abs(fd) > 10.0


def test_gradient_routes_agree_on_the_users_pendulum(problem, at_start):
    """Reverse mode under `jit` (the tuner's), reverse mode traced without an outer `jit` and
    forward mode agree through the hand-over at A = 0 (the issue: -1.04 under jit against
    -0.862 eager for d terminal/d a12). Measured off `jit`: eager 5.3e-13, forward 9.9e-13
    (a12; a1 and a2 ≤ 1.1e-13), bound 1e-11: the tuner's rounded steps (`TUNE_STEP_LEVELS`)
    are the same in every route. With the approach limit alone: eager 1.3e-10, forward
    1.3e-8; before it (rtol 1e-10) eager 2.2e-8 to 3.3e-7 and forward 1.7e-6 to 2.6e-5, each
    route's steps through the approach set by its own round-off."""
    from pendax._objectives import _full_weights, _objective

    z0, ((value, _), g_jit), _ = at_start
    w, sc = _full_weights(problem, WEIGHTS, None)
    (v_e, _), g_eager = jax.value_and_grad(
        lambda z: _objective(z, problem, px.GainMap(), w, sc, None), has_aux=True
    )(z0)
    fwd = dataclasses.replace(problem, mode="forward")
    (v_f, _), g_fwd = px.value_and_grad(fwd, WEIGHTS, names=("a1", "a2", "a12"))(z0)
    assert float(v_e) == pytest.approx(float(value), rel=1e-10)
    assert float(v_f) == pytest.approx(float(value), rel=1e-10)
    for nm in ("a1", "a2", "a12"):
        eager, forward = (abs(float(g[nm]) / float(g_jit[nm]) - 1.0) for g in (g_eager, g_fwd))
        assert eager <= 1e-11 and forward <= 1e-11, (nm, eager, forward)


def test_objective_equals_what_simulate_gives(problem, pendulum, at_start):
    z0, ((value, aux), _), _ = at_start
    g = px.GainMap().to_gains(z0)
    ctrl = _controller(a1=g["a1"], a2=g["a2"], a12=g["a12"], alpha=g["alpha"])
    fine = np.linspace(0.0, T, 3001)  # every 10th point is the problem's 301-point grid
    np.testing.assert_array_equal(fine[::10], problem.ts)
    r = px.simulate(
        pendulum, ctrl, problem.theta0, t1=T, ts=fine, rtol=TUNE_RTOL, atol=TUNE_ATOL,
        dtmax=None, approach_limit=TUNE_APPROACH_LIMIT, step_levels=TUNE_STEP_LEVELS,
    )  # fmt: skip
    assert bool(r.success) and float(np.max(np.asarray(r.slide))) == 1.0  # reaches A = 0
    t, Qc, V = (np.asarray(x) for x in (r.t, r.Q_c, r.V))
    e = np.asarray(r.theta[-1]) - TARGET
    q = np.abs(Qc[::10])
    from_sim = {
        "effort": scipy.integrate.simpson(np.sum(Qc**2, axis=1), x=t),
        "settle": scipy.integrate.simpson(t * V, x=t),
        "terminal": e @ e,
        "peak": q.max() + np.log(np.sum(np.exp(q - q.max()))),  # kappa_peak = 1
    }
    # measured: effort 3.9e-6 (Simpson's rule across the hand-over's torque drop at A = 0),
    # settle 1.3e-11, terminal 6.7e-13, peak 9.7e-13 (simulate with the tuner's rounded steps:
    # the same steps); the bounds are about 10x those
    bounds = {"effort": 4e-5, "settle": 1e-10, "terminal": 1e-11, "peak": 1e-11}
    for k, b in bounds.items():
        got = float(aux["terms"][k])
        assert abs(from_sim[k] - got) <= b * abs(got), (k, from_sim[k], got)
    total = sum(WEIGHTS[k] * from_sim[k] for k in WEIGHTS)
    assert abs(total - float(value)) <= 4e-5 * abs(float(value))


def test_tune_starts_from_the_controllers_gains(problem, at_start):
    res = px.tune(problem, WEIGHTS, steps=2, progress=False)
    assert res.initial_gains["a1"] == pytest.approx(2.0, rel=1e-12)
    assert res.initial_gains["a12"] == pytest.approx(0.8, rel=1e-12)
    # measured: 4 -> 3.964 -> 3.938 (normalised: 1 per term at the start)
    assert res.initial_objective == pytest.approx(4.0, rel=1e-12)
    assert res.objective < res.initial_objective
    assert [h["objective"] for h in res.history] == sorted(
        (h["objective"] for h in res.history), reverse=True
    )


def test_uncertainty_model_draws_around_the_users_pendulum(pendulum):
    model = px.UncertaintyModel({"m": px.Uniform(0.9 * pendulum.m, 1.1 * pendulum.m)})
    prob = px.make_problem(
        p=pendulum, controller=_controller(**GAINS), t1=T, uncertain=True, samples=3,
        uncertainty=model, seed=5,
    )  # fmt: skip
    assert prob.batched and prob.uncertain and prob.p_actual.m.shape == (3, 4)
    want = model.sample(jax.random.PRNGKey(5), pendulum, 3)[1]
    np.testing.assert_array_equal(prob.p_actual.m, want.m)
    np.testing.assert_array_equal(prob.p_actual.l, np.broadcast_to(pendulum.l, (3, 4)))
    first = jax.tree_util.tree_map(lambda x: x[0], want)
    one = px.make_problem(p=pendulum, t1=T, theta_f=TARGET, uncertain=True, p_actual=first)
    assert not one.batched and one.p_actual.m.shape == (4,)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(theta0=np.zeros(3)), r"theta0: expected shape \(4,\)"),
        (dict(theta0=[0.0, np.inf, 0.0, 0.0]), "theta0: must be finite"),
        (dict(theta0=np.full(4, TARGET)), "theta0: equals the target theta_f"),
        (dict(theta_f=np.ones(5), controller=None), r"theta_f: expected shape \(4,\)"),
        (dict(theta_f=1.0), "theta_f: .* differs from the controller's target"),
        (dict(n=10), "n: 10 bodies, but the pendulum p has n = 4"),
        (dict(controller="V"), "controller: must be a LyapunovController"),
        (dict(controller=px.paper_case("i", n=3).controller), "controller: its target theta_f"),
        (
            dict(controller=px.LyapunovController(px.CustomLyapunov(lambda a, b: a @ a, 1.0))),
            "controller.V must be a QuadraticLyapunov, got CustomLyapunov",
        ),
        (dict(uncertain=True), "p_actual: an uncertain problem for a pendulum of one's own"),
        (dict(uncertain=True, samples=4), "uncertainty: robust tuning"),
        (dict(uncertainty=px.paper_uncertainty(4)), "uncertainty: .* needs uncertain=True"),
        (dict(uncertain=True, p_actual=px.paper_pendulum(3)), "p_actual: must be a Pendulum of"),
        (dict(rtol=0.0), "rtol: must be positive"),
        (dict(approach_limit=0.0), "approach_limit: must be positive"),
        (dict(approach_limit=np.nan), "approach_limit: must be positive"),
        (dict(step_levels=0), "step_levels: must be a positive integer"),
        (dict(step_levels=2.5), "step_levels: must be a positive integer"),
        (
            dict(uncertain=True, p_actual=px.paper_pendulum(4), error_atol=-1e-20),
            "error_atol: must be positive",
        ),
        (dict(p="pendulum"), "p: must be a Pendulum"),
        (dict(case="iv"), "case: must be one of"),
    ],
)
def test_bad_input_names_the_argument(pendulum, kwargs, match):
    base = dict(p=pendulum, controller=_controller(**GAINS), t1=T)
    with pytest.raises(ValueError, match=match):
        px.make_problem(**{**base, **kwargs})


PROBLEM_FILE = """
import sys
sys.path.insert(0, {tests!r})
import numpy as np
import pendax as px
from helpers import polygon_pendulum

def problem(t1):
    V = px.QuadraticLyapunov(3 * np.pi / 4, n=4, a1=2.0, a2=1.0, a12=0.8)
    return px.make_problem(p=polygon_pendulum(c_hat=0.01, d_hat=0.001),
                           controller=px.LyapunovController(V), t1=t1)

def not_a_problem(t1):
    return 3
"""


def test_pendax_tune_on_ones_own_pendulum(tmp_path, capsys):
    """`pendax tune --problem FILE.py:NAME`: the polygon pendulum towards 3π/4, tuned from its
    own controller's gains (a1 = 2, a12 = 0.8) over T = 0.75 s; the objective falls, the
    report's before/after runs are of that pendulum (n = 4, its target), and a bad `--problem`
    or an option it replaces is refused in one line."""
    import json
    from pathlib import Path

    from pendax._cli import main

    file = tmp_path / "mine.py"
    file.write_text(PROBLEM_FILE.format(tests=str(Path(__file__).parent)))
    out = tmp_path / "tune"
    argv = ["tune", "--problem", f"{file}:problem", "--t1", str(T), "--quiet"]
    assert main([*argv, "--steps", "3", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["case"] == "own" and s["n"] == 4 and s["t1"] == T
    assert {k: s["initial_gains"][k] for k in GAINS} == pytest.approx(GAINS, rel=1e-14)
    J = [h["objective"] for h in json.loads((out / "history.json").read_text())]
    assert len(J) == 4 and J[-1] < J[0], J
    assert s["before"]["success"] and s["after"]["success"]
    run = px.simulate(polygon_pendulum(c_hat=0.01, d_hat=0.001), _controller(**GAINS),
                      px.static_equilibrium(polygon_pendulum(c_hat=0.01, d_hat=0.001)), t1=T)  # fmt: skip
    assert s["before"]["terminal_error"] == pytest.approx(
        float(np.linalg.norm(run.theta[-1] - TARGET)), rel=1e-6
    )
    assert (out / "before_after.png").stat().st_size > 10_000
    capsys.readouterr()
    for spec, message in (
        (f"{tmp_path / 'none.py'}:problem", "no file"),
        (f"{file}:nothere", "defines no function nothere"),
        (f"{file}:not_a_problem", "must return a TuningProblem"),
        (str(file), "expected FILE.py:NAME"),
    ):
        assert main(["tune", "--problem", spec, "--out", str(tmp_path / "x"), "--quiet"]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert message in line, line
    assert main([*argv, "--objective", "robust", "--out", str(tmp_path / "r")]) == 2
    assert "uncertain=True" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*argv, "--case", "ii", "--out", str(tmp_path / "y")])
    assert "--case and --problem exclude each other" in capsys.readouterr().err
