"""SUNDIALS CVODE (BDF, Newton, dense direct linear solver) via scikits-odes.

Same NumPy right-hand side, same tolerances and the same result dict as
:mod:`benchmarks.baselines.scipy_baselines`, with CVODE's own statistics:

    n_steps   CVodeGetNumSteps
    nfev      CVodeGetNumRhsEvals (excludes the difference-quotient Jacobian's)
    njev      Jacobian evaluations: with ``jac='internal'`` (CVODE's own dense
              difference quotient, N RHS calls each) counted as
              (Python RHS calls - nfev) / N, which is exact for that scheme;
              with ``jac='fd'`` (a vectorised forward-difference Jacobian
              supplied from Python, one batched RHS call) counted directly
    nlu       CVodeGetNumLinSolvSetups (each one an LU of I - γJ)
    nfev_total  all Python RHS calls (incl. the Jacobian's)

docs/paper-notes.md, "Solver experience": at CVODE's default max order 5 a
CVODE run of case (i) "succeeded" with V off by 5.4·V0; with max order 2 it
was right.  ``max_order`` is exposed and the V(t) check is in the dict: check
it before timing.

Install: ``bash benchmarks/setup_baselines.sh`` (Debian libsundials-dev 6.4 +
``scikits-odes==2.7.0``, built from source against it).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from . import numpy_model as nm
from .scipy_baselines import _package_actual, lyapunov_check_fields, output_grid


def _cvode_solve(fun, y0, t_end, rtol, atol, max_order, dt, max_wall, max_steps, jac, max_step=0.0):
    from scikits.odes import ode

    N = len(y0)
    calls = {"rhs": 0, "jac": 0}
    t0 = time.perf_counter()
    deadline = None if max_wall is None else t0 + max_wall
    state = {"stopped": False, "t": 0.0}

    def rhs(t, y, ydot):
        calls["rhs"] += 1
        if deadline is not None and time.perf_counter() > deadline:
            state["stopped"] = True
            return -1  # unrecoverable: CVODE stops and returns what it has
        state["t"] = t
        ydot[:] = fun(t, y)
        return 0

    opts = dict(
        old_api=False,
        rtol=rtol,
        atol=atol,
        order=max_order,
        lmm_type="BDF",
        nonlinsolver="newton",
        linsolver="dense",
        max_steps=max_steps,
        max_step_size=max_step,
    )
    if jac == "fd":
        eps = np.sqrt(np.finfo(float).eps)

        def jacfn(t, y, fy, J):
            calls["jac"] += 1
            h = eps * np.maximum(np.abs(y), 1.0)
            Y = y[:, None] + np.diag(h)
            J[:, :] = (fun(t, Y) - fy[:, None]) / h
            return 0

        opts["jacfn"] = jacfn
    solver = ode("cvode", rhs, **opts)
    grid = output_grid(t_end, dt)
    if grid[-1] < t_end - 1e-12:
        grid = np.append(grid, t_end)
    r = solver.solve(grid, np.asarray(y0, float))
    wall = time.perf_counter() - t0
    info_c = solver.get_info()
    t_out, y_out = np.asarray(r.values.t), np.asarray(r.values.y)
    success = r.flag >= 0 and len(t_out) and abs(t_out[-1] - grid[-1]) < 1e-12
    t_reached = float(r.errors.t) if r.errors.t is not None else float(t_out[-1])
    msg = r.message if not state["stopped"] else f"wall-clock limit {max_wall:.0f} s reached"
    nfev = int(info_c["NumRhsEvals"])
    if jac == "fd":
        njev = calls["jac"]
    else:
        njev = (calls["rhs"] - nfev) // N
    info = dict(
        success=bool(success),
        message=str(msg),
        flag=int(r.flag),
        t_reached=t_reached if not success else float(grid[-1]),
        n_steps=int(info_c["NumSteps"]),
        nfev=nfev,
        njev=int(njev),
        nlu=int(info_c["NumLinSolvSetups"]),
        nfev_total=calls["rhs"],
        n_err_test_fails=int(info_c.get("NumErrTestFails", -1)),
        last_order=int(info_c.get("LastOrder", -1)),
        max_order=max_order,
        wall=wall,
        min_step=float("nan"),
        t_out=t_out,
        y_out=y_out,
        last_step=float(info_c.get("LastStep", np.nan)),
    )
    return info


def solve_nominal(
    case="i",
    t_end=25.0,
    rtol=1e-7,
    atol=1e-9,
    delta=1e-12,
    max_order=5,
    dt=0.01,
    max_wall=None,
    max_steps=10**7,
    jac="internal",
    pend=None,
    **ctrl_kw,
):
    p = nm.paper_pendulum() if pend is None else pend
    c = nm.Controller(theta_f=nm.theta_final(case), delta=delta, **ctrl_kw)
    fun = nm.make_nominal_rhs(p, c)
    info = _cvode_solve(
        fun, nm.start_state(p), t_end, rtol, atol, max_order, dt, max_wall, max_steps, jac
    )
    return _package(info, p, c, method=f"CVODE-q{max_order}", case=case)


def solve_uncertain(
    case="i",
    t_end=25.0,
    rtol=1e-7,
    atol=1e-10,
    delta=1e-12,
    max_order=5,
    densities=nm.ACTUAL_DENSITIES,
    beta=1e5,
    eps=1e-4,
    k=10.0,
    dt=0.01,
    max_wall=None,
    max_steps=10**7,
    jac="internal",
    **ctrl_kw,
):
    p = nm.paper_pendulum()
    pa = nm.paper_pendulum(densities=densities)
    c = nm.Controller(theta_f=nm.theta_final(case), delta=delta, **ctrl_kw)
    fun = nm.make_uncertain_rhs(p, pa, c, nm.SlidingMode(beta=beta, eps=eps, k=k))
    info = _cvode_solve(
        fun,
        nm.uncertain_start_state(p, pa),
        t_end,
        rtol,
        atol,
        max_order,
        dt,
        max_wall,
        max_steps,
        jac,
    )
    out = _package(info, p, c, method=f"CVODE-q{max_order}", case=case)
    if "t" not in out:
        return out
    sol = _GridSol(out["t"], out["y_out"])
    return _package_actual(out, sol, p, c)


class _GridSol:
    def __init__(self, t, y):
        self.t, self.y = t, y

    def __call__(self, t):
        idx = np.searchsorted(self.t, t)
        return self.y[idx].T


def _package(info, p, c, **extra):
    n = p.n
    t, Y = info.pop("t_out"), info.pop("y_out")
    out = dict(info, **extra)
    keep = np.abs(t / 0.01 - np.round(t / 0.01)) < 1e-6 if len(t) else t.astype(bool)
    t, Y = t[keep], Y[keep]
    out["y_out"] = Y
    if len(t) < 2:
        return out
    th, thd = Y[:, :n], Y[:, n : 2 * n]
    out.update(t=t, theta=th, theta_dot=thd, QC=nm.control_force(p, c, th, thd))
    out.update(lyapunov_check_fields(t, th, thd, c))
    return out


def main(argv=None):
    from .scipy_baselines import summary

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="i")
    ap.add_argument("--orders", default="5,2")
    ap.add_argument("--t-end", type=float, default=25.0)
    ap.add_argument("--delta", type=float, default=1e-12)
    ap.add_argument("--jac", default="internal", choices=["internal", "fd"])
    ap.add_argument("--uncertain", action="store_true")
    ap.add_argument("--max-wall", type=float, default=300.0)
    a = ap.parse_args(argv)
    for q in [int(x) for x in a.orders.split(",")]:
        f = solve_uncertain if a.uncertain else solve_nominal
        r = f(a.case, t_end=a.t_end, delta=a.delta, max_order=q, jac=a.jac, max_wall=a.max_wall)
        print(summary(r), flush=True)


if __name__ == "__main__":
    main()
