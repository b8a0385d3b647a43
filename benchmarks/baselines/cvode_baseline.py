"""SUNDIALS CVODE (BDF, Newton, dense direct linear solver) via scikit-sundae.

Same NumPy right-hand side, same tolerances and the same result dict as
:mod:`benchmarks.baselines.scipy_baselines`, with CVODE's own statistics.
scikit-sundae (``sksundae``) returns only ``nfev`` and ``njev`` with a solution;
the other counters are read from the solver's CVODE memory with the ``CVodeGet*``
functions of the SUNDIALS library that sksundae loaded (:func:`_stats_reader`,
checked against sksundae's own ``nfev``).  Where that is not possible (another
sksundae layout) the solve steps one internal step at a time instead and counts
steps from Python; the counters only CVODE knows are then -1.

    n_steps   CVodeGetNumSteps (fallback: successful one-step calls)
    nfev      CVodeGetNumRhsEvals (excludes the difference-quotient Jacobian's)
    njev      CVodeGetNumJacEvals: with ``jac='internal'`` CVODE's own dense
              difference quotient (N RHS calls each), with ``jac='fd'`` a
              vectorised forward-difference Jacobian supplied from Python (one
              batched RHS call each), or an analytic ``jac(t, y)``
    nlu       CVodeGetNumLinSolvSetups (each one an LU of I - γJ)
    n_err_test_fails  CVodeGetNumErrTestFails
    last_order, last_step  CVodeGetLastOrder, CVodeGetLastStep
    nfev_total  all Python RHS calls (incl. the Jacobian's)
    min_step  smallest step taken (fallback mode only, else nan)

Output is CVODE's own interpolant at the grid times (``CV_NORMAL`` with tstop =
t_end, as ``sksundae.cvode.CVODE.solve`` does), driven from Python one output
time at a time so that a wall-clock stop (``max_wall``: the RHS raises, CVODE
returns CV_RHSFUNC_FAIL, flag -8) keeps the solution computed so far.

docs/paper-notes.md, "Solver experience": at CVODE's default max order 5 a
CVODE run of case (i) "succeeded" with V off by 5.4·V0; with max order 2 it
was right.  ``max_order`` is exposed and the V(t) check is in the dict: check
it before timing.

Install: ``bash benchmarks/setup_baselines.sh`` (``pip install
scikit-sundae==1.2.0``: binary wheels that bundle SUNDIALS 7.9, Python 3.11-3.15).
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import glob
import os
import time

import numpy as np

from . import numpy_model as nm
from .scipy_baselines import _package_actual, lyapunov_check_fields, output_grid

CV_RHSFUNC_FAIL = -8  # CVODE's flag when the RHS fails unrecoverably (the wall-clock stop)


def cvode_available() -> str | None:
    """None if scikit-sundae's CVODE imports, else why not (for the benchmarks' records)."""
    try:
        import sksundae.cvode  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - absent is a fact to record
        return f"{type(exc).__name__}: {exc}"
    return None


class _WallClockStop(Exception):
    """Raised by the RHS past the deadline: CVODE stops with CV_RHSFUNC_FAIL."""


@functools.cache
def _cvode_lib():
    """ctypes handle of the SUNDIALS CVODE library sksundae's extension has loaded, or None."""
    import sksundae._cy_cvode as cy

    path = None
    try:  # Linux: the very file the process has mapped (not some other SUNDIALS)
        with open("/proc/self/maps") as fh:
            for line in fh:
                if "libsundials_cvode" in line:
                    path = line.split(None, 5)[-1].strip()
                    break
    except OSError:
        pass
    if path is None:  # wheels: scikit_sundae.libs (Linux, Windows), sksundae/.dylibs (macOS)
        here = os.path.dirname(cy.__file__)
        for pat in ("../scikit_sundae.libs/*sundials_cvode*", ".dylibs/*sundials_cvode*"):
            hits = sorted(glob.glob(os.path.join(here, pat)))
            if hits:
                path = hits[0]
                break
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return None
    for name, ctype in (
        ("CVodeGetNumSteps", ctypes.c_long),
        ("CVodeGetNumRhsEvals", ctypes.c_long),
        ("CVodeGetNumLinSolvSetups", ctypes.c_long),
        ("CVodeGetNumErrTestFails", ctypes.c_long),
        ("CVodeGetNumJacEvals", ctypes.c_long),
        ("CVodeGetLastOrder", ctypes.c_int),
        ("CVodeGetLastStep", ctypes.c_double),
        ("CVodeGetCurrentTime", ctypes.c_double),
    ):
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = [ctypes.c_void_p, ctypes.POINTER(ctype)], ctypes.c_int
        fn.out_type = ctype
    return lib


