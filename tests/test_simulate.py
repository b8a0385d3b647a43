"""Nominal closed-loop simulation (Sect. 3): the static start state, the three paper cases,
V(t) = V0 exp(-αt), the constraint residual, the A = 0 crossing and solver independence.

Compilations in this file (each ~5–7 s on the 2-core machine): Rodas5P tight tolerances with
save_steps (shared by the three cases), Rodas5P at the paper's tolerances, Rodas4, Dopri8 over
[0, 0.6] s, Tsit5 (uncontrolled pendulum; max_steps=10 error path). Kvaerno5 with
PIDController(rtol=1e-8, atol=1e-10) did not finish case (i) in 90 s here, so Rodas4 is the
second solver.
"""

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest

import pendax as px

# slow: paper-scale solves or subprocesses, not in `make test-fast`; one xdist worker for the
# whole module, so its module-scoped solves are computed once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("simulate")]

CASES = {"i": np.pi, "ii": 5 * np.pi / 4, "iii": 3 * np.pi}
GAINS = dict(a1=1.0, a2=1.0, a12=0.5)  # α = 2 a12 / a2 = 1


@pytest.fixture(scope="module")
def paper():
    p = px.paper_pendulum()
    return p, px.static_equilibrium(p)


def _controller(theta_f, delta=1e-15, guard="tikhonov"):
    V = px.QuadraticLyapunov(theta_f, **GAINS, n=10)
    return px.LyapunovController(V, delta=delta, guard=guard)


def _v_deviation(res):
    t, V = np.asarray(res.t), np.asarray(res.V)
    return t, np.abs(V / (V[0] * np.exp(-t)) - 1.0)


# max |θ(25) - θ_f| (V(25) = V0 e^-25, so |e| ~ e^-12.5 |e(0)| ~ 4e-5 rad), measured (Tikhonov
# tight runs / exact guard): (i) 1.1e-5 / 1.9e-5, (ii) 1.3e-5 / 3.1e-5, (iii) 1.0e-4 / 7.7e-5
FINAL_ERROR = {"i": 1.5e-4, "ii": 2e-4, "iii": 8e-4}


def _assert_full_run_decays(res, case, dev20, dev25):
    """The run reached 25 s, finite, with V within `dev20` of V0 e^-t up to 20 s (and
    `dev25` to 25 s) and θ(25) at the target (`FINAL_ERROR`).

    Past 20 s (V < 1e-8 V0) the relative accuracy of V is the tolerance's, not the
    controller's: |e| ~ 1e-5 rad while the solver controls θ ≈ π to rtol·|θ| ≈ 3e-8; where a
    run jumps when it leaves the A = 0 layer (t ≈ 23.3 s) differs by case and by route
    (measured at rtol 1e-8 / atol 1e-12 over 25 s, Tikhonov: 8.5e-5 (i), 1.1e-6 (ii), 2.4e-7
    (iii) now, 3.3e-7 / 1.3e-4 / 8.6e-5 in an earlier revision), so the 25 s bound is one
    for all cases."""
    assert res.success
    t, dev = _v_deviation(res)
    assert t[-1] == 25.0
    assert np.all(np.isfinite(np.asarray(res.theta)))
    assert dev[t <= 20.0].max() <= dev20, dev[t <= 20.0].max()
    assert dev.max() <= dev25, dev.max()
    # convergence to the target
    err = np.max(np.abs(np.asarray(res.theta[-1]) - CASES[case]))
    assert err < FINAL_ERROR[case], err


@pytest.fixture(scope="module")
def tight_runs(paper):
    """The three cases with delta=1e-18, rtol 1e-8, atol 1e-12 (one compilation)."""
    p, th0 = paper
    return {
        name: px.simulate(p, _controller(tf, 1e-18), th0, rtol=1e-8, atol=1e-12, save_steps=True)
        for name, tf in CASES.items()
    }


@pytest.fixture(scope="module")
def exact_runs(paper):
    """The three cases with the exact guard, delta=1e-16, rtol 1e-8, atol 1e-12."""
    p, th0 = paper
    ctrl = lambda tf: _controller(tf, 1e-16, "exact")
    return {
        name: px.simulate(p, ctrl(tf), th0, rtol=1e-8, atol=1e-12) for name, tf in CASES.items()
    }


