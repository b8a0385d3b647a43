"""A new horizon, tolerance, step cap or first step does not compile a new solve (issue 25):
`simulate` and `simulate_uncertain` take them traced, and the save grid is padded to a
power-of-two length, so horizons whose grids share a length share one program."""

import equinox as eqx
import numpy as np
import pytest
from helpers import polygon_pendulum

import pendax as px
from pendax import _simulate


def _counting(monkeypatch, module=_simulate):
    """A list that grows by one each time `module`'s `solve_loop` is called, which happens
    only while a program around it is traced."""
    traces = []
    inner = module.solve_loop

    def counted(*args, **kwargs):
        traces.append(1)
        return inner(*args, **kwargs)

    monkeypatch.setattr(module, "solve_loop", counted)
    return traces


def _own():
    p = polygon_pendulum()
    V = px.QuadraticLyapunov(3 * np.pi / 4, a1=2.0, a2=1.0, a12=0.8, n=p.n)
    return p, px.LyapunovController(V), px.static_equilibrium(p)


def test_a_new_horizon_or_tolerance_reuses_the_compiled_solve(monkeypatch):
    p, ctrl, theta0 = _own()
    traces = _counting(monkeypatch)
    first = px.simulate(p, ctrl, theta0, t1=3.0)
    n_first = len(traces)  # 1, or 0 where another test compiled this program already
    assert n_first <= 1
    runs = [
        px.simulate(p, ctrl, theta0, t1=3.7),  # 301 and 371 points: both padded to 512
        px.simulate(p, ctrl, theta0, t1=3.0, rtol=1e-9, atol=1e-11),
        px.simulate(p, ctrl, theta0, t1=4.5, dtmax=0.05, dt0=1e-6),
    ]
    assert len(traces) == n_first, "a new t1 / rtol / atol / dtmax / dt0 recompiled the solve"
    # and each run is the run of its own settings
    assert first.t.shape == (301,) and runs[0].t.shape == (371,) and runs[2].t.shape == (451,)
    assert float(runs[0].t[-1]) == 3.7 and float(runs[2].t[-1]) == 4.5
    assert runs[1].stats["steps"] > first.stats["steps"]  # tighter tolerances, more steps
    for r in (first, *runs):
        assert bool(r.success)
    # the padding does not leak into the results: the same run on an unpadded-size grid
    # (512 points exactly) agrees where the two grids share times
    same = px.simulate(p, ctrl, theta0, t1=3.0, ts=np.linspace(0.0, 3.0, 512))
    np.testing.assert_allclose(same.theta[-1], first.theta[-1], rtol=0, atol=1e-12)
    assert int(same.stats["steps"]) == int(first.stats["steps"])


@pytest.mark.slow  # compiles for 13-39 s (measured): not in `make test-fast`
def test_the_coupled_solve_takes_a_new_horizon_and_tolerance_without_compiling(monkeypatch):
    p, ctrl, theta0 = _own()
    p_actual = eqx.tree_at(lambda q: (q.m, q.J), p, (p.m * 1.02, p.J * 1.02))
    smc = px.SlidingModeController()
    traces = _counting(monkeypatch)
    a = px.simulate_uncertain(p, p_actual, ctrl, smc, theta0, t1=0.3)
    n_first = len(traces)
    b = px.simulate_uncertain(p, p_actual, ctrl, smc, theta0, t1=0.25, rtol=1e-8, atol=1e-11)
    assert len(traces) == n_first
    assert a.t.shape == (31,) and b.t.shape == (26,) and bool(a.success) and bool(b.success)


@pytest.mark.slow  # compiles for 13-39 s (measured): not in `make test-fast`
def test_a_sweep_takes_a_new_horizon_and_tolerance_without_compiling(monkeypatch):
    """`pendax.sweep` passes t1, rtol and atol traced to its nominal solve and to its one
    64-lane program: a new horizon or tolerance traces neither again, and each run is of its
    own settings (its envelope grid ends at its t1; looser tolerances take fewer steps in all)."""
    from pendax import _sweeps

    case, model = px.paper_case("i", n=3), px.paper_uncertainty(3)
    traces = _counting(monkeypatch, _sweeps)
    run = lambda **kw: px.sweep(case.p, case.controller, case.smc, case.theta0, model, 2, seed=1,
                                **kw)  # fmt: skip
    first = run(t1=0.5)
    n_first = len(traces)  # the nominal and the tracking solve, or 0 if compiled already
    assert n_first <= 2
    longer, looser = run(t1=0.7), run(t1=0.5, rtol=1e-5, atol=1e-12)
    assert len(traces) == n_first, "a new t1 / rtol / atol recompiled the sweep"
    assert first.times[-1] == 0.5 and longer.times[-1] == 0.7
    assert np.all(longer.stats["steps"] > first.stats["steps"])
    assert looser.stats["steps"].sum() < first.stats["steps"].sum()  # 50 against 74
    assert first.stats["success"].all() and longer.stats["success"].all()


@pytest.mark.slow  # compiles for 13-39 s (measured): not in `make test-fast`
def test_a_tuning_objective_takes_a_new_horizon_and_tolerance_without_compiling(monkeypatch):
    """`make_problem` keeps t1, the tolerances and dt0 as arrays of the problem (its save grid
    has `n_save` points whatever t1): `value_and_grad` on one's own pendulum over another
    horizon or tolerance traces nothing again, and each value is of its own settings."""
    from pendax import _objectives

    p, ctrl, theta0 = _own()
    traces = _counting(monkeypatch, _objectives)
    z = px.GainMap().to_z({"a1": 2.0, "a2": 1.0, "a12": 0.8})
    make = lambda **kw: px.make_problem(p=p, controller=ctrl, theta0=theta0, **kw)
    vg = lambda problem: px.value_and_grad(problem, {"effort": 1.0})(z)
    (v1, _), g1 = vg(make(t1=0.5))
    n_first = len(traces)  # 1, or 0 where another test compiled this objective already
    assert n_first <= 1
    (v2, _), _ = vg(make(t1=0.6))
    (v3, aux3), _ = vg(make(t1=0.5, rtol=1e-9, atol=1e-11, dt0=1e-5))
    assert len(traces) == n_first, "a new t1 / rtol / atol / dt0 recompiled the objective"
    assert float(v2) > float(v1)  # more effort over a longer horizon
    assert abs(float(v3) / float(v1) - 1) < 1e-5 and bool(aux3["ok"])
    assert np.isfinite(float(g1["a12"]))
