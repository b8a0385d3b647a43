"""The closed loop through the singular manifold A = 0 (`guard="slide"`, the default;
docs/paper-notes.md, 'Through A = 0'): in the user's setting (n = 10, 25 s, default
controller), every tolerance from 1e-3 to 1e-10 integrates in a few hundred steps with V on
V0 e^{-αt}; a run whose constraint breaks says so; inconsistent input is refused first."""

import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendax as px

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("singular_layer")]

PAPER_GAINS = dict(a1=1.0, a2=1.0, a12=0.5, k=10.0, eps=1e-4, beta=1e5)
RTOLS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10)


def _traced_tolerances(rtol):
    """rtol/atol as arrays: one compilation serves every tolerance."""
    return dict(rtol=jnp.asarray(rtol), atol=jnp.asarray(rtol / 100))


def _limit(rtol):
    """The issue's bound: max |V/(V0 e^-αt) - 1| <= max(50 rtol, 1e-6)."""
    return max(50 * rtol, 1e-6)


@pytest.fixture(scope="module")
def tolerance_runs():
    """Cases (i)-(iii), n = 10, 25 s, the default controller, atol = rtol/100."""
    out = {}
    for case in ("i", "ii", "iii"):
        pc = px.paper_case(case)
        for rtol in RTOLS:
            r = px.simulate(pc.p, pc.controller, pc.theta0, t1=25.0, max_steps=20_000,
                            throw=False, **_traced_tolerances(rtol))  # fmt: skip
            out[case, rtol] = r
    return out


# measured (2e-4 band, matched κ): steps 181-803 over all 24 runs (the most: case iii at 1e-10;
# case ii at 1e-3: 753 at 57849ca, 642 in benchmark `singular` at 045ff9f);
# V error 2.1e-4 (case i, rtol 1e-3) down to 1.3e-7 (every case from rtol 1e-7 on)
@pytest.mark.parametrize("case", ["i", "ii", "iii"])
def test_every_tolerance_integrates_with_V_on_its_exponential(tolerance_runs, case):
    for rtol in RTOLS:
        r = tolerance_runs[case, rtol]
        assert bool(r.solved), (case, rtol, r.message)
        assert int(r.stats["steps"]) <= 1000, (case, rtol)  # measured 181-803
        assert float(r.V_error) <= _limit(rtol), (case, rtol, float(r.V_error))
        assert bool(r.success) and bool(r.constraint_held)
        # V_error is the figure the docs quote: recompute it from V(t)
        t, V = np.asarray(r.t), np.asarray(r.V)
        ref = V[0] * np.exp(-t)
        keep = ref >= 1e-6 * V[0]
        assert float(r.V_error) == pytest.approx(np.max(np.abs(V[keep] / ref[keep] - 1)))


@pytest.mark.parametrize("case", ["i", "ii", "iii"])
def test_V_error_converges_to_the_guard_bias(tolerance_runs, case):
    """From rtol 1e-7 on the error is the sliding guard's bias (~6w² = 2.4e-7 with the matched
    κ), the same at every tolerance (measured 1.3e-7 ... 1.5e-7), not the Tikhonov guard's
    2-8e-6."""
    errs = [float(tolerance_runs[case, r].V_error) for r in RTOLS[4:]]
    assert max(errs) <= 3e-7
    assert max(errs) / min(errs) <= 1.3


SINGULAR_RESULTS = Path(__file__).resolve().parent.parent / "benchmarks/results/singular.json"


@pytest.mark.parametrize("case", ["i", "ii", "iii"])
def test_the_control_pages_table_is_what_these_runs_give(tolerance_runs, case):
    """docs/control.md's table of the sliding guard is rendered from benchmark `singular`'s
    records (the same setting as these runs): each run's steps within 25 % and its V error
    within 2x of its record. Measured at 57849ca against the records of 045ff9f: V errors the
    same to 4 digits in every run, steps the same except case ii at rtol 1e-3 (753 vs 642)."""
    records = {
        r["rtol"]: r
        for r in json.loads(SINGULAR_RESULTS.read_text())
        if r["figure"].startswith(f"case ({case}), slide, rtol") and r["figure"].endswith("steps")
    }
    assert set(records) == set(RTOLS)
    for rtol in RTOLS:
        r, rec = tolerance_runs[case, rtol], records[rtol]
        assert rec["atol"] == pytest.approx(rtol / 100)
        steps, V_error = int(r.stats["steps"]), float(r.V_error)
        assert 0.75 <= steps / rec["steps"] <= 1.25, (rtol, steps, rec["steps"])
        assert 0.5 <= V_error / rec["V_error"] <= 2.0, (rtol, V_error, rec["V_error"])


