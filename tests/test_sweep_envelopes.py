"""Sweeps over time and from an uncertain start: the envelopes of |e_a|(t), |ė_a|(t) and β
required(t) (streamed and in memory), and actual systems that start off the nominal one
(Remark 5), in the library and from the command line."""

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

import pendax as px
import pendax.plots as pl
from pendax import _sweep_stats, _sweeps

pytestmark = pytest.mark.slow  # the paper's pendulum through t*


T1 = 3.0  # through t* = 0.65 s and the reaching phase of an offset start


@pytest.fixture(scope="module")
def paper():
    return px.paper_case("i")


@pytest.fixture(scope="module")
def offset_start(paper):
    """4 actual pendulums (densities ± 150) starting up to 1e-3 rad off the nominal start."""
    model = px.parse_uncertainty(["density=uniform:±150", "theta0=uniform:±0.001"], paper.p,
                                 theta0=paper.theta0)  # fmt: skip
    res = px.sweep(paper.p, paper.controller, paper.smc, paper.theta0, model, 4, seed=2, t1=T1)
    return model, res


def test_envelopes_are_the_samples_series_on_the_grid(paper, offset_start):
    """In memory, the bands are NumPy's quantiles of the per-sample series on the grid
    `linspace(0, t1, ENVELOPE_POINTS)`; the series at t = 0 is the drawn start's error, and at
    every grid time the error series equals the coupled `simulate_uncertain` of that sample
    (the same start) to the coupled solve's resolution of e_a (measured 1.3e-9 rad: it
    integrates theta_a ~ 3 rad at rtol 1e-7)."""
    model, res = offset_start
    t, q100 = res.envelope("abs_e", 1.0)
    np.testing.assert_array_equal(t, np.linspace(0.0, T1, _sweeps.ENVELOPE_POINTS))
    np.testing.assert_array_equal(q100, res.series["abs_e"].max(axis=0))
    e0 = np.max(np.abs(res.params["theta0"] - np.asarray(paper.theta0)), axis=1)
    np.testing.assert_array_equal(res.series["abs_e"][:, 0], e0)
    assert np.all(res.series["abs_edot"][:, 0] == 0)  # at rest, as the nominal one
    i = 1
    values = {k: res.params[k][i] for k in model.dists}
    a0, ad0 = model.start(values, paper.theta0)
    u = px.simulate_uncertain(paper.p, model.actual(paper.p, values), paper.controller, paper.smc,
                              paper.theta0, t1=T1, theta_a0=a0, thetadot_a0=ad0, ts=t)  # fmt: skip
    np.testing.assert_allclose(np.max(np.abs(u.e), axis=1), res.series["abs_e"][i], rtol=1e-5,
                               atol=1e-8)  # fmt: skip
    s = res.summary()["envelopes"]
    assert s["quantiles"] == "exact" and s["t"] == t.tolist()
    assert s["abs_e"]["q50"] == np.quantile(res.series["abs_e"], 0.5, axis=0).tolist()


def test_an_offset_start_meets_the_bounds_asymptotically(paper, offset_start):
    """Remark 5: started up to 1e-3 rad off the nominal state (100× the Eq. 45 bound on e_a),
    each sample is out of bounds at first and within them from `bounds_time` on (measured
    0.4–0.5 s), so it counts as within bounds; the envelope's 100 % band is below both bounds
    from then to t1, and above the bound on e_a before."""
    _, res = offset_start
    st = res.stats
    assert st["success"].all() and st["within_bounds"].all()
    assert np.all(st["max_abs_e"] > res.bound_e)  # the start itself is outside
    assert np.all((0.1 < st["bounds_time"]) & (st["bounds_time"] < 1.5)), st["bounds_time"]
    t, e100 = res.envelope("abs_e", 1.0)
    _, ed100 = res.envelope("abs_edot", 1.0)
    after = t > st["bounds_time"].max()
    assert np.all(e100[after] <= res.bound_e) and np.all(ed100[after] <= res.bound_edot)
    assert e100[0] > 10 * res.bound_e
    # the same samples started on the nominal state are within the bounds throughout
    on = px.sweep(paper.p, paper.controller, paper.smc, paper.theta0,
                  px.paper_uncertainty(10), 4, seed=2, t1=T1)  # fmt: skip
    assert on.stats["within_bounds"].all() and np.all(on.stats["bounds_time"] == 0)