def _stats_reader(solver):
    """A function returning CVODE's counters for a sksundae ``CVODE`` (after ``init_step``),
    or None where its CVODE memory cannot be found safely.

    sksundae 1.2 keeps the ``void *cvode_mem`` as the first field of its Cython extension
    object (after the object header and the vtable pointer), followed by the ``SUNContext``;
    SUNDIALS' ``CVodeMemRec`` starts with that same ``SUNContext``.  Both pointers must
    agree before anything is called, and the caller checks ``nfev`` against sksundae's.
    """
    import sksundae

    inner = getattr(solver, "_CVODE__CVODE", None)
    if not str(getattr(sksundae, "__version__", "")).startswith("1.2.") or inner is None:
        return None
    lib = _cvode_lib()
    ptr = ctypes.sizeof(ctypes.c_void_p)
    off = object.__basicsize__ + ptr  # PyObject_HEAD, then Cython's vtable pointer
    if lib is None or type(inner).__basicsize__ < off + 2 * ptr:
        return None
    mem = ctypes.c_void_p.from_address(id(inner) + off).value
    ctx = ctypes.c_void_p.from_address(id(inner) + off + ptr).value
    if not mem or not ctx or ctypes.c_void_p.from_address(mem).value != ctx:
        return None

    def get(name):
        fn = getattr(lib, name)
        v = fn.out_type()
        return v.value if fn(mem, ctypes.byref(v)) == 0 else None

    def read():
        return dict(
            n_steps=get("CVodeGetNumSteps"),
            nfev=get("CVodeGetNumRhsEvals"),
            nlu=get("CVodeGetNumLinSolvSetups"),
            n_err_test_fails=get("CVodeGetNumErrTestFails"),
            njev=get("CVodeGetNumJacEvals"),
            last_order=get("CVodeGetLastOrder"),
            last_step=get("CVodeGetLastStep"),
            t_cur=get("CVodeGetCurrentTime"),
        )

    return read