def test_the_loop_reaches_A_0_at_t_star():
    """t* = 0.651 s in case (i) (docs/control.md): the first time |A|²/(2a2V) <= 1e-6 on a
    1 ms grid, every default (measured 0.651 s; the first saved σ = 1 at 0.652 s)."""
    pc = px.paper_case("i")
    r = px.simulate(pc.p, pc.controller, pc.theta0, t1=1.0, dt_save=1e-3)
    assert bool(r.success)
    t, rho2 = np.asarray(r.t), np.asarray(r.norm_A) ** 2 / (2.0 * np.asarray(r.V))  # a2 = 1
    reached = np.flatnonzero(rho2 <= 1e-6)
    assert reached.size
    assert abs(t[reached[0]] - 0.651) <= 2e-3, t[reached[0]]


# measured at every rtol 1e-3 ... 1e-10 (the largest |Q^C| of a hinge on the 0.01 s grid, and
# when): case i 290.199 N m at 1.88 s (after t*), ii 351.199 at 0.18 s, iii 805.473 at 0.16 s
# (290.195 / 351.203 / 805.476 at rtol 1e-3)
PEAKS = {"i": (290.199, 1.88), "ii": (351.199, 0.18), "iii": (805.473, 0.16)}


def test_the_loop_slides_after_t_star_and_ends_on_the_manifold(tolerance_runs):
    """t* = 0.651 s in case (i): before it Eq. (36) (σ = 0), after it the sliding motion
    (σ = 1) to the end, at every tolerance; the peak torques of cases i-iii, and when."""
    enters = []
    for rtol in RTOLS:
        r = tolerance_runs["i", rtol]
        t, sl = np.asarray(r.t), np.asarray(r.slide)
        on = np.flatnonzero(sl == 1.0)
        assert on.size and np.all(sl[on[0] :] == 1.0), rtol  # once on the manifold, it stays
        assert np.all(sl[t <= 0.64] == 0.0), rtol
        enters.append(t[on[0]])
    for (case, rtol), r in tolerance_runs.items():  # the peak torques of docs/control.md
        Q = np.abs(np.asarray(r.Q_c))
        peak, when = PEAKS[case]
        assert Q.max() == pytest.approx(peak, abs=2e-2), (case, rtol, Q.max())
        t_peak = float(np.asarray(r.t)[np.unravel_index(np.argmax(Q), Q.shape)[0]])
        assert abs(t_peak - when) <= 0.02, (case, rtol, t_peak)
    print("first saved time on the manifold, rtol 1e-3 ... 1e-10:", enters)
    assert all(0.65 <= x <= 0.66 for x in enters[2:])  # from rtol 1e-5 on: on the 0.01 s grid
    assert all(0.65 <= x <= 0.75 for x in enters[:2])


def _draws(seed, count):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        a1, a2 = rng.uniform(0.5, 2.0, 2)
        a12 = rng.uniform(0.1, 0.9) * np.sqrt(a1 * a2)
        out.append((a1, a2, a12, rng.uniform(0.5, 3.5) * np.pi))
    return out


# measured (seed 5, 4 draws x 3 tolerances): steps 170-2,157 (the most: θf = 9.5 rad at 1e-10),
# V error <= 2.2e-3 at 1e-3 (limit 5e-2), <= 2.1e-6 at 1e-6, <= 1.4e-7 at 1e-10
def test_random_feasible_gains_and_targets():
    p, theta0 = px.paper_pendulum(10), px.static_equilibrium(px.paper_pendulum(10))
    for a1, a2, a12, tf in _draws(5, 4):
        ctrl = px.LyapunovController(px.QuadraticLyapunov(tf, a1, a2, a12, n=10))
        for rtol in (1e-3, 1e-6, 1e-10):
            r = px.simulate(p, ctrl, theta0, t1=25.0, max_steps=20_000, throw=False,
                            **_traced_tolerances(rtol))  # fmt: skip
            what = (a1, a2, a12, tf, rtol)
            assert bool(r.success), (what, r.message)
            assert int(r.stats["steps"]) <= 3000, what
            assert float(r.V_error) <= _limit(rtol), (what, float(r.V_error))