@pytest.fixture(scope="module")
def default_run(paper):
    """Case (i) with the defaults: delta 1e-15, rtol 1e-7, atol 1e-9, Rodas5P."""
    p, th0 = paper
    return px.simulate(p, _controller(np.pi), th0)


@pytest.fixture(scope="module")
def rodas4_run(paper):
    p, th0 = paper
    return px.simulate(p, _controller(np.pi), th0, solver=px.Rodas4())


# --------------------------------------------------------------------------------------------
# The start state: the static equilibrium (docs/paper-notes.md, "The start state")
# --------------------------------------------------------------------------------------------


def test_static_equilibrium(paper):
    p, th_eq = paper
    F = np.asarray(px.gravity_forces(p, th_eq))
    assert np.max(np.abs(F)) <= 1e-13  # measured 1.9e-15 (|F| ~ 9 N m at θ = 0): round-off
    K = np.asarray(px.equilibrium_stiffness(p, th_eq))
    np.testing.assert_allclose(K, K.T, atol=1e-12)
    assert np.linalg.eigvalsh(0.5 * (K + K.T)).min() > 0
    th_eq = np.asarray(th_eq)
    # the paper prints -0.026 (measured -0.025989): half a unit of its last digit
    assert abs(th_eq[0] - (-0.026)) <= 5e-4
    # measured 1.2e-16 relative: round-off of the equilibrium solve, a factor of 100 left
    np.testing.assert_allclose(th_eq[-1], -float(p.psi[-1]), rtol=1e-14)
    assert np.all(np.diff(th_eq) < 0)  # lower bodies lean further, down to −ψ
    # theta = 0 is not an equilibrium for the L-bodies
    F0 = np.asarray(px.gravity_forces(p, jnp.zeros(10)))
    assert np.max(np.abs(F0)) > 1.0
    assert np.max(np.abs(np.asarray(px.forward_dynamics(p, jnp.zeros(10), jnp.zeros(10))))) > 0.1


def _uncontrolled(p, theta0, t1=5.0):
    def vf(t, y, args):
        th, thd = y
        return thd, px.forward_dynamics(p, th, thd)

    ts = jnp.linspace(0.0, t1, 201)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vf), diffrax.Tsit5(), 0.0, t1, 1e-3, (theta0, jnp.zeros_like(theta0)),
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=diffrax.PIDController(rtol=1e-9, atol=1e-9),
        max_steps=100_000,
    )  # fmt: skip
    return np.asarray(sol.ys[0])


def test_static_equilibrium_is_stable(paper, rng):
    p, th_eq = paper
    d = 1e-3 * rng.choice([-1.0, 1.0], 10)
    th = _uncontrolled(p, th_eq + d)
    dev = np.max(np.abs(th - np.asarray(th_eq)))
    # energy bound: sqrt(λmax/λmin of the stiffness) ≈ 3–4 times the perturbation (measured
    # 6.0e-3: 6 times the 1e-3 perturbation)
    assert dev < 1e-2, dev
    # started at theta = 0 (not an equilibrium) it swings away (measured: up to 0.48 rad)
    th0 = _uncontrolled(p, jnp.zeros(10))
    swing = np.max(np.abs(th0 - np.asarray(th_eq)))
    assert swing > 0.1 and swing > 10 * dev, (swing, dev)


# --------------------------------------------------------------------------------------------
# The three paper cases, 25 s: V(t) = V0 exp(-t)
# --------------------------------------------------------------------------------------------

# measured here (Tikhonov guard, delta 1e-18, rtol 1e-8, atol 1e-12, dtmax 0.2 s): max
#   |V/(V0 e^-t) - 1| over 25 s (i) 8.5e-5, (ii) 1.1e-6, (iii) 2.4e-7 (3.3e-7, 1.2e-6, 2.3e-7 in
#   an earlier revision: the 25 s values move, see _assert_full_run_decays); over t <= 20 s
#   2.1e-7, 6.8e-7, 1.6e-7. (Before the dtmax cap one 0.7 s step in a sliding phase could jump
#   over the exit from the layer: up to 1.5e-5 here, 1.7e-2 for case iii at the paper's
#   tolerances.) benchmarks/bench_singular.py has the delta table.


