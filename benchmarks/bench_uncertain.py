"""Uncertain coupled system (Sect. 4.2), case (i): pendax Rodas5P against SciPy BDF (and CVODE
if installed) on the independent NumPy coupled RHS (40 states, actual state integrated).

Before its time counts, each run must satisfy the Eq. (45) bounds, max|e_a| ≤ 1e-5 and
max|ė_a| ≤ 2e-4, and agree with pendax on the nominal V(t) (≤ 1e-3 relative).  A SciPy/CVODE
run longer than the wall cap is stopped; its time is then EXTRAPOLATED linearly in t from the
part solved, and labelled so.
"""

from __future__ import annotations

import numpy as np

from ._harness import median, record, simulation_runs
from .bench_nominal import DELTA, _v_rel_dev, v_agrees

NAME = "uncertain"
RTOL, ATOL = 1e-7, 1e-10
E_MAX, EDOT_MAX = 1e-5, 2e-4


def run(quick: bool) -> list[dict]:
    import pendax as px

    from .baselines import scipy_baselines as sb

    B = NAME
    t1 = 2.0 if quick else 25.0
    reps = 2 if quick else 5
    cap = 60.0 if quick else 300.0
    case = px.paper_case("i", delta=DELTA)
    recs = []

    def call():
        return px.simulate_uncertain(
            case.p,
            case.p_actual,
            case.controller,
            case.smc,
            case.theta0,
            t1=t1,
            rtol=RTOL,
            atol=ATOL,
            throw=False,
        )

    first, r, walls = simulation_runs(call, reps)
    if not r.success:
        raise RuntimeError(f"pendax uncertain solve failed: {r.message}")
    tpx = median(walls)
    e_max = float(np.abs(np.asarray(r.e)).max())
    ed_max = float(np.abs(np.asarray(r.edot)).max())
    bounds = e_max <= E_MAX and ed_max <= EDOT_MAX
    st = r.stats
    recs.append(
        record(
            B,
            "pendax Rodas5P run time (uncertain)",
            tpx,
            "s",
            quick=quick,
            repeats=len(walls),
            walls=walls,
            stats=st,
            e_a_max=e_max,
            edot_a_max=ed_max,
            bounds_met=bounds,
            compile_s=first - walls[0],
            t1=t1,
            details=(
                f"median of {len(walls)}; {st['steps']} steps ({st['steps_rejected']} "
                f"rejected), {st['rhs_evaluations']} RHS, {st['jacobian_evaluations']} Jac; "
                f"max|e_a| = {e_max:.1e}, max|ė_a| = {ed_max:.1e} (Eq. 45: "
                f"{'met' if bounds else 'VIOLATED'}); compile {first - walls[0]:.1f} s"
            ),
        )
    )
    if not bounds:
        raise RuntimeError(f"pendax violates Eq. (45): |e_a| {e_max:.2e}, |ė_a| {ed_max:.2e}")
    t_p, V_p = np.asarray(r.t), np.asarray(r.V)

    base = {}
    runs = [
        (
            "SciPy BDF",
            lambda: sb.solve_uncertain(
                "BDF", "i", t_end=t1, rtol=RTOL, atol=ATOL, delta=DELTA, max_wall=cap
            ),
        )
    ]
    from .baselines import cvode_baseline as cb

    why = cb.cvode_available()
    if why is None:
        runs.append(
            (
                "CVODE BDF q≤2",
                lambda: cb.solve_uncertain(
                    "i", t_end=t1, rtol=RTOL, atol=ATOL, max_order=2, max_wall=cap
                ),
            )
        )
    else:
        recs.append(
            record(
                B,
                "CVODE (uncertain)",
                None,
                "s",
                quick=quick,
                success=False,
                details=f"not installed ({why}); run benchmarks/setup_baselines.sh",
            )
        )
    for label, fn in runs:
        b = fn()
        wall = b["wall"]
        t_reached = float(b.get("t_reached", 0.0))
        finished = bool(b.get("success"))
        capped = (not finished) and "wall-clock" in str(b.get("message", ""))
        eb, edb = b.get("e_a_max", np.inf), b.get("edot_a_max", np.inf)
        b_ok = eb <= E_MAX and edb <= EDOT_MAX
        dev, dtail, upto = (
            _v_rel_dev(b["t"], b["V"], t_p, V_p) if "V" in b else (np.inf, np.inf, 0.0)
        )
        agrees = b_ok and v_agrees(dev, dtail)
        extrap = None
        if finished and agrees:
            value, valid = wall, True
        elif capped and agrees and t_reached > 0.5:
            extrap = wall * t1 / t_reached
            value, valid = extrap, True
        else:
            value, valid = wall, False
        if valid:
            base[label] = (value, extrap is not None)
        det = (
            f"1 run; {b.get('n_steps')} steps, {b.get('nfev')} RHS, {b.get('njev')} Jac, "
            f"{b.get('nlu')} LU; max|e_a| = {eb:.1e}, max|ė_a| = {edb:.1e} "
            f"(Eq. 45 {'met' if b_ok else 'VIOLATED'}); max|V−V_pendax|/V_pendax = {dev:.1e} "
            f"up to t = {upto:.3g} s"
        )
        if extrap is not None:
            det = (
                f"EXTRAPOLATED: stopped at the {cap:.0f} s cap at t = {t_reached:.4g} s; "
                f"time = {wall:.1f} s × {t1:g}/{t_reached:.4g} (linear in t; the late phase "
                "is stiffer, so this likely underestimates); " + det
            )
        elif not finished:
            det = f"FAILED ({b.get('message')}) at t = {t_reached:.4g} s; " + det
        elif not agrees:
            det = "does not pass the checks: time not counted; " + det
        recs.append(
            record(
                B,
                f"{label} run time (uncertain)",
                value,
                "s",
                baseline="pendax Rodas5P",
                baseline_value=tpx,
                ratio=value / tpx if valid else None,
                quick=quick,
                success=finished,
                agrees=agrees,
                extrapolated=extrap is not None,
                t_reached=t_reached,
                measured_wall_s=wall,
                e_a_max=eb,
                edot_a_max=edb,
                V_rel_dev_vs_pendax=dev,
                stats=dict(
                    steps=b.get("n_steps"),
                    rhs_evaluations=b.get("nfev"),
                    jacobian_evaluations=b.get("njev"),
                    lu_factorisations=b.get("nlu"),
                ),
                message=str(b.get("message")),
                details=det + "; ratio = baseline / pendax",
            )
        )

    bdf = base.get("SciPy BDF")
    recs.append(
        record(
            B,
            "uncertain speed-up vs SciPy BDF"
            + (" (extrapolated BDF time)" if bdf and bdf[1] else ""),
            tpx,
            "s",
            baseline="SciPy BDF",
            baseline_value=None if bdf is None else bdf[0],
            ratio=None if bdf is None else bdf[0] / tpx,
            goal="≥ 30×",
            goal_met=None if bdf is None else bdf[0] / tpx >= 30,
            quick=quick,
            headline=True,
            details="" if bdf else "no valid BDF time",
        )
    )
    cv = base.get("CVODE BDF q≤2")
    if cv:
        recs.append(
            record(
                B,
                "uncertain speed-up vs CVODE q≤2" + (" (extrapolated)" if cv[1] else ""),
                tpx,
                "s",
                baseline="CVODE BDF q≤2",
                baseline_value=cv[0],
                ratio=cv[0] / tpx,
                quick=quick,
                headline=True,
            )
        )
    return recs