def test_a_user_V_with_a_quartic_term():
    """V = Eq. (35) + k|e|⁴/4 with α = 2a12/a2 (consistent at the target, b ≥ 0 on A = 0:
    docs/paper-notes.md, 'Choosing alpha for a user V'), through the generic sliding motion."""
    pc = px.paper_case("i")
    tf = pc.controller.V.theta_f

    def fn(theta, thetadot):
        e = theta - tf
        return 0.5 * e @ e + 0.5 * thetadot @ thetadot + 0.5 * thetadot @ e + 0.0125 * (e @ e) ** 2

    ctrl = px.LyapunovController(px.CustomLyapunov(fn, alpha=1.0, theta_f=tf))
    r = px.simulate(pc.p, ctrl, pc.theta0, t1=25.0, throw=False)
    assert bool(r.success), r.message
    assert float(r.V_error) <= 1e-6
    assert np.max(np.abs(np.asarray(r.theta)[-1] - np.pi)) < 1e-3


def test_a_broken_constraint_is_reported_and_raised():
    """The Tikhonov guard with δ = 1e-8 reaches t1 with V visibly off V0 e^-t: not a success,
    and `throw=True` raises with what failed."""
    pc = px.paper_case("i", guard="tikhonov", delta=1e-8)
    r = px.simulate(pc.p, pc.controller, pc.theta0, t1=25.0, throw=False)
    assert bool(r.solved) and not bool(r.constraint_held) and not bool(r.success)
    assert float(r.V_error) > float(r.V_tol) == 1e-4
    assert "Lyapunov constraint did not hold" in r.message
    with pytest.raises(px.SimulationError, match="constraint did not hold"):
        px.simulate(pc.p, pc.controller, pc.theta0, t1=25.0)


def test_inconsistent_alpha_and_non_positive_V_are_refused_before_compute():
    """... and a V that is not a scalar, a12 <= 0 (named, not as the alpha it implies), and a
    sweep without its sliding-mode add-on: `ValueError`s naming the argument, before compute."""
    pc = px.paper_case("i")
    V = px.QuadraticLyapunov(np.pi, a1=2.0, a2=1.0, a12=0.8, alpha=3.2, n=10)
    with pytest.raises(ValueError, match="consistency condition"):
        px.simulate(pc.p, px.LyapunovController(V), pc.theta0)
    with pytest.raises(ValueError, match="consistency condition"):
        px.simulate_uncertain(pc.p, pc.p_actual, px.LyapunovController(V), pc.smc, pc.theta0)
    # α below 2 a12/a2 is allowed (the loop stays off A = 0)
    ok = px.QuadraticLyapunov(np.pi, a1=2.0, a2=1.0, a12=0.8, alpha=1.2, n=10)
    ok.check_consistency()
    neg = px.CustomLyapunov(lambda th, thd: -(th @ th) - thd @ thd - 1.0, alpha=1.0)
    with pytest.raises(ValueError, match="positive at the start"):
        px.simulate(pc.p, px.LyapunovController(neg), pc.theta0)
    vec = px.CustomLyapunov(lambda th, thd: th**2 + thd**2 + 1.0, alpha=1.0)
    with pytest.raises(ValueError, match="must return a scalar, got an array of shape"):
        px.simulate(pc.p, px.LyapunovController(vec), pc.theta0)
    with pytest.raises(ValueError, match=r"a12: must be positive, got a12 = -0.5"):
        px.QuadraticLyapunov(np.pi, a1=1.0, a2=1.0, a12=-0.5, n=10)
    with pytest.raises(ValueError, match="smc: must be a SlidingModeController"):
        px.sweep(pc.p, pc.controller, None, pc.theta0, px.paper_uncertainty(), 2)


def test_slide_parameters_are_checked_and_traced():
    V = px.QuadraticLyapunov(np.pi, n=3)
    for bad in (0.0, -1.0, np.nan, 0.5):
        with pytest.raises(ValueError, match="slide_width"):
            px.LyapunovController(V, slide_width=bad)
    with pytest.raises(ValueError, match="slide_rate"):
        px.LyapunovController(V, slide_rate=0.0)
    with pytest.raises(ValueError, match="guard"):
        px.LyapunovController(V, guard="clip")
    c = px.LyapunovController(V)
    assert c.guard == "slide" and float(c.slide_width) == 2e-4 and c.slide_rate is None
    # the band and the rate are array leaves: new values do not recompile
    leaves = eqx.filter(c, eqx.is_array)
    assert leaves.slide_width is not None
    assert eqx.filter(px.LyapunovController(V, slide_rate=3e3), eqx.is_array).slide_rate is not None


