"""The uncertain system of Sect. 4: nominal + actual pendulum coupled by the sliding-mode
add-on Q_u = -(β/ε) s (Eqs. 38–47), the bounds of Eq. (45) and the β certificate of Eq. (53).

Compilations: one for every 25 s coupled run with an add-on (the three paper cases, p_actual = p,
Remark 5 and β = 10 share it: β, the densities and the states are traced), one for the 2 s run
without the add-on (smc=None changes the pytree structure).
"""

import numpy as np
import pytest

import pendax as px

# slow: paper-scale solves or subprocesses, not in `make test-fast`; one xdist worker for the
# whole module, so its module-scoped solves are computed once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("uncertain")]

CASES = {"i": np.pi, "ii": 5 * np.pi / 4, "iii": 3 * np.pi}


@pytest.fixture(scope="module")
def systems():
    p = px.paper_pendulum()
    pa = px.paper_pendulum(densities=px.PAPER_ACTUAL_DENSITIES)
    return p, pa, px.static_equilibrium(p)


def _controller(theta_f):
    return px.LyapunovController(px.QuadraticLyapunov(theta_f, 1.0, 1.0, 0.5, n=10))


@pytest.fixture(scope="module")
def paper_runs(systems):
    p, pa, th0 = systems
    smc = px.SlidingModeController()
    return {
        name: px.simulate_uncertain(p, pa, _controller(tf), smc, th0) for name, tf in CASES.items()
    }


def _norm_s(res):
    return np.linalg.norm(np.asarray(res.s), axis=1)


# --------------------------------------------------------------------------------------------
# Actual = nominal: nothing to correct
# --------------------------------------------------------------------------------------------


def test_actual_equal_to_nominal(systems):
    p, _, th0 = systems
    smc = px.SlidingModeController()
    res = px.simulate_uncertain(p, p, _controller(np.pi), smc, th0)
    assert res.success
    e, edot = np.asarray(res.e), np.asarray(res.edot)
    # measured: |e| ≤ 3.6e-14 rad. Both copies are integrated separately (and the coupled
    # Jacobian's LU mixes them), so e is round-off, not exactly 0.
    assert np.max(np.abs(e)) <= 1e-12
    assert np.max(np.abs(edot)) <= 1e-10
    np.testing.assert_allclose(np.asarray(res.theta_a), np.asarray(res.theta), rtol=0, atol=1e-12)
    # Q_u = -(β/ε) s = -1e9 s amplifies that round-off: measured max |Q_u| = 2.5e-4 N m,
    # ~1e-6 of the peak Q_c; an absolute 1e-12 is out of reach in float64 with β/ε = 1e9.
    qu = np.asarray(res.Q_u)
    np.testing.assert_allclose(qu, -1e9 * np.asarray(res.s), rtol=1e-12, atol=1e-20)
    assert np.max(np.abs(qu)) <= 1e-5 * np.max(np.abs(np.asarray(res.Q_c)))
    # V_a (Remark 4) is V on the actual state
    np.testing.assert_allclose(np.asarray(res.V_a), np.asarray(res.V), rtol=1e-9)
    # beta_required with identical systems: only the ė term, ≈ 0
    assert np.max(np.asarray(res.beta_required)) < 1e-3


# --------------------------------------------------------------------------------------------
# The paper's actual densities: the Eq. (45) bounds hold
# --------------------------------------------------------------------------------------------

# measured (rtol 1e-7, atol 1e-10, SlidingModeController(); steps at 57849ca, with the sliding
# guard; the rest from before it, the same to 2 digits at 57849ca); docs/uncertain.md quotes
# e, edot, beta and steps
MEASURED = {  # max|e_a|, max|ė_a|, max‖s‖, peak|Q_u|/peak|Q_c|, max β_required, steps
    "i": dict(e=7.2e-11, edot=4.0e-10, s=1.3e-9, qu_ratio=2.49e-3, beta=84.0, steps=228),
    "ii": dict(e=8.1e-11, edot=5.2e-10, s=1.6e-9, qu_ratio=2.39e-3, beta=101.5, steps=229),
    "iii": dict(e=1.9e-10, edot=1.3e-9, s=3.7e-9, qu_ratio=2.47e-3, beta=281.0, steps=241),
}


