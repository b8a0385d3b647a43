"""The nominal drive (`pendax._nominal_drive`): the sweeps' series of the nominal state, control
and accelerations against the exact functions they replace, in the sweeps' setting (the
paper's 10-body system, 25 s through t*, the sweep's nominal tolerances)."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendax as px
from pendax import _nominal_drive, _sweeps
from pendax._distributed import LANES, device_map
from pendax._nominal_drive import _exact, tabulate_drive

pytestmark = pytest.mark.slow  # paper-scale nominal solves: not in `make test-fast`


def _drive(name):
    case = px.paper_case(name)
    nominal = px.solve_nominal_dense(case.p, case.controller, case.theta0, 25.0, 1e-10, 1e-12)
    return case, nominal, tabulate_drive(nominal, case.p, case.controller)


@pytest.mark.parametrize(
    "name, bound",
    [("i", 2e-12), ("iii", 3e-11)],  # measured 2.2e-13 and 2.8e-12 (Q^C, θ̈; θ, θ̇: 1.7e-15)
)
def test_the_series_are_the_exact_nominal_functions(name, bound):
    """At 4,096 random times of [0, 25 s] (t* ≈ 0.65 s among them) each of θ, θ̇, Q^C and
    M⁻¹(Q + Q^C) from the series is within `bound` of its peak of the exact function (the
    dense output and the controller at it); θ and θ̇, polynomials on each nominal step, to
    round-off. The checked error the table reports is below 1e-11 (measured 5.5e-12, 4.2e-12)
    and the refinement stays local: at most 10 % more intervals than nominal steps (708 for
    698, 761 for 747)."""
    case, nominal, drive = _drive(name)
    p = case.p
    ts = jnp.asarray(np.random.default_rng(1).uniform(0.0, 25.0, 4096))
    exact = np.asarray(_exact(nominal, p, case.controller, ts)).reshape(-1, 4, p.n)
    series = np.asarray(jax.jit(jax.vmap(lambda t: jnp.stack(drive.evaluate(t))))(ts))
    peak = np.abs(exact).max(axis=(0, 2))
    rel = np.abs(series - exact).max(axis=(0, 2)) / peak
    assert rel[0] < 1e-14 and rel[1] < 1e-14, rel  # measured 1.6e-15, 1.4e-15
    assert rel[2] < bound and rel[3] < bound, rel
    assert float(drive.error) < 1e-11
    steps = int(np.sum(np.isfinite(np.asarray(nominal.interpolation.ts)))) - 1
    intervals = int(np.sum(np.isfinite(np.asarray(drive.starts))))
    assert steps <= intervals <= 1.1 * steps, (steps, intervals)


def test_the_series_derivative_is_the_nominal_velocity():
    """The Rosenbrock step takes ∂f/∂t through the series: d/dt of the θ series is the θ̇
    series (the dense output's derivative against its velocity: the nominal solve's own
    error, rtol 1e-10), away from the steps' ends, to 1e-8 of the peak of θ̇ (measured
    below)."""
    case, nominal, drive = _drive("i")
    ts = jnp.asarray(np.random.default_rng(2).uniform(0.0, 25.0, 1024))
    d = jax.jit(jax.vmap(lambda t: jax.jvp(lambda s: drive.evaluate(s)[0], (t,), (1.0,))[1]))
    v = jax.jit(jax.vmap(lambda t: drive.evaluate(t)[1]))
    rate, thetadot = np.asarray(d(ts)), np.asarray(v(ts))
    assert np.abs(rate - thetadot).max() / np.abs(thetadot).max() < 1e-8


def test_a_sweep_through_the_drive_is_the_exact_sweep_to_its_tolerance():
    """64 samples of the paper's uncertainty, case (i), 25 s, through the drive and through
    the exact route (`drive=None`: the controller at every stage), at the sweep's default
    tolerances (rtol 1e-7 on the error). The two differ as much as the error solve resolves
    its maxima over accepted steps: measured max |e_a| 6.1e-3, max |ė_a| 7.0e-3 apart
    relative (against 8.6e-3 and 3.2e-2 between the exact route at rtol 1e-7 and 1e-9), β
    required on the envelope grid 1.7e-12, step counts 15 %; every sample succeeds in both."""
    case, nominal, drive = _drive("i")
    p, n = case.p, case.p.n
    _, acts = px.paper_uncertainty(n).sample(jax.random.PRNGKey(2), p, LANES)
    tol = tuple(jnp.asarray(x, jnp.float64) for x in (25.0, 1e-7, 1e-14))
    theta_f = case.controller.V.theta_f * jnp.ones(n)
    batch = (acts, jnp.zeros((LANES, n)), jnp.zeros((LANES, n)))
    dev = tuple(jax.local_devices()[:1])
    run = device_map(_sweeps._TrackOne(20_000), dev)
    out = {
        k: run((nominal, d, p, case.controller, case.smc, theta_f, tol), batch)
        for k, d in (("drive", drive), ("exact", None))
    }
    a, b = out["drive"], out["exact"]
    assert np.asarray(a["success"]).all() and np.asarray(b["success"]).all()
    rel = lambda k: np.max(np.abs(np.asarray(a[k]) / np.asarray(b[k]) - 1))
    assert rel("max_abs_e") < 3e-2 and rel("max_abs_edot") < 3e-2
    assert rel("series_beta_required") < 1e-11
    assert rel("steps") < 0.3


def test_a_control_that_the_series_cannot_follow_is_reported(monkeypatch):
    """Where the checked error stays above `DRIVE_WARN` (a control that jumps inside a nominal
    step), `tabulate_drive` says so, with the time; it does not stop the sweep."""
    case = px.paper_case("i", n=3)
    nominal = px.solve_nominal_dense(case.p, case.controller, case.theta0, 1.0, 1e-10, 1e-12)
    monkeypatch.setattr(_nominal_drive, "DRIVE_WARN", 0.0)
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        tabulate_drive(nominal, case.p, case.controller)
    assert any("nominal drive" in str(w.message) and "near t =" in str(w.message) for w in got)