def _tight(prob):
    """`prob` at rtol 1e-10 / atol 1e-12 (traced leaves: the same compiled objective), for
    central differences whose noise, ~rtol |J| / 2h, lies below the 1e-4 they check."""
    return eqx.tree_at(lambda p: (p.rtol, p.atol), prob, (jnp.asarray(1e-10), jnp.asarray(1e-12)))


def _fd(J, z, name, h):
    zp, zm = dict(z), dict(z)
    zp[name] = z[name] + h
    zm[name] = z[name] - h
    return (float(J(zp)[0]) - float(J(zm)[0])) / (2 * h)


@pytest.mark.parametrize("case,t1", [("i", 3.0), ("i", 25.0), ("ii", 25.0), ("iii", 25.0)])
def test_gradients_through_the_hand_over_match_central_differences(case, t1):
    """Reverse-mode `value_and_grad` of every nominal term w.r.t. a1 and a12 against central
    differences (h = 1e-4 in z, at rtol 1e-10), n = 10, the paper's gains, the tuner's defaults
    (rtol 1e-9, `TUNE_APPROACH_LIMIT`); every horizon crosses t* (0.65 s in case i; cases ii
    and iii at 3 s are `test_gradients_agree_in_every_mode_and_with_differences`). Measured at
    rtol 1e-9 without the approach limit: effort 2e-5 (3 s), 1e-5 (25 s), the others ≤ 5e-6;
    settle's ∂/∂a1 is ~4e-7 against |J| = 53 (FD noise), hence the abs."""
    from pendax._gains import GainMap
    from pendax._objectives import make_objective, make_problem, value_and_grad

    prob = make_problem(case, 10, t1)
    gm = GainMap()
    z = {k: jnp.asarray(v) for k, v in gm.to_z(dict(a1=1.0, a2=1.0, a12=0.5)).items()}
    for term in ("effort", "peak", "settle", "terminal", "singular"):
        vg = value_and_grad(prob, {term: 1.0}, gm, names=("a1", "a12"))
        J = make_objective(_tight(prob), {term: 1.0}, gm)
        (val, aux), g = vg(z)
        assert bool(aux["ok"])
        for name in ("a1", "a12"):
            fd = _fd(J, z, name, 1e-4)
            tol = 1e-6 * abs(float(val)) + 1e-12
            assert float(g[name]) == pytest.approx(fd, rel=1e-4, abs=tol), (term, name)


@pytest.mark.parametrize("case", ["ii", "iii"])
def test_gradients_agree_in_every_mode_and_with_differences(case):
    """Cases (ii) and (iii), n = 10, T = 3 s (through the hand-over), at the paper's gains and
    at random feasible ones: reverse mode of every nominal term against central differences
    w.r.t. a1, a2 and a12 (≤ 1e-4 relative); for their sum, reverse mode under `jit`, traced
    without an outer `jit` and forward mode agree to 5e-11. Each route is its own compiled
    program with its own round-off; the tuner rounds its steps to `TUNE_STEP_LEVELS` sizes
    per octave, so every route takes the same steps. Measured, traced / forward off `jit`:
    case (ii) 4.0e-12 / 3.3e-12 (paper's gains), 4.7e-12 / 5.3e-12 (random); case (iii)
    4.0e-12 / 2.0e-12 (paper's), 1.9e-12 / 1.5e-12 (random). Without the rounding, with the
    approach limit: 2e-12 to 3.5e-10, and 1.4e-6 / 1.7e-6 in case (iii) at the random gains
    (the effort term); without either, 1e-6 to 1e-5 (docs/tuning.md)."""
    from pendax._gains import GainMap
    from pendax._objectives import (
        _full_weights,
        _objective,
        make_objective,
        make_problem,
        value_and_grad,
    )

    names = ("a1", "a2", "a12")
    terms = ("effort", "peak", "settle", "terminal", "singular")
    rev = make_problem(case, 10, 3.0)
    fwd = make_problem(case, 10, 3.0, mode="forward")
    gm = GainMap()
    rng = np.random.default_rng(5)
    a1, a2 = rng.uniform(0.6, 1.6, 2)
    draws = [dict(a1=1.0, a2=1.0, a12=0.5), dict(a1=a1, a2=a2, a12=0.6 * np.sqrt(a1 * a2))]
    for g0 in draws:
        z = {k: jnp.asarray(v) for k, v in gm.to_z(g0).items()}
        for term in terms:
            (val, aux), g = value_and_grad(rev, {term: 1.0}, gm)(z)
            assert bool(aux["ok"])
            J = make_objective(_tight(rev), {term: 1.0}, gm)
            for name in names:
                fd = _fd(J, z, name, 1e-4)
                tol = 1e-6 * abs(float(val)) + 1e-12
                assert float(g[name]) == pytest.approx(fd, rel=1e-4, abs=tol), (term, name, g0)
        every = {t: 1.0 for t in terms}
        (val, _), g_rev = value_and_grad(rev, every, gm)(z)
        (val_f, _), g_fwd = value_and_grad(fwd, every, gm, names=names)(z)
        w, sc = _full_weights(rev, every, None)
        eager = lambda zz, w=w, sc=sc: _objective(zz, rev, gm, w, sc, None)
        (val_e, _), g_eag = jax.value_and_grad(eager, has_aux=True)(z)
        assert float(val_f) == pytest.approx(float(val), rel=1e-10)  # programs compiled apart
        assert float(val_e) == pytest.approx(float(val), rel=1e-10)
        for name in names:
            assert float(g_eag[name]) == pytest.approx(float(g_rev[name]), rel=5e-11), name
            assert float(g_fwd[name]) == pytest.approx(float(g_rev[name]), rel=5e-11), name