@pytest.mark.parametrize("case", CASES)
def test_paper_case_lyapunov_decay(tight_runs, case):
    # up to 20 s 7-10x the measured values; over 25 s 9x the largest (i)
    dev20 = {"i": 2e-6, "ii": 5e-6, "iii": 1.5e-6}[case]
    _assert_full_run_decays(tight_runs[case], case, dev20=dev20, dev25=8e-4)


def test_default_settings_case_i(default_run):
    res = default_run
    assert res.success
    t, dev = _v_deviation(res)
    # measured: 1.3e-5 over 25 s (3.3e-5 before the dtmax cap); final error 1.9e-5 rad
    assert dev.max() <= 1e-4, dev.max()
    err = np.max(np.abs(np.asarray(res.theta[-1]) - np.pi))
    assert err < 1.5e-4, err


def test_the_readme_first_example():
    """The README's first example as written: `paper_case("i")` (the default controller, the
    sliding guard) over 25 s with every default of `simulate`."""
    case = px.paper_case("i")
    res = px.simulate(case.p, case.controller, case.theta0, t1=25.0)
    assert bool(res.success)
    # measured 2026-12-18: 284 steps, V error 1.3e-7, final |theta - pi| 1.4e-5 rad
    assert 140 <= int(res.stats["steps"]) <= 350
    assert float(res.V_error) <= 1e-6
    assert 1e-6 < float(np.abs(np.asarray(res.theta[-1]) - case.theta_final).max()) < 1e-4


# --------------------------------------------------------------------------------------------
# The constraint residual A θ̈ - b along the trajectory, relative to α V
# --------------------------------------------------------------------------------------------


# measured max |residual| / (α V), Tikhonov guard: tight runs over 25 s (i) 6.6e-8, (ii) 2.0e-7,
# (iii) 3.9e-8, over t <= 20 s (i) 3.0e-8, (ii) 1.0e-7, (iii) 1.7e-8; default run (i) 1.7e-6
# (9.3e-7 up to 20 s). The maxima sit in the guarded layer |A|^2 ~ delta V: Tikhonov weakens
# the constraint there by design. The bounds below are 5-10x the measured values; the exact
# guard (test_exact_guard_constraint_and_decay) keeps A θ̈ = b to round-off.
RESIDUAL_25 = {"i": 5e-7, "ii": 1.5e-6, "iii": 3e-7}
RESIDUAL_20 = {"i": 2.5e-7, "ii": 8e-7, "iii": 1.5e-7}


@pytest.mark.parametrize("case", CASES)
def test_constraint_residual_tight(tight_runs, case):
    res = tight_runs[case]
    t = np.asarray(res.t)
    rel = np.abs(np.asarray(res.residual)) / np.asarray(res.V)  # α = 1
    assert rel.max() <= RESIDUAL_25[case], rel.max()
    assert rel[t <= 20.0].max() <= RESIDUAL_20[case], rel[t <= 20.0].max()


def test_constraint_residual_default(default_run):
    t = np.asarray(default_run.t)
    rel = np.abs(np.asarray(default_run.residual)) / np.asarray(default_run.V)
    assert rel.max() <= 1.5e-5, rel.max()
    assert rel[t <= 20.0].max() <= 8e-6, rel[t <= 20.0].max()


# measured with the exact guard (delta 1e-16, rtol 1e-8, atol 1e-12, dtmax 0.2 s), over 25 s:
#   max |residual| / (α V): (i) 4.6e-14, (ii) 1.3e-14, (iii) 4.0e-15 (8.8e-14, 2.0e-14,
#                           4.2e-15 in an earlier revision): round-off
#   max |V/(V0 e^-t) - 1|:  (i) 3.9e-9,  (ii) 3.4e-9,  (iii) 6.8e-9, the same up to 20 s
#   steps 3,268 / 1,038 / 1,414; peak |Q^C| 290 / 351 / 806 N m, as with Tikhonov.


