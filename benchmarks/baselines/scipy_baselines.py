"""SciPy ``solve_ivp``-family baselines (BDF, Radau, LSODA) on the NumPy model.

Cases (Sect. 3.2): θf = π ('i'), 5π/4 ('ii'), 3π ('iii'), 25 s from the stable
static equilibrium at rest.  Nominal: rtol 1e-7, atol 1e-9.  Uncertain coupled
system (Sect. 4.2): rtol 1e-7, atol 1e-10.

Each solve returns a dict::

    t, theta, theta_dot          dense output on a 0.01 s grid
    V, V_ref, V_dev_abs, V_dev_rel  V(t), V0 e^{-αt}, max|V-Vref|/V0, max|V/Vref-1|
    V_rel_at                     V/Vref - 1 at t = 1, 5, 10, 15, 20, 25 s
    QC                           control torques on the grid
    success, message, t_reached, nfev, njev, nlu, n_steps, wall

For the uncertain case also theta_a, theta_dot_a, e_a_max, edot_a_max,
V_actual (V of the actual state).

Run ``python -m benchmarks.baselines.scipy_baselines`` for the timing table.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy.integrate import BDF, LSODA, OdeSolution, Radau

from . import numpy_model as nm

METHODS = {"BDF": BDF, "Radau": Radau, "LSODA": LSODA}


def integrate(
    method, fun, y0, t_end, rtol, atol, vectorized=True, max_wall=None, max_steps=None, **options
):
    """Step a SciPy OdeSolver by hand (what solve_ivp does), with a wall-clock
    limit, so that a stalled solve returns how far it got.

    Returns (OdeSolution or None, ts, info dict).
    """
    cls = METHODS[method] if isinstance(method, str) else method
    kw = dict(rtol=rtol, atol=atol, **options)
    if cls in (BDF, Radau):
        kw["vectorized"] = vectorized
    t0 = time.perf_counter()
    solver = cls(fun, 0.0, np.asarray(y0, float), t_end, **kw)
    ts, interps = [0.0], []
    status, message = None, ""
    while status is None:
        msg = solver.step()
        if solver.status == "failed":
            status, message = -1, msg
            break
        ts.append(solver.t)
        interps.append(solver.dense_output())
        if solver.status == "finished":
            status, message = 0, "finished"
        elif max_wall is not None and time.perf_counter() - t0 > max_wall:
            status, message = -2, f"wall-clock limit {max_wall:.0f} s reached at t={solver.t:.6g}"
        elif max_steps is not None and len(ts) - 1 >= max_steps:
            status, message = -3, f"step limit {max_steps} reached at t={solver.t:.6g}"
    wall = time.perf_counter() - t0
    ts = np.array(ts)
    sol = OdeSolution(ts, interps) if interps else None
    info = dict(
        success=status == 0,
        message=message,
        t_reached=float(ts[-1]),
        nfev=int(solver.nfev),
        njev=int(getattr(solver, "njev", -1)),
        nlu=int(getattr(solver, "nlu", -1)),
        n_steps=len(ts) - 1,
        wall=wall,
        min_step=float(np.diff(ts).min()) if len(ts) > 1 else float("nan"),
        last_steps=np.diff(ts)[-5:],
    )
    return sol, ts, info


def output_grid(t_reached, dt=0.01):
    k = int(math.floor(t_reached / dt + 1e-9))
    return np.arange(k + 1) * dt


def v_check(t, V, alpha=1.0):
    """Deviation of V(t) from V0 e^{-αt}: (max|V-Vref|/V0, max|V/Vref - 1|)."""
    Vref = V[0] * np.exp(-alpha * t)
    return Vref, float(np.max(np.abs(V - Vref)) / V[0]), float(np.max(np.abs(V / Vref - 1.0)))


def lyapunov_check_fields(t, th, thd, c):
    """V(t) on the grid and its deviation from V0 e^{-αt}."""
    V = nm.lyapunov(c, th, thd)
    Vref, dabs, drel = v_check(t, V, c.alpha)
    at = {}
    for tt in (1.0, 5.0, 10.0, 15.0, 20.0, 25.0):
        i = int(np.argmin(np.abs(t - tt)))
        if abs(t[i] - tt) < 1e-9:
            at[tt] = float(V[i] / Vref[i] - 1.0)
    return dict(V=V, V_ref=Vref, V_dev_abs=dabs, V_dev_rel=drel, V_rel_at=at)


def _nominal_setup(case, delta, pend=None, **ctrl_kw):
    p = nm.paper_pendulum() if pend is None else pend
    c = nm.Controller(theta_f=nm.theta_final(case), delta=delta, **ctrl_kw)
    return p, c


def solve_nominal(
    method="BDF",
    case="i",
    t_end=25.0,
    rtol=1e-7,
    atol=1e-9,
    delta=1e-12,
    vectorized=True,
    dt=0.01,
    max_wall=None,
    max_steps=None,
    pend=None,
    **ctrl_kw,
):
    """Case (i)/(ii)/(iii) of Sect. 3.2 on the nominal system (20 states)."""
    p, c = _nominal_setup(case, delta, pend, **ctrl_kw)
    y0 = nm.start_state(p)
    fun = nm.make_nominal_rhs(p, c)
    sol, ts, info = integrate(method, fun, y0, t_end, rtol, atol, vectorized, max_wall, max_steps)
    return _package_nominal(sol, info, p, c, dt, method=method, case=case)


def _package_nominal(sol, info, p, c, dt, **extra):
    n = p.n
    out = dict(info, **extra)
    if sol is None:
        return out
    t = output_grid(info["t_reached"], dt)
    Y = sol(t)  # (2n, len(t))
    th, thd = Y[:n].T, Y[n : 2 * n].T
    out.update(t=t, theta=th, theta_dot=thd, QC=nm.control_force(p, c, th, thd), ts=sol.ts, sol=sol)
    out.update(lyapunov_check_fields(t, th, thd, c))
    # the A = 0 crossing (docs/paper-notes.md, 'The singular manifold'): smallest
    # |A| = |∂V/∂θ̇| at the solver's own steps in [0, 2] s
    early = sol.ts[sol.ts <= 2.0]
    Ye = sol(early)
    An = np.linalg.norm(c.a2 * Ye[n : 2 * n].T + c.a12 * (Ye[:n].T - c.theta_f), axis=-1)
    i = int(np.argmin(An))
    out.update(A_min=float(An[i]), t_A_min=float(early[i]))
    return out


def solve_uncertain(
    method="BDF",
    case="i",
    t_end=25.0,
    rtol=1e-7,
    atol=1e-10,
    delta=1e-12,
    densities=nm.ACTUAL_DENSITIES,
    beta=1e5,
    eps=1e-4,
    k=10.0,
    vectorized=True,
    dt=0.01,
    max_wall=None,
    max_steps=None,
    **ctrl_kw,
):
    """Sect. 4.2: nominal + actual system (40 states), actual state integrated."""
    p, c = _nominal_setup(case, delta, **ctrl_kw)
    pa = nm.paper_pendulum(densities=densities)
    sm = nm.SlidingMode(beta=beta, eps=eps, k=k)
    y0 = nm.uncertain_start_state(p, pa)
    fun = nm.make_uncertain_rhs(p, pa, c, sm)
    sol, ts, info = integrate(method, fun, y0, t_end, rtol, atol, vectorized, max_wall, max_steps)
    out = _package_nominal(sol, info, p, c, dt, method=method, case=case)
    return _package_actual(out, sol, p, c)


def _package_actual(out, sol, p, c):
    n = p.n
    if sol is None:
        return out
    Y = sol(out["t"])
    tha, thda = Y[2 * n : 3 * n].T, Y[3 * n :].T
    out.update(
        theta_a=tha,
        theta_dot_a=thda,
        e_a_max=float(np.abs(tha - out["theta"]).max()),
        edot_a_max=float(np.abs(thda - out["theta_dot"]).max()),
        V_actual=nm.lyapunov(c, tha, thda),
    )
    return out


def summary(r) -> str:
    s = (
        f"{r.get('method', '?'):>8} {r['wall']:8.2f}s steps={r['n_steps']:6d} nfev={r['nfev']:7d} "
        f"njev={r['njev']:5d} nlu={r['nlu']:6d} t_end={r['t_reached']:.4g} ok={r['success']}"
    )
    if "V_dev_abs" in r:
        s += f" |V-Vref|/V0={r['V_dev_abs']:.2e} max|V/Vref-1|={r['V_dev_rel']:.2e}"
        at = r.get("V_rel_at", {})
        if at:
            s += " V/Vref-1@t=" + ",".join(f"{k:g}:{v:+.1e}" for k, v in at.items())
    if "e_a_max" in r:
        s += f" |e_a|max={r['e_a_max']:.2e} |ė_a|max={r['edot_a_max']:.2e}"
    if not r["success"]:
        s += f"  [{r['message']}; min step {r['min_step']:.2e}]"
    return s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="BDF,Radau,LSODA")
    ap.add_argument("--case", default="i")
    ap.add_argument("--t-end", type=float, default=25.0)
    ap.add_argument("--delta", type=float, default=1e-12)
    ap.add_argument("--uncertain", action="store_true")
    ap.add_argument("--no-vectorized", action="store_true")
    ap.add_argument("--max-wall", type=float, default=300.0)
    a = ap.parse_args(argv)
    for m in a.methods.split(","):
        f = solve_uncertain if a.uncertain else solve_nominal
        r = f(
            m,
            a.case,
            t_end=a.t_end,
            delta=a.delta,
            vectorized=not a.no_vectorized,
            max_wall=a.max_wall,
        )
        print(summary(r), flush=True)


if __name__ == "__main__":
    main()