def integrate(
    fun,
    y0,
    ts,
    rtol,
    atol,
    max_order=5,
    max_wall=None,
    max_steps=10**7,
    jac="internal",
    max_step=0.0,
):
    """CVODE BDF/Newton/dense on ``y' = fun(t, y)`` from ``ts[0]``, output at the times ``ts``.

    ``jac``: ``'internal'`` (CVODE's difference quotient), ``'fd'`` (batched forward
    differences from Python) or a callable ``jac(t, y) -> (N, N)``.  ``max_steps`` bounds
    the steps between two output times (CVODE's mxstep; in the one-step fallback, all
    steps).  Returns the info dict (module
    docstring) with ``t_out``, ``y_out``: the output times reached and the states there.
    """
    from sksundae.cvode import CVODE

    y0 = np.asarray(y0, float)
    ts = np.asarray(ts, float)
    t_end = float(ts[-1])
    calls = {"rhs": 0, "jac": 0}
    t0 = time.perf_counter()
    deadline = None if max_wall is None else t0 + max_wall

    def rhs(t, y, ydot):
        calls["rhs"] += 1
        if deadline is not None and time.perf_counter() > deadline:
            raise _WallClockStop  # CVODE stops (unrecoverable RHS failure), sksundae re-raises
        ydot[:] = fun(t, y)

    opts = dict(
        method="BDF",
        rtol=float(rtol),
        atol=float(atol),
        linsolver="dense",
        max_order=int(max_order),
        max_num_steps=int(max_steps),
        max_step=float(max_step),
    )
    if callable(jac):

        def jacfn(t, y, fy, J):
            calls["jac"] += 1
            J[:, :] = jac(t, y)

        opts["jacfn"] = jacfn
    elif jac == "fd":
        eps = np.sqrt(np.finfo(float).eps)

        def jacfn(t, y, fy, J):
            calls["jac"] += 1
            h = eps * np.maximum(np.abs(y), 1.0)
            J[:, :] = (fun(t, y[:, None] + np.diag(h)) - fy[:, None]) / h

        opts["jacfn"] = jacfn
    elif jac != "internal":
        raise ValueError(f"jac={jac!r}: 'internal', 'fd' or a callable")
    solver = CVODE(rhs, **opts)
    t_out, y_out, hs = [float(ts[0])], [y0.copy()], []
    flag, message, stopped = 0, "", False
    r = solver.init_step(float(ts[0]), y0)  # allocates CVODE; no RHS call yet
    read = _stats_reader(solver)
    onestep = read is None  # fallback: count the steps from Python
    t_prev, i = float(ts[0]), 1
    try:
        while i < len(ts):
            if onestep:
                r = solver.step(t_end, method="onestep", tstop=t_end)
                if r.status >= 0 and r.t > t_prev:  # (after an interpolation CVODE
                    hs.append(r.t - t_prev)  # first hands back t_n again: no step)
                    t_prev = r.t
                    while i < len(ts) and ts[i] <= r.t:  # CVODE's interpolant, no new step
                        ri = solver.step(float(ts[i]), method="normal")
                        t_out.append(float(ri.t))
                        y_out.append(ri.y)
                        i += 1
                    if len(hs) >= max_steps and i < len(ts):
                        flag, message = -1, f"step limit {max_steps} reached"
                        break
            else:
                r = solver.step(float(ts[i]), method="normal", tstop=t_end)
                if r.status >= 0:
                    t_out.append(float(r.t))
                    y_out.append(r.y)
                    i += 1
            flag, message = int(r.status), str(r.message)
            if r.status < 0:
                break
    except _WallClockStop:
        stopped, flag = True, CV_RHSFUNC_FAIL
        message = f"wall-clock limit {max_wall:g} s reached"
    wall = time.perf_counter() - t0
    t_out, y_out = np.asarray(t_out), np.asarray(y_out)
    success = flag >= 0 and not stopped and abs(t_out[-1] - t_end) < 1e-12
    # sksundae's result carries nfev/njev, except after a wall-clock stop (it raised)
    nfev, njev = (None, None) if stopped else (int(r.nfev), int(r.njev))
    st = None if onestep else read()
    if st is not None and not stopped and (st["nfev"], st["njev"]) != (nfev, njev):
        st = None  # not the memory we thought: trust nothing from it
    if stopped and st is not None:
        nfev, njev = st["nfev"], st["njev"]
    elif stopped:  # fallback after a stop: only the Python-side counts
        njev = calls["jac"] if jac != "internal" else None
    if success:
        t_reached = t_end
    elif st is not None:
        t_reached = float(st["t_cur"])
    else:
        t_reached = float(t_prev) if onestep else float(t_out[-1])
    info = dict(
        success=bool(success),
        message=message,
        flag=int(flag),
        t_reached=t_reached,
        n_steps=int(st["n_steps"]) if st is not None else (len(hs) if onestep else -1),
        nfev=-1 if nfev is None else int(nfev),
        njev=-1 if njev is None else int(njev),
        nlu=int(st["nlu"]) if st is not None else -1,
        nfev_total=calls["rhs"] + (calls["jac"] if jac == "fd" else 0),
        n_err_test_fails=int(st["n_err_test_fails"]) if st is not None else -1,
        last_order=int(st["last_order"]) if st is not None else -1,
        max_order=max_order,
        wall=wall,
        min_step=float(min(hs)) if hs else float("nan"),
        t_out=t_out,
        y_out=y_out,
        last_step=float(st["last_step"]) if st is not None else float(hs[-1] if hs else np.nan),
    )
    return info


def _cvode_solve(fun, y0, t_end, rtol, atol, max_order, dt, max_wall, max_steps, jac, max_step=0.0):
    grid = output_grid(t_end, dt)
    if grid[-1] < t_end - 1e-12:
        grid = np.append(grid, t_end)
    return integrate(fun, y0, grid, rtol, atol, max_order, max_wall, max_steps, jac, max_step)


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