@pytest.mark.parametrize("case", CASES)
def test_paper_uncertain_bounds(paper_runs, case):
    res = paper_runs[case]
    smc = px.SlidingModeController()
    assert res.success
    assert np.asarray(res.t)[-1] == 25.0
    e, edot = np.abs(np.asarray(res.e)), np.abs(np.asarray(res.edot))
    assert np.all(np.isfinite(e)) and np.all(np.isfinite(edot))
    assert e.max() <= float(smc.bound_e) == pytest.approx(1e-5)
    assert edot.max() <= float(smc.bound_edot) == pytest.approx(2e-4)
    m, s_max = MEASURED[case], _norm_s(res).max()
    # errors are far inside the bounds (≈ 1e-10, at the absolute tolerance): within 5x of the
    # measured values above (docs/uncertain.md: 7.2e-11 and 4.0e-10 in case i)
    assert e.max() <= 5 * m["e"], e.max()
    assert edot.max() <= 5 * m["edot"], edot.max()
    assert s_max <= 5 * m["s"], s_max
    assert int(res.stats["steps"]) <= 1.5 * m["steps"], int(res.stats["steps"])
    # the actual system reaches the target too
    assert np.max(np.abs(np.asarray(res.theta_a[-1]) - CASES[case])) < 1e-3
    # Q_u is a small correction on top of Q_c, and it is doing something (the densities differ
    # by up to 2 %): within 2x of the measured 2.4-2.5e-3 either way
    ratio = np.abs(np.asarray(res.Q_u)).max() / np.abs(np.asarray(res.Q_c)).max()
    assert m["qu_ratio"] / 2 <= ratio <= 2 * m["qu_ratio"], ratio


@pytest.mark.parametrize("case", CASES)
def test_beta_certificate_paper(paper_runs, systems, case):
    res = paper_runs[case]
    br = np.asarray(res.beta_required)
    assert np.all(np.isfinite(br))
    # measured (case i, ii, iii): 84.0, 101.5, 281.0, so β = 1e5 is 350-1200x what Eq. (53)
    # asks (docs/uncertain.md: about 84, 100 and 280); held to 5 %
    assert br.max() == pytest.approx(MEASURED[case]["beta"], rel=0.05), br.max()
    # the per-instant function agrees with the stored series
    p, pa, _ = systems
    j = int(np.argmax(br))
    one = px.beta_required(
        p, pa, 10.0, res.Q_c[j], res.theta[j], res.thetadot[j], res.theta_a[j], res.thetadot_a[j]
    )
    np.testing.assert_allclose(float(one), br[j], rtol=1e-10)


def test_propose_beta_in_the_paper_setting(paper_runs, systems):
    """docs/uncertain.md: `propose_beta` in case (i) with ±150 kg/m³ gives a worst estimate of
    about 180 over the uncertainty box (its corners and 64 draws), and proposes 10x that. The
    coupled run's nominal states stand for a nominal `simulate` run (measured 181.14312 from
    them, 181.14314 from `simulate(..., t1=25.0)`)."""
    p, _, _ = systems
    model = px.paper_uncertainty(10, 150.0)
    prop = px.propose_beta(p, paper_runs["i"], k=10.0, model=model)
    assert prop["samples"] == 4 + 64
    # measured 181.1 (at a corner of the box): the page's "about 180", held to 5 %
    assert prop["beta_worst_estimate"] == pytest.approx(181.1, rel=0.05)
    assert prop["beta"] == pytest.approx(10 * prop["beta_worst_estimate"], rel=1e-12)


def test_beta_required_hand(systems, rng):
    """Eq. (53)'s right side by hand with NumPy at a random state."""
    p, pa, th0 = systems
    th = np.asarray(th0) + rng.normal(0, 0.3, 10)
    thd = rng.normal(0, 1.0, 10)
    tha, thda = th + 1e-4 * rng.normal(size=10), thd + 1e-3 * rng.normal(size=10)
    qc = rng.normal(0, 50.0, 10)
    Ma = np.asarray(px.mass_matrix(pa, tha))
    M = np.asarray(px.mass_matrix(p, th))
    dq = np.linalg.solve(
        Ma, np.asarray(px.generalized_forces(pa, tha, thda)) + qc
    ) - np.linalg.solve(M, np.asarray(px.generalized_forces(p, th, thd)) + qc)
    lam_min = np.linalg.eigvalsh(np.linalg.inv(Ma)).min()
    hand = (np.linalg.norm(dq) + 10.0 * np.linalg.norm(thda - thd)) / lam_min
    got = float(px.beta_required(p, pa, 10.0, qc, th, thd, tha, thda))
    np.testing.assert_allclose(got, hand, rtol=1e-9)


