"""The problems of the work-precision benchmark (`bench_solvers.py`) as `Case`s: the stiff set
of `stiff_problems.py`, and the paper's nominal and coupled closed loops of case (i) with their
error in V and the independent NumPy model of `baselines/` on the SciPy/CVODE side."""

from __future__ import annotations

import numpy as np

from . import stiff_problems as sp
from ._solver_runs import REF_RTOL, Case, _run_stiff_numpy
from .bench_nominal import DELTA

V_FLOOR = 1e-6  # V_ref/V0 below which the pendulum errors are not taken


def _identity(t, y, args):
    return y


def _stiff_case(P: sp.StiffProblem) -> Case:
    import jax.numpy as jnp

    return Case(
        name=P.name, title=P.title, family=P.family, f=P.jax_rhs, args=jnp.asarray(P.p),
        y0=jnp.asarray(P.y0), t1=P.t1, ts=P.output_times, observe=_identity, dt0=P.dt0,
        max_steps=100_000, atol=P.atol, error=P.error,
        run_numpy=lambda label, rtol, atol, cap: _run_stiff_numpy(P, label, rtol, atol, cap),
        ref_atol=1e-30 if P.atol_fixed is not None else P.atol(REF_RTOL), cross_rtol=1e-12,
        error_label="peak-scaled error" if P.peak_scaled else "mixed error",
    )  # fmt: skip


def _v_error(V, V_ref) -> float:
    """max |V/V_ref − 1| where V_ref ≥ V_FLOOR·V_ref[0] (over the first len(V) grid points)."""
    V, V_ref = np.asarray(V, float), np.asarray(V_ref, float)[: len(V)]
    if len(V) == 0 or not np.all(np.isfinite(V)):
        return float("inf")
    keep = V_ref >= V_FLOOR * V_ref[0]
    return float(np.max(np.abs(V[keep] / V_ref[keep] - 1.0)))


def _pendulum_cases(quick: bool) -> list[Case]:
    """The paper's nominal closed loop and the coupled nominal + actual system, case (i)."""
    import jax.numpy as jnp

    import pendax as px

    from .baselines import cvode_baseline as cb
    from .baselines import scipy_baselines as sb

    case = px.paper_case("i", delta=DELTA)
    ts = np.round(np.arange(251) * 0.1, 10)
    z = jnp.zeros(case.p.n)

    def loop_f(t, y, loop):
        return loop(t, y, None)

    def observe_nominal(t, y, loop):
        return loop.controller.V(*y)

    def observe_coupled(t, y, loop):
        th, thd, tha, thda = y
        V, Va = loop.controller.V(th, thd), loop.controller.V(tha, thda)
        return jnp.concatenate([jnp.stack([V, Va]), tha - th])

    def coupled_error(out, ref, rtol):
        out = np.asarray(out, float)
        return max(_v_error(out[:, 0], ref[:, 0]), _v_error(out[:, 1], ref[:, 1]))

    def tracking(out, ref):
        e, e_ref = np.asarray(out, float)[:, 2:], ref[:, 2:]
        return dict(e_a_max=float(np.abs(e).max()), e_a_dev=float(np.abs(e - e_ref).max()))

    def numpy_out(r, coupled):
        if "V" not in r:
            return np.zeros((0, 2) if coupled else 0)
        if not coupled:
            return np.asarray(r["V"])
        e = np.asarray(r["theta_a"]) - np.asarray(r["theta"])
        return np.column_stack([r["V"], r["V_actual"], e])

    def run(coupled):
        def go(label, rtol, atol, cap):
            kw = dict(t_end=25.0, rtol=rtol, atol=atol, delta=DELTA, max_wall=cap, dt=0.1)
            if label == "CVODE":
                f = cb.solve_uncertain if coupled else cb.solve_nominal
                r = f("i", **kw)
            else:
                f = sb.solve_uncertain if coupled else sb.solve_nominal
                r = f(label.removeprefix("SciPy "), "i", **kw)
            return dict(
                out=numpy_out(r, coupled), success=bool(r["success"]), message=str(r["message"]),
                wall=r["wall"], steps=r.get("n_steps"), nfev=r.get("nfev"), njev=r.get("njev"),
            )  # fmt: skip

        return go

    return [
        Case(
            name="nominal", title="Nominal closed loop, case (i), 25 s (20 states)",
            family="nominal", f=loop_f, args=px.NominalLoop(case.p, case.controller),
            y0=(case.theta0, z), t1=25.0, ts=ts, observe=observe_nominal, dt0=1e-4,
            max_steps=50_000, atol=lambda r: 1e-2 * r,
            error=lambda out, ref, rtol: _v_error(out, ref), run_numpy=run(False),
            ref_atol=1e-2 * REF_RTOL, cross_rtol=None if quick else 1e-11,
            error_label="max |V/V_ref − 1|",
        ),
        Case(
            name="coupled",
            title="Coupled nominal + actual, case (i), 25 s (40 states, β/ε = 1e9)",
            family="coupled", f=loop_f,
            args=px.CoupledLoop(case.p, case.p_actual, case.controller, case.smc),
            y0=(case.theta0, z, case.theta0, z), t1=25.0, ts=ts, observe=observe_coupled,
            dt0=1e-6, max_steps=50_000, atol=lambda r: 1e-3 * r, error=coupled_error,
            run_numpy=run(True), ref_atol=1e-3 * REF_RTOL,
            cross_rtol=None if quick else 1e-11, metrics=tracking,
            error_label="max |V/V_ref − 1|, |V_a/V_a,ref − 1|",
        ),
    ]  # fmt: skip


def _cases(quick: bool) -> list[Case]:
    if quick:
        return [_stiff_case(p) for p in (sp.hires(), sp.van_der_pol(1e3), sp.brusselator(64))]
    return _pendulum_cases(quick) + [_stiff_case(p) for p in sp.stiff_set(64)]