@pytest.mark.parametrize("case", CASES)
def test_exact_guard_constraint_and_decay(exact_runs, case):
    res = exact_runs[case]
    dev = {"i": 3e-8, "ii": 3e-8, "iii": 5e-8}[case]  # 7-9x the measured values
    _assert_full_run_decays(res, case, dev20=dev, dev25=dev)
    rel = np.abs(np.asarray(res.residual)) / np.asarray(res.V)  # α = 1
    # round-off (the residual of a solve, relative to αV): a factor of 20-250 left for other
    # LAPACK/XLA builds, where 1e-8 (the bound before) was 1e5 times the measured value
    assert rel.max() <= 1e-12, rel.max()


# --------------------------------------------------------------------------------------------
# Before the A = 0 crossing: states agree with a tight explicit solve
# --------------------------------------------------------------------------------------------


def test_before_crossing_matches_tight_explicit_solve(paper, default_run, tight_runs):
    p, th0 = paper
    ctrl = _controller(np.pi)
    ts = jnp.asarray(np.asarray(default_run.t)[:61])  # 0 ... 0.6 s
    assert abs(float(ts[-1]) - 0.6) < 1e-12
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(px.NominalLoop(p, ctrl)), diffrax.Dopri8(), 0.0, 0.6, 1e-4,
        (th0, jnp.zeros(10)), saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12), max_steps=100_000,
    )  # fmt: skip
    ref = np.asarray(sol.ys[0])
    # measured: 8.5e-9 rad (default run), 3.1e-10 rad (tight run)
    assert np.max(np.abs(np.asarray(default_run.theta[:61]) - ref)) <= 5e-8
    assert np.max(np.abs(np.asarray(tight_runs["i"].theta[:61]) - ref)) <= 3e-9


# --------------------------------------------------------------------------------------------
# After it: V(t), convergence and torque peaks agree across solvers (states need not)
# --------------------------------------------------------------------------------------------


def test_same_V_as_kvaerno5(paper):
    """Where diffrax's Kvaerno5 succeeds (it needs the coarser guard delta = 1e-12 to cross
    A = 0), Rodas5P gives the same V(t): both trace V0 e^-t."""
    import diffrax

    p, th0 = paper
    ctrl = _controller(np.pi, 1e-12)
    kv = px.simulate(p, ctrl, th0, solver=diffrax.Kvaerno5(), max_steps=20_000)
    r5 = px.simulate(p, ctrl, th0)
    assert kv.success and r5.success
    Vk, V5 = np.asarray(kv.V), np.asarray(r5.V)
    t = np.asarray(r5.t)
    assert np.max(np.abs(Vk / V5 - 1.0)[t <= 0.6]) <= 1.5e-8  # before the crossing: 2.0e-9
    # measured 5.2e-7 (4e-4 in an earlier revision, before the dtmax cap): the guard's cost
    assert np.max(np.abs(Vk / V5 - 1.0)) <= 5e-6
    assert kv.stats["steps"] > r5.stats["steps"]


def test_solver_independence_rodas4(default_run, rodas4_run):
    r5, r4 = default_run, rodas4_run
    assert r4.success
    t, dev4 = _v_deviation(r4)
    assert dev4.max() <= 1e-4, dev4.max()  # measured 1.4e-5 (7.7e-5 ... 8.5e-5 earlier)
    V5, V4 = np.asarray(r5.V), np.asarray(r4.V)
    assert np.max(np.abs(V4 / V5 - 1.0)) <= 1.5e-5  # measured 1.6e-6
    err4 = np.max(np.abs(np.asarray(r4.theta[-1]) - np.pi))
    assert err4 < 1.5e-4  # measured 1.9e-5
    # torque peaks per hinge (measured relative difference ≤ 9.4e-6, 5e-5 in an earlier
    # revision; hinge 1 peaks at t ≈ 1.9 s, after the A = 0 crossing, the others at 0.04–0.18 s)
    pk5 = np.abs(np.asarray(r5.Q_c)).max(axis=0)
    pk4 = np.abs(np.asarray(r4.Q_c)).max(axis=0)
    np.testing.assert_allclose(pk4, pk5, rtol=8e-5)  # 8.5x the measured 9.4e-6