# --------------------------------------------------------------------------------------------
# Without Q_u the tracking error grows past the bounds
# --------------------------------------------------------------------------------------------


def test_without_add_on_error_grows(systems):
    p, pa, th0 = systems
    res = px.simulate_uncertain(p, pa, _controller(np.pi), None, th0, t1=2.0)
    assert res.success
    e = np.abs(np.asarray(res.e))
    # measured: max |e_a| = 0.030 rad in 2 s (1.9e-3 already by t = 0.1 s)
    assert e.max() > 1e-5
    assert e.max() > 1e3 * 1e-5
    assert np.max(np.abs(np.asarray(res.Q_u))) == 0.0


# --------------------------------------------------------------------------------------------
# Remark 5: an actual start off the nominal one is attracted into Ω_ε
# --------------------------------------------------------------------------------------------


def test_remark5_attraction_into_omega_eps(systems):
    p, pa, th0 = systems
    smc = px.SlidingModeController()
    res = px.simulate_uncertain(p, pa, _controller(np.pi), smc, th0, theta_a0=th0 + 1e-3)
    assert res.success
    t, s = np.asarray(res.t), _norm_s(res)
    np.testing.assert_allclose(s[0], 10.0 * 1e-3 * np.sqrt(10), rtol=1e-12)  # k e(0), ė(0) = 0
    assert s[0] > float(smc.eps)  # starts outside Ω_ε
    # measured: ‖s‖ = 2.2e-8 at t = 0.01 s, ≤ 8.3e-9 for t ≥ 0.1 s
    assert s[t >= 0.1].max() <= float(smc.eps)
    assert s[t >= 0.01].max() <= float(smc.eps)
    # on the sliding surface ė = -k e: e decays like 1e-3 e^{-kt} (measured 6.7e-6 at 0.5 s)
    e = np.abs(np.asarray(res.e))
    late = t >= 0.5
    assert e[late].max() <= float(smc.bound_e)
    j = int(np.argmin(np.abs(t - 0.5)))
    np.testing.assert_allclose(e[j], 1e-3 * np.exp(-10.0 * 0.5), rtol=0.05)


# --------------------------------------------------------------------------------------------
# β certificate with a deliberately small β
# --------------------------------------------------------------------------------------------


def test_small_beta_not_certified(systems):
    p, pa, th0 = systems
    smc = px.SlidingModeController(beta=10.0)
    res = px.simulate_uncertain(p, pa, _controller(np.pi), smc, th0, throw=False)
    assert res.success
    br = np.asarray(res.beta_required)
    # measured: max β_required = 84.0 > β = 10: Eq. (53) does not guarantee the bounds ...
    assert br.max() > float(smc.beta)
    # ... yet they still hold here (the certificate is sufficient, not necessary): measured
    # max |e_a| = 7.2e-7, max |ė_a| = 4.1e-6, max ‖s‖ = 1.3e-5 — 1e4× the β = 1e5 errors.
    e, edot = np.abs(np.asarray(res.e)), np.abs(np.asarray(res.edot))
    assert e.max() <= float(smc.bound_e)
    assert edot.max() <= float(smc.bound_edot)
    assert _norm_s(res).max() <= float(smc.eps)
    assert e.max() > 1e-8  # visibly worse than with β = 1e5 (≈ 1e-10)


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


def test_uncertain_bad_input(systems):
    p, pa, th0 = systems
    smc = px.SlidingModeController()
    c = _controller(np.pi)
    with pytest.raises(ValueError, match="p_actual"):
        px.simulate_uncertain(p, px.paper_pendulum(9), c, smc, th0)
    with pytest.raises(ValueError, match="theta_a0"):
        px.simulate_uncertain(p, pa, c, smc, th0, theta_a0=th0[:9])
    with pytest.raises(ValueError, match="theta0"):
        px.simulate_uncertain(p, pa, c, smc, th0[:9])
    with pytest.raises(ValueError, match="atol"):
        px.simulate_uncertain(p, pa, c, smc, th0, atol=0.0)
    with pytest.raises(ValueError, match="t1"):
        px.simulate_uncertain(p, pa, c, smc, th0, t1=-1.0)
