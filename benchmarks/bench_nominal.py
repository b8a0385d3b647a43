"""Nominal closed loop, case (i): pendax (Rodas5P, Kvaerno5) against SciPy BDF / Radau / LSODA
and SUNDIALS CVODE on the independent NumPy model (benchmarks.baselines).

Every baseline must first agree with pendax on V(t) (max |V_b − V_pendax| / V_pendax over the
0.01 s grid ≤ 1e-3; after the A = 0 grazing at t* ≈ 0.64 s the states are not unique, V is).
A baseline that disagrees, fails or stalls is recorded with `agrees: false` / `success: false`
and its time is NOT turned into a ratio.
"""

from __future__ import annotations

import numpy as np

from ._harness import median, record, simulation_runs

NAME = "nominal"
V_TOL = 1e-3
V_TOL_TAIL = 1e-2
V_TAIL = 1e-9  # V/V0 below which V is at the atol floor (t ≳ 20.7 s): looser V_TOL_TAIL
DELTA = 1e-12  # the A = 0 guard, the same for pendax and every baseline (pendax default: 1e-15)
RTOL, ATOL = 1e-7, 1e-9


def _v_rel_dev(t_b, V_b, t_p, V_p):
    """max |V_b − V_p| / V_p on the common 0.01 s grid points (both sampled at k·0.01 s):
    (over the points with V_p ≥ V_TAIL·V0, over the tail V_p < V_TAIL·V0, last common t)."""
    kb = np.rint(np.asarray(t_b) / 0.01).astype(int)
    kp = np.rint(np.asarray(t_p) / 0.01).astype(int)
    common, ib, ip = np.intersect1d(kb, kp, return_indices=True)
    Vb, Vp = np.asarray(V_b)[ib], np.asarray(V_p)[ip]
    ok = np.isfinite(Vp) & (Vp > 0)
    if not ok.any():
        return float("inf"), float("inf"), 0.0
    dev = np.abs(Vb[ok] - Vp[ok]) / Vp[ok]
    dev = np.where(np.isfinite(dev), dev, np.inf)
    main = Vp[ok] >= V_TAIL * Vp[0]
    d_main = float(dev[main].max()) if main.any() else 0.0
    d_tail = float(dev[~main].max()) if (~main).any() else 0.0
    return d_main, d_tail, float(common[ok].max() * 0.01)


def v_agrees(d_main, d_tail):
    return d_main <= V_TOL and d_tail <= V_TOL_TAIL


def _pendax(case, t1, solver, repeats, max_steps, **kw):
    import pendax as px

    def call():
        return px.simulate(
            case.p,
            case.controller,
            case.theta0,
            t1=t1,
            rtol=RTOL,
            atol=ATOL,
            solver=solver,
            max_steps=max_steps,
            throw=False,
            **kw,
        )

    first, second, walls = simulation_runs(call, repeats)
    t, V = np.asarray(second.t), np.asarray(second.V)
    fin = np.isfinite(V)
    t_reached = float(t[fin][-1]) if fin.any() else 0.0
    Vref = V[0] * np.exp(-t[fin])
    return dict(
        res=second,
        success=bool(second.success),
        message=second.message,
        first_call_s=first,
        second_call_s=second.wall_time_s,
        compile_s=first - median(walls),
        walls=walls,
        run_s=median(walls),
        stats=second.stats,
        t=t,
        V=V,
        t_reached=t_reached,
        V_dev_ref=float(np.max(np.abs(V[fin] / Vref - 1))) if fin.any() else None,
    )