@pytest.fixture(scope="module")
def uncertain_case_i():
    """Case (i), n = 10, T = 3 s (through the hand-over), uncertain: the nominal run once with
    dense output, the actual pendulum's tracking error against it (`make_problem`)."""
    from pendax._gains import GainMap
    from pendax._objectives import make_problem

    return make_problem("i", 10, 3.0, uncertain=True), GainMap()


def _uncertain_grads(uncertain_case_i, gains, terms, names):
    """{term: (value, {name: (reverse-mode AD, central difference)})} at `gains`."""
    from pendax._objectives import value_and_grad

    prob, gm = uncertain_case_i
    z = {k: jnp.asarray(v) for k, v in gm.to_z(gains).items()}
    fd = _reference_fd(prob, gm, z, names)
    out = {}
    for term in terms:
        (val, aux), g = value_and_grad(prob, {term: 1.0}, gm)(z)
        assert bool(aux["ok"])
        out[term] = float(val), {nm: (float(g[nm]), fd(term, nm)) for nm in names}
    return out


def _reference_fd(prob, gm, z, names, h=1e-4):
    """`fd(term, name)`: central differences w.r.t. each of `names`, from one pair of solves
    per name for every term (`aux["terms"]`), the error solve at rtol 1e-11 and the nominal one
    at 1e-10 (`_tight`; traced leaves: the same program) so that their noise, ~error_rtol |J| /
    2h (2e-25 for track at 1e-9), lies far below 1e-4."""
    from pendax._objectives import make_objective

    tight = eqx.tree_at(lambda p: p.error_rtol, _tight(prob), jnp.asarray(1e-11))
    J = make_objective(tight, {"effort": 1.0}, gm)
    terms = {}
    for nm in names:
        zp, zm = dict(z), dict(z)
        zp[nm], zm[nm] = z[nm] + h, z[nm] - h
        terms[nm] = J(zp)[1]["terms"], J(zm)[1]["terms"]
    return lambda term, nm: (float(terms[nm][0][term]) - float(terms[nm][1][term])) / (2 * h)


def test_uncertain_nominal_terms_have_the_nominal_gradients(uncertain_case_i):
    """The nominal terms of an uncertain problem come from the nominal solve alone: effort's
    gradient against central differences as in the nominal problem (measured 4e-6; the
    coupled solve it replaces was 3.4e-3 off), and exactly independent of the add-on's k."""
    [(_, res)] = _uncertain_grads(
        uncertain_case_i, PAPER_GAINS, ["effort"], ("a1", "a12", "k")
    ).values()
    for nm in ("a1", "a12"):
        assert res[nm][0] == pytest.approx(res[nm][1], rel=1e-4), nm
    assert res["k"] == (0.0, 0.0)