def test_a_streamed_sweep_draws_its_envelopes(paper, offset_start, tmp_path):
    """`plot_envelopes` draws from the `SweepStats` of a streamed sweep (no per-sample array)
    and from the in-memory result: three log panels, the bands and the bound lines."""
    model, res = offset_start
    st = px.sweep(paper.p, paper.controller, paper.smc, paper.theta0, model, 4, seed=2, t1=T1,
                  sink=lambda c: None)  # fmt: skip
    for r in (st, res):
        fig = pl.plot_envelopes(r)
        axes = fig.axes
        assert len(axes) == 3 and all(ax.get_yscale() == "log" for ax in axes)
        assert [ax.lines[0].get_ydata()[0] for ax in axes] == [r.bound_e, r.bound_edot, r.beta]
        assert all(len(ax.collections) == 3 for ax in axes)  # 90, 99, 100 % bands
        pl.plt.close(fig)
    pl.plot_envelopes(st, path=tmp_path / "e.png")
    assert (tmp_path / "e.png").stat().st_size > 10_000
    # a sweep where no sample succeeded: the bounds alone, and a word why (no band, no warning)
    failed = _sweep_stats.SweepStats(st.bound_e, st.bound_edot, st.beta, st.eps)
    one = np.ones(1)
    failed.add(_sweep_stats.SweepChunk(
        0, {}, {**{k: one for k in (*_sweep_stats.MAXIMA, *_sweep_stats.HISTOGRAMS)},
                "success": np.zeros(1, bool), "within_bounds": np.zeros(1, bool)},
        {k: np.ones((1, 5)) for k in _sweep_stats.ENVELOPES}, np.linspace(0.0, 1.0, 5),
    ))  # fmt: skip
    assert failed.summary()["envelopes"] is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = pl.plot_envelopes(failed)
        fig.canvas.draw()
    assert all(not ax.collections and ax.texts[0].get_text() == "no successful sample"
               for ax in fig.axes)  # fmt: skip
    pl.plt.close(fig)


def test_envelopes_in_the_summary_json_are_log_binned_within_a_bin(paper, offset_start):
    _, res = offset_start
    model = offset_start[0]
    st = px.sweep(paper.p, paper.controller, paper.smc, paper.theta0, model, 4, seed=2, t1=T1,
                  sink=lambda c: None)  # fmt: skip
    a, b = st.summary()["envelopes"], res.summary()["envelopes"]
    json.dumps(a)
    for k in _sweep_stats.ENVELOPES:
        assert a[k]["q100"] == b[k]["q100"]
        x, y = np.asarray(b[k]["q90"]), np.asarray(a[k]["q90"])
        assert np.all((x <= y * (1 + 1e-12)) & (y <= x * 10**0.05 * (1 + 1e-12))), k


def test_a_drawn_start_is_refused_where_it_has_no_meaning(paper):
    model = px.parse_uncertainty(["theta0=uniform:±0.001"], paper.p, theta0=paper.theta0)
    with pytest.raises(ValueError, match="drawn start"):
        model.corners(paper.p)
    with pytest.raises(ValueError, match="drawn start"):
        px.make_problem("i", n=10, t1=0.5, uncertain=True, samples=2, uncertainty=model)
    with pytest.raises(ValueError, match="needs the nominal start"):
        px.parse_uncertainty(["theta0=uniform:±0.001"], paper.p)
    model = px.parse_uncertainty(["thetadot0=normal:0,0.01"], paper.p)
    assert model.draws_start and not px.paper_uncertainty(10).draws_start


def test_cli_sweep_with_an_uncertain_start(tmp_path):
    """`pendax sweep --uncertainty theta0=uniform:±0.001` (the paper's case (i) through t*):
    `param_theta0` in samples.npy within 1e-3 of the nominal start, every sample within the
    bounds from its `bounds_time` on (> 0), the bands in summary.json; a relative width about
    a start of zero is refused in one line."""
    out = tmp_path / "start"
    cmd = [sys.executable, "-m", "pendax._cli", "sweep", "--samples", "3", "--t1", str(T1),
           "--seed", "4", "--quiet", "--no-figures", "--out", str(out), "--uncertainty",
           "theta0=uniform:±0.001"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    z = np.load(out / "samples.npy")
    theta0 = np.asarray(px.paper_case("i").theta0)
    d = np.abs(z["param_theta0"] - theta0)
    assert np.all(d <= 1e-3) and np.all(d.max(axis=1) > 1e-4)
    assert z["within_bounds"].all() and np.all(z["bounds_time"] > 0)
    s = json.loads((out / "summary.json").read_text())
    assert s["bounds_time_max"] == z["bounds_time"].max()
    assert set(s["uncertainty"]["dists"]) == {"theta0"}  # --uncertainty alone: no density
    env = s["envelopes"]
    assert len(env["t"]) == _sweeps.ENVELOPE_POINTS and env["t"][-1] == T1
    assert env["abs_e"]["q100"][0] == pytest.approx(d.max(), rel=1e-12)
    bad = [sys.executable, "-m", "pendax._cli", "sweep", "--start", "zero", "--out",
           str(tmp_path / "bad"), "--uncertainty", "theta0=uniform:±5%"]  # fmt: skip
    bad = subprocess.run(bad, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2
    (line,) = bad.stderr.strip().splitlines()
    assert "relative width of a nominal theta0 of 0" in line