def run(quick: bool) -> list[dict]:
    import diffrax

    import pendax as px

    from .baselines import scipy_baselines as sb

    t1 = 2.0 if quick else 25.0
    reps = 2 if quick else 7
    B = NAME
    recs: list[dict] = []
    case = px.paper_case("i", delta=DELTA)

    # --- pendax Rodas5P (default solver)
    pr = _pendax(case, t1, None, reps, 200_000)
    st = pr["stats"]
    if not pr["success"]:
        raise RuntimeError(f"pendax Rodas5P failed on case (i): {pr['message']}")
    tpx = pr["run_s"]
    recs.append(
        record(
            B,
            "pendax Rodas5P run time",
            tpx,
            "s",
            quick=quick,
            repeats=len(pr["walls"]),
            walls=pr["walls"],
            stats=st,
            t1=t1,
            V_dev_ref=pr["V_dev_ref"],
            details=(
                f"median of {len(pr['walls'])}; {st['steps']} steps ({st['steps_rejected']} "
                f"rejected), {st['rhs_evaluations']} RHS, {st['jacobian_evaluations']} Jac, "
                f"{st['lu_factorisations']} LU; max|V/V0e^-t − 1| = {pr['V_dev_ref']:.1e}"
            ),
        )
    )
    recs.append(
        record(
            B,
            "pendax Rodas5P compile time",
            pr["compile_s"],
            "s",
            goal="≤ 10 s",
            goal_met=pr["compile_s"] <= 10.0,
            quick=quick,
            headline=True,
            first_call_s=pr["first_call_s"],
            second_call_s=pr["second_call_s"],
            details=f"first call {pr['first_call_s']:.2f} s − second call {pr['second_call_s']:.3f} s",
        )
    )
    recs.append(
        record(
            B,
            "pendax Rodas5P time per step",
            tpx / st["steps"] * 1e6,
            "µs",
            quick=quick,
            details=(
                f"{tpx / st['steps'] * 1e6:.0f} µs/step, "
                f"{tpx / st['jacobian_evaluations'] * 1e6:.0f} µs per (Jacobian + LU + 8 stages)"
            ),
        )
    )

    # --- pendax Kvaerno5 (diffrax ESDIRK).  With diffrax's default PID (I-controller) it
    # stalls at the A = 0 grazing (docs/paper-notes.md, 'Solver experience'); a PI controller (pcoeff = icoeff = 0.3) gets past.
    kv_steps = 5_000 if quick else 20_000
    variants = [("PI 0.3/0.3", dict(pcoeff=0.3, icoeff=0.3))]
    if not quick:
        variants.append(("default PID", {}))
    for vlabel, pid in variants:
        ss = diffrax.PIDController(rtol=RTOL, atol=ATOL, **pid)
        try:
            kv = _pendax(
                case, t1, diffrax.Kvaerno5(), 1 if quick else 5, kv_steps, stepsize_controller=ss
            )
        except Exception as exc:  # noqa: BLE001
            kv = dict(
                success=False,
                message=f"{type(exc).__name__}: {exc}",
                stats={},
                walls=[],
                run_s=float("nan"),
                t_reached=0.0,
                compile_s=None,
                V_dev_ref=None,
            )
        fig = f"pendax Kvaerno5 ({vlabel}) run time"
        if kv["success"]:
            dev, dtail, _ = _v_rel_dev(kv["t"], kv["V"], pr["t"], pr["V"])
            recs.append(
                record(
                    B,
                    fig,
                    kv["run_s"],
                    "s",
                    baseline="pendax Rodas5P",
                    baseline_value=tpx,
                    ratio=kv["run_s"] / tpx,
                    quick=quick,
                    success=True,
                    stats=kv["stats"],
                    compile_s=kv["compile_s"],
                    repeats=len(kv["walls"]),
                    V_rel_dev_vs_pendax=dev,
                    details=(
                        f"median of {len(kv['walls'])}; {kv['stats']['steps']} steps "
                        f"({kv['stats']['steps_rejected']} rejected); compile "
                        f"{kv['compile_s']:.1f} s; max|V/V0e^-t − 1| = {kv['V_dev_ref']:.1e}, "
                        f"vs Rodas5P {dev:.1e} (tail {dtail:.1e}); ratio = Kvaerno5/Rodas5P time"
                    ),
                )
            )
        else:
            recs.append(
                record(
                    B,
                    fig,
                    None,
                    "s",
                    quick=quick,
                    success=False,
                    stats=kv["stats"],
                    t_reached=kv["t_reached"],
                    message=str(kv["message"]),
                    time_to_fail_s=kv["run_s"],
                    compile_s=kv["compile_s"],
                    details=(
                        f"FAILED: {kv['message']} — reached t = {kv['t_reached']:.3g} s of "
                        f"{t1:g} after {kv['stats'].get('steps', '?')} steps "
                        f"({kv['stats'].get('steps_rejected', '?')} rejected) in "
                        f"{kv['run_s']:.1f} s (max_steps {kv_steps}); stalls at the A = 0 "
                        "grazing, t* ≈ 0.64 s (docs/paper-notes.md)"
                    ),
                )
            )

    # --- SciPy baselines
    max_wall = 30.0 if quick else 90.0
    base_times: dict[str, float] = {}
    for method in ("BDF", "LSODA", "Radau"):
        walls, r = [], None
        n_rep = 1 if quick else 3
        for _ in range(n_rep):
            r = sb.solve_nominal(
                method, "i", t_end=t1, rtol=RTOL, atol=ATOL, delta=DELTA, max_wall=max_wall
            )
            walls.append(r["wall"])
            if not r["success"] or r["wall"] > 10.0:
                break
        recs.append(
            _baseline_record(B, f"SciPy {method}", r, walls, pr, tpx, quick, t1, base_times)
        )

    # --- CVODE (scikit-sundae), max order 5 (default) and 2
    from .baselines import cvode_baseline as cb

    why = cb.cvode_available()
    if why is None:
        for q in (5, 2):
            walls, r = [], None
            for _ in range(1 if quick else 3):
                r = cb.solve_nominal(
                    "i", t_end=t1, rtol=RTOL, atol=ATOL, max_order=q, delta=DELTA, max_wall=max_wall
                )
                walls.append(r["wall"])
                if not r["success"] or r["wall"] > 10.0:
                    break
            recs.append(
                _baseline_record(B, f"CVODE BDF q≤{q}", r, walls, pr, tpx, quick, t1, base_times)
            )
    else:
        recs.append(
            record(
                B,
                "CVODE",
                None,
                "s",
                quick=quick,
                success=False,
                details=f"not installed ({why}); run benchmarks/setup_baselines.sh",
            )
        )

    # --- headline ratios
    bdf = base_times.get("SciPy BDF")
    recs.append(
        record(
            B,
            "nominal speed-up vs SciPy BDF",
            tpx,
            "s",
            baseline="SciPy BDF",
            baseline_value=bdf,
            ratio=None if bdf is None else bdf / tpx,
            goal="≥ 50×",
            goal_met=None if bdf is None else bdf / tpx >= 50,
            quick=quick,
            headline=True,
            details="" if bdf is not None else "BDF did not produce a valid (agreeing) time",
        )
    )
    cv = {k: v for k, v in base_times.items() if k.startswith("CVODE")}
    if cv:
        kbest = min(cv, key=cv.get)
        recs.append(
            record(
                B,
                "nominal speed-up vs CVODE (fastest agreeing order)",
                tpx,
                "s",
                baseline=kbest,
                baseline_value=cv[kbest],
                ratio=cv[kbest] / tpx,
                goal="> 1×",
                goal_met=cv[kbest] / tpx > 1,
                quick=quick,
                headline=True,
            )
        )
    else:
        recs.append(
            record(
                B,
                "nominal speed-up vs CVODE",
                tpx,
                "s",
                baseline="CVODE",
                goal="> 1×",
                quick=quick,
                headline=True,
                details="no valid CVODE time (not installed, failed, or disagreed on V)",
            )
        )
    if base_times:
        kb = min(base_times, key=base_times.get)
        recs.append(
            record(
                B,
                "nominal speed-up vs best baseline",
                tpx,
                "s",
                baseline=kb,
                baseline_value=base_times[kb],
                ratio=base_times[kb] / tpx,
                quick=quick,
                headline=True,
            )
        )
    return recs