# --------------------------------------------------------------------------------------------
# The trajectory grazes A = 0 near t ≈ 0.64 s
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", CASES)
def test_grazes_singular_manifold(tight_runs, case):
    res = tight_runs[case]
    t = np.asarray(res.t_steps)
    ratio = np.asarray(res.norm_A_steps) ** 2 / (2 * GAINS["a2"] * np.asarray(res.V_steps))
    assert ratio.min() < 1e-6
    first = t[np.argmax(ratio < 1e-6)]
    # measured: 0.6507 (i), 0.6481 (ii), 0.6354 (iii); from θ = 0: 0.641, 0.641, 0.634, matching
    # the independent solves' 0.642, 0.642, 0.635 (docs/paper-notes.md, 'The start state')
    assert 0.6 <= first <= 0.7, first
    # at t = 0 the state is far from it (θ̇ = 0: |A|² / (2 a2 V) = a12² / (a1 a2) = 1/4);
    # measured 2.2e-16 off: round-off of a closed form, a factor of 50 left
    r0 = float(res.norm_A[0]) ** 2 / (2 * GAINS["a2"] * float(res.V[0]))
    np.testing.assert_allclose(r0, 0.25, rtol=1e-14)
    # and it is the first graze: nothing below 5e-4 before 0.6 s (measured min 2.0e-3 (i),
    # 1.8e-3 (ii), 1.1e-3 (iii); 1.0e-3–1.7e-3 in an earlier revision)
    assert ratio[t < 0.6].min() > 5e-4
    # it does not just graze: V is pinned at its floor c|e|²/(2 a2) and the state slides along
    # A = 0 for a while, leaving it later (ratio up to ~0.8 after 5 s). Measured max of the
    # ratio on [0.7, 1] s: (i) 3.8e-17, (ii) 3.2e-17 (3.4e-15, 3.2e-15 in an earlier
    # revision): A = 0 to round-off, so a factor is left there; (iii) 1.1e-6 (2.9e-6 earlier),
    # still sliding in on the layer's edge
    ts, rs = np.asarray(res.t), np.asarray(res.norm_A) ** 2 / (2 * np.asarray(res.V))
    assert rs[(ts >= 0.7) & (ts <= 1.0)].max() < {"i": 1e-13, "ii": 1e-13, "iii": 1e-5}[case]


# --------------------------------------------------------------------------------------------
# Bad input and failures
# --------------------------------------------------------------------------------------------


def test_simulate_bad_input(paper):
    p, th0 = paper
    c = _controller(np.pi)
    for kw, name in (
        (dict(rtol=0.0), "rtol"), (dict(rtol=-1e-7), "rtol"), (dict(atol=0.0), "atol"),
        (dict(atol=-1.0), "atol"), (dict(t1=0.0), "t1"), (dict(t1=-1.0), "t1"),
        (dict(rtol=np.nan), "rtol"), (dict(dtmax=0.0), "dtmax"), (dict(dtmax=-0.1), "dtmax"),
    ):  # fmt: skip
        with pytest.raises(ValueError, match=name):
            px.simulate(p, c, th0, **kw)
    with pytest.raises(ValueError, match=r"theta0.*\(10,\)"):
        px.simulate(p, c, th0[:9])
    with pytest.raises(ValueError, match="thetadot0"):
        px.simulate(p, c, th0, thetadot0=jnp.zeros(3))


def test_max_steps_failure(paper):
    p, th0 = paper
    c = _controller(np.pi)
    kw = dict(t1=1.0, solver=diffrax.Tsit5(), max_steps=10)
    with pytest.raises(px.SimulationError, match="max_steps"):
        px.simulate(p, c, th0, **kw)
    res = px.simulate(p, c, th0, throw=False, **kw)
    assert not bool(res.success)
    assert "max" in res.message.lower()