def test_uncertain_terms_match_central_differences_with_a_moderate_add_on(uncertain_case_i):
    """`track` and `Qu` w.r.t. a1, a12 and k, the add-on at eps = 1, beta = 10 (beta/eps = 10):
    reverse mode against central differences within 1e-4 (measured <= 1e-6)."""
    gains = {**PAPER_GAINS, "eps": 1.0, "beta": 10.0}
    grads = _uncertain_grads(uncertain_case_i, gains, ("track", "Qu"), ("a1", "a12", "k"))
    for term, (_, res) in grads.items():
        for nm, (ad, fd) in res.items():
            assert ad == pytest.approx(fd, rel=1e-4), (term, nm, ad, fd)


def _assert_matches(term, val, res, gains):
    """AD against central differences: 1e-4 relative, or 1e-5 of the gradient's largest
    component (a1's coordinate, where two partials cancel to 6 % of their size, and Qu's
    ∂/∂k, ~1e-9 against ∂/∂a12 = 0.85, where the differences are round-off), or 1e-6 of the
    value (the objective's own noise over a step of 1e-4)."""
    scale = max(abs(ad) for ad, _ in res.values())
    for nm, (ad, fd) in res.items():
        tol = max(1e-5 * scale, 1e-6 * abs(val))
        assert ad == pytest.approx(fd, rel=1e-4, abs=tol), (term, nm, ad, fd, gains)


@pytest.mark.parametrize("case,t1", [("i", 3.0), ("i", 25.0), ("ii", 25.0), ("iii", 25.0)])
def test_uncertain_terms_with_the_papers_add_on_match_central_differences(
    uncertain_case_i, case, t1
):
    """The paper's add-on (eps = 1e-4, beta = 1e5: the error dynamics stiff at beta/eps = 1e9
    /s, far beyond any step), n = 10, through t* (case i) and over the paper's 25 s (cases
    i-iii): reverse mode of `track` and `Qu` w.r.t. a1, a2, a12 and k against central
    differences, at the paper's gains and (3 s) at random feasible ones. The reverse pass runs
    through the accepted steps of the adaptive error solve (`solve_loop(replay=True)`); through
    the adaptive solve itself it was 3-15 % off, by an amount that moved with round-off (k 1.2 %
    and a12 4.7 % here at 3 s). Measured with the nominal at rtol 1e-10 (before 9e8bf8a):
    track <= 7.5e-5 (a2's at 3 s; the others <= 2.7e-5), Qu <= 3.1e-5; Qu's d/dk is ~1e-9
    against d/da12 = 0.85, so there the differences are round-off (9e-7 of the largest
    partial). With the tuner's nominal at rtol 1e-9 and the differences' nominal there too,
    track's d/da2 at 3 s read 1.9e-4 off; the differences now run the nominal at 1e-10
    (`_reference_fd`) and the test passes (not re-measured)."""
    from pendax._objectives import make_problem

    prob, gm = uncertain_case_i
    prob = prob if t1 == 3.0 else make_problem(case, 10, t1, uncertain=True)
    draws = [PAPER_GAINS]
    if t1 == 3.0:
        rng = np.random.default_rng(11)
        a1, a2 = rng.uniform(0.6, 1.6, 2)
        a12, k = 0.6 * np.sqrt(a1 * a2), rng.uniform(5.0, 20.0)
        draws.append({**PAPER_GAINS, "a1": a1, "a2": a2, "a12": a12, "k": k})
    for gains in draws:
        grads = _uncertain_grads((prob, gm), gains, ("track", "Qu"), ("a1", "a2", "a12", "k"))
        for term, (val, res) in grads.items():
            _assert_matches(term, val, res, gains)


def test_uncertain_forward_mode_matches_central_differences():
    """Forward mode (no recomputed steps, so no replay) of `track` and `Qu` w.r.t. a12 and k,
    the paper's add-on, case (i), n = 10, T = 3 s, against the same central differences
    (measured: track 7.2e-6, Qu 3.0e-6, the same as reverse mode; Qu's d/dk round-off)."""
    from pendax._gains import GainMap
    from pendax._objectives import make_problem, value_and_grad

    prob, gm = make_problem("i", 10, 3.0, uncertain=True, mode="forward"), GainMap()
    z = {k: jnp.asarray(v) for k, v in gm.to_z(PAPER_GAINS).items()}
    fd = _reference_fd(prob, gm, z, ("a12", "k"))
    for term in ("track", "Qu"):
        (val, aux), g = value_and_grad(prob, {term: 1.0}, gm, names=("a12", "k"))(z)
        assert bool(aux["ok"])
        res = {nm: (float(g[nm]), fd(term, nm)) for nm in ("a12", "k")}
        _assert_matches(term, float(val), res, PAPER_GAINS)