def _baseline_record(B, label, r, walls, pr, tpx, quick, t1, base_times):
    ok = bool(r.get("success"))
    if "V" in r:
        dev, dtail, upto = _v_rel_dev(r["t"], r["V"], pr["t"], pr["V"])
    else:
        dev, dtail, upto = float("inf"), float("inf"), 0.0
    agrees = ok and v_agrees(dev, dtail) and upto >= t1 - 1e-9
    wall = median(walls)
    stats = dict(
        steps=r.get("n_steps"),
        rhs_evaluations=r.get("nfev"),
        jacobian_evaluations=r.get("njev"),
        lu_factorisations=r.get("nlu"),
        steps_rejected=r.get("n_err_test_fails"),
    )
    det = (
        f"{'median of ' + str(len(walls)) if len(walls) > 1 else '1 run'}; "
        f"{r.get('n_steps')} steps, {r.get('nfev')} RHS, {r.get('njev')} Jac, "
        f"{r.get('nlu')} LU; max|V−V_pendax|/V_pendax = {dev:.1e} "
        f"(tail V < {V_TAIL:g}·V0: {dtail:.1e})"
    )
    if not ok:
        det = (
            f"FAILED/STALLED ({r.get('message')}) at t = {r.get('t_reached', 0):.4g} s after "
            f"{wall:.1f} s; " + det
        )
    elif not agrees:
        det = (
            f"DISAGREES with pendax on V (> {V_TOL:g}, tail > {V_TOL_TAIL:g}): time not "
            "counted; " + det
        )
    if agrees:
        base_times[label] = wall
    return record(
        B,
        f"{label} run time",
        wall,
        "s",
        baseline="pendax Rodas5P",
        baseline_value=tpx,
        ratio=(wall / tpx) if agrees else None,
        quick=quick,
        success=ok,
        agrees=agrees,
        V_rel_dev_vs_pendax=dev,
        V_rel_dev_tail=dtail,
        delta=DELTA,
        V_dev_ref=r.get("V_dev_rel"),
        t_reached=r.get("t_reached"),
        repeats=len(walls),
        walls=walls,
        stats=stats,
        message=str(r.get("message")),
        details=det + "; ratio = baseline time / pendax time",
    )
