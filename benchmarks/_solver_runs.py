"""Running the solvers of the work-precision benchmark (`bench_solvers.py`, whose docstring
describes the method): the solvers compared (`JaxSolver`, the NumPy-side labels), the problem
interface they run on (`Case`), the SciPy/CVODE runs of the stiff set, the JAX runs (jitted once
per solver and problem family, timed, diffrax's evaluations counted by a host callback), the
tolerance walk with its caps, and the pendax Rodas5P reference."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

from . import stiff_problems as sp
from ._harness import median

REF_RTOL = 1e-13
COUNT_CAP = 50_000  # host callbacks an instrumented diffrax run may make (≈ 20 µs each)


# ------------------------------------------------------------------------------ solvers
@dataclasses.dataclass(frozen=True)
class JaxSolver:
    """A diffrax-API solver: `make()` builds it; `pid` extra PIDController arguments; `imex`:
    a KenCarp method, given `MultiTerm(ODETerm(0), ODETerm(f))`."""

    label: str
    group: str  # "pendax" or "diffrax"
    make: Callable
    pid: tuple = ()
    imex: bool = False


def _jax_solvers(quick: bool) -> list[JaxSolver]:
    import diffrax
    import optimistix as optx

    from pendax import solvers as ps

    def newton():
        return diffrax.with_stepsize_controller_tols(optx.Newton)()

    out = [
        JaxSolver("Rodas5P", "pendax", ps.Rodas5P),
        JaxSolver("Rodas4", "pendax", ps.Rodas4),
        JaxSolver("ROS34PW2", "pendax", ps.ROS34PW2),
        JaxSolver("Kvaerno5", "diffrax", diffrax.Kvaerno5),
        JaxSolver("Kvaerno5 PI", "diffrax", diffrax.Kvaerno5, (("pcoeff", 0.3), ("icoeff", 0.3))),
        JaxSolver("Kvaerno5 Newton", "diffrax", lambda: diffrax.Kvaerno5(root_finder=newton())),
        JaxSolver("KenCarp4", "diffrax", lambda: diffrax.KenCarp4(root_finder=newton()), imex=True),
        JaxSolver("KenCarp5", "diffrax", lambda: diffrax.KenCarp5(root_finder=newton()), imex=True),
    ]
    keep = {"Rodas5P", "ROS34PW2", "Kvaerno5", "Kvaerno5 PI", "KenCarp5"}
    return [s for s in out if s.label in keep] if quick else out


NUMPY_SOLVERS = ("SciPy Radau", "SciPy BDF", "SciPy LSODA", "CVODE")
NUMPY_SOLVERS_QUICK = ("SciPy Radau", "SciPy BDF", "CVODE")


def _cvode_available() -> str | None:
    """None if scikit-sundae's CVODE imports, else why not."""
    from .baselines.cvode_baseline import cvode_available

    return cvode_available()


# ------------------------------------------------------------------------------ problem interface
@dataclasses.dataclass(eq=False)
class Case:
    """One problem of the benchmark, for both sides.

    JAX: vector field `f(t, y, args)`, `args`, `y0` (a pytree), `t1`, output times `ts`,
    `observe(t, y, args)` (what is saved at `ts`), `dt0`, `max_steps`; cases of one `family`
    share one compilation. NumPy: `run_numpy(label, rtol, atol, cap)` → dict(out, success,
    message, wall, steps, nfev, njev). `atol(rtol)`, `error(out, ref, rtol)`, the reference
    atol `ref_atol`, `cross_rtol` of the independent SciPy Radau check (None: not made), and
    `error_label` (for the figure) and `metrics(out, ref)`: further figures of a successful
    run for the curve data.
    """

    name: str
    title: str
    family: str
    f: Callable
    args: object
    y0: object
    t1: float
    ts: np.ndarray
    observe: Callable
    dt0: float
    max_steps: int
    atol: Callable[[float], float]
    error: Callable[[np.ndarray, np.ndarray, float], float]
    run_numpy: Callable[[str, float, float, float], dict]
    ref_atol: float
    cross_rtol: float | None
    error_label: str = "mixed error"
    metrics: Callable[[np.ndarray, np.ndarray], dict] = lambda out, ref: {}


# ------------------------------------------------------------------------------ NumPy runs
def _run_stiff_numpy(P: sp.StiffProblem, label: str, rtol, atol, cap) -> dict:
    if label == "CVODE":
        return _cvode_stiff(P, rtol, atol, cap)
    from scipy.integrate import BDF, LSODA, Radau

    cls = {"SciPy Radau": Radau, "SciPy BDF": BDF, "SciPy LSODA": LSODA}[label]
    ts = P.output_times
    t0 = time.perf_counter()
    s = cls(P.numpy_rhs, 0.0, P.y0.copy(), P.t1, rtol=rtol, atol=atol, jac=P.numpy_jac)
    out, steps, message = [], 0, "finished"
    while s.status == "running":
        msg = s.step()
        steps += 1
        if s.status == "failed":
            message = str(msg)
            break
        while len(out) < len(ts) and ts[len(out)] <= s.t:
            t = ts[len(out)]
            out.append(s.y.copy() if t == s.t else s.dense_output()(t))
        if s.status == "running" and time.perf_counter() - t0 > cap:
            message = f"wall-clock cap {cap:.0f} s reached at t = {s.t:.4g}"
            break
    wall = time.perf_counter() - t0
    ok = s.status == "finished" and len(out) == len(ts)
    return dict(out=np.array(out), success=ok, message=message, wall=wall, steps=steps,
                nfev=int(s.nfev), njev=int(s.njev))  # fmt: skip


def _cvode_stiff(P: sp.StiffProblem, rtol, atol, cap) -> dict:
    """CVODE (BDF, Newton, dense, analytic Jacobian) as in `baselines/cvode_baseline.py`."""
    from .baselines import cvode_baseline as cb

    ts = P.output_times
    r = cb.integrate(P.numpy_rhs, P.y0, np.concatenate([[0.0], ts]), rtol, atol, max_order=5,
                     max_wall=cap, jac=P.numpy_jac)  # fmt: skip
    out = r["y_out"][1:]
    ok = r["success"] and len(out) == len(ts)
    return dict(out=out, success=bool(ok), message=r["message"], wall=r["wall"],
                steps=r["n_steps"], nfev=r["nfev"], njev=r["njev"])  # fmt: skip


# ------------------------------------------------------------------------------ JAX runs
def _count_calls(f: Callable, counts: dict) -> Callable:
    """`f` with every call counted into `counts`: "rhs" for a plain evaluation, "jac" for a
    Jacobian-type pass (a JVP, jacfwd or linearize through `f`, which also yields f)."""
    import jax

    def bump(kind):
        def cb():
            counts[kind] += 1

        return cb

    @jax.custom_jvp
    def tick(y):
        jax.debug.callback(bump("rhs"))
        return y

    @tick.defjvp
    def _(primals, tangents):
        jax.debug.callback(bump("jac"))
        return primals[0], tangents[0]

    def counted(t, y, args):
        return f(t, jax.tree.map(tick, y), args)

    return counted


def _zero(t, y, args):
    import jax

    return jax.tree.map(lambda x: 0 * x, y)


def _jax_solve_fn(js: JaxSolver, case: Case, counts: dict | None = None):
    """jit(solve(y0, t1, ts, args, rtol, atol) -> (saved outputs, stats, result))."""
    import diffrax
    import jax

    from pendax import solvers as ps

    solver = js.make()
    f = case.f if counts is None else _count_calls(case.f, counts)

    def solve(y0, t1, ts, args, rtol, atol):
        term = diffrax.ODETerm(f)
        if js.imex:
            term = diffrax.MultiTerm(diffrax.ODETerm(_zero), term)
        sol = diffrax.diffeqsolve(
            term, solver, 0.0, t1, case.dt0, y0, args=args,
            saveat=diffrax.SaveAt(ts=ts, fn=case.observe, solver_state=True),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, **dict(js.pid)),
            max_steps=case.max_steps, throw=False,
        )  # fmt: skip
        st = sol.stats
        stats = dict(steps=st["num_steps"], rejected=st["num_rejected_steps"])
        if isinstance(solver, ps.AbstractRosenbrock):
            w = ps.rosenbrock_stats(solver, sol)
            stats.update(rhs=w["rhs_evaluations"], jac=w["jacobian_evaluations"])
        return sol.ys, stats, sol.result

    return jax.jit(solve)


def _result_message(result) -> str:
    import diffrax

    return str(diffrax.RESULTS[result]).strip() or "unsuccessful"


def _run_jax(js: JaxSolver, case: Case, rtols, fns: dict, ref, quick: bool) -> list[dict]:
    """The points of one JAX solver on one case, loosest tolerance first."""
    import diffrax
    import jax
    import jax.numpy as jnp

    fn = _compiled(fns, js, case)
    ts = jnp.asarray(case.ts)

    def run(pt, rtol, atol):
        a = (case.y0, case.t1, ts, case.args, rtol, atol)
        cold = id(fn) not in fns["warm"]
        t0 = time.perf_counter()
        ys, stats, result = jax.block_until_ready(fn(*a))
        first = time.perf_counter() - t0
        fns["warm"].add(id(fn))
        ok = bool(result == diffrax.RESULTS.successful)
        walls = [] if cold else [first]
        while ok and len(walls) < (2 if quick else 5) and sum(walls) <= 2.0:
            t0 = time.perf_counter()
            ys, stats, result = jax.block_until_ready(fn(*a))
            walls.append(time.perf_counter() - t0)
        pt.update(repeats=len(walls), **{k: int(v) for k, v in stats.items()})
        if walls:
            pt["time_s"] = median(walls)
        else:  # failed on the compiling call: no run time, only the time to fail
            pt["time_to_fail_s"] = first
        if cold and walls:
            pt["compile_s"] = max(first - median(walls), 0.0)
        return (np.asarray(ys), None) if ok else (None, _result_message(result))

    points = _tolerance_walk(case, rtols, ref, quick, run)
    if js.group == "diffrax":
        _count_diffrax(js, case, points, fns)
    for pt in points:
        if pt.get("rhs") is not None and pt.get("jac") is not None:
            pt["evals"] = pt["rhs"] + pt["jac"]
    return points


def _compiled(fns: dict, js: JaxSolver, case: Case, counts: dict | None = None):
    """The jitted solve of (solver, family[, counted]), made once."""
    key = (js.label, case.family, counts is not None)
    if key not in fns:
        fns[key] = _jax_solve_fn(js, case, counts)
    return fns[key]


def _count_diffrax(js: JaxSolver, case: Case, points: list[dict], fns: dict) -> None:
    """RHS and Jacobian-pass counts of diffrax runs by an instrumented solve (bench_solvers
    docstring); runs over COUNT_CAP callbacks are estimated from the nearest counted one."""
    import jax
    import jax.numpy as jnp

    ok = sorted((p for p in points if p.get("success")), key=lambda p: p["steps"])
    counted = [p for p in ok if p["steps"] * 20 <= COUNT_CAP]
    if not counted and ok and ok[0]["steps"] * 20 <= 5 * COUNT_CAP:
        counted = ok[:1]  # at least one, for the estimates
    if not counted:
        return
    counts = fns["counts"]
    fn = _compiled(fns, js, case, counts)
    for p in counted:
        counts.update(rhs=0, jac=0)
        jax.block_until_ready(fn(case.y0, case.t1, jnp.asarray(case.ts), case.args,
                                 p["rtol"], p["atol"]))  # fmt: skip
        jax.effects_barrier()
        p.update(rhs=counts["rhs"], jac=counts["jac"])
    for p in points:
        if p.get("success") and "rhs" not in p:
            near = min(counted, key=lambda q: abs(math.log(q["rtol"] / p["rtol"])))
            p.update(
                rhs=round(near["rhs"] / near["steps"] * p["steps"]),
                jac=round(near["jac"] / near["steps"] * p["steps"]),
                evals_estimated=True,
            )


def _cap(quick: bool) -> float:
    return 10.0 if quick else 30.0


def _stop_reason(pt: dict, fails: int, quick: bool) -> str | None:
    """Why the tighter tolerances are not run after point `pt` (None: run them): two failures
    in a row (a failure at a loose tolerance alone is not enough: at rtol 1e-3 the pendulum's
    A = 0 grazing stalls solvers that pass it at tighter ones), or a success over the cap."""
    if fails >= 2:
        return f"not run: failed at the two looser tolerances ({pt.get('message')})"
    took = pt.get("time_s") or 0.0
    if pt.get("success") and took > _cap(quick):
        return f"not run: rtol {pt['rtol']:.0e} took {took:.1f} s (cap {_cap(quick):g} s)"
    return None


def _tolerance_walk(case: Case, rtols, ref, quick: bool, run: Callable) -> list[dict]:
    """The points of one solver on one case, loosest tolerance first. `run(pt, rtol, atol)`
    times the solve into `pt` and returns `(out, None)`, or `(None, why)` if it failed; the
    error against `ref` and the metrics follow here, and `_stop_reason` ends the walk."""
    points, fails, stop = [], 0, None
    for rtol in rtols:
        atol = case.atol(rtol)
        pt = dict(rtol=rtol, atol=atol)
        points.append(pt)
        if stop:
            pt.update(success=False, skipped=True, message=stop)
            continue
        out, why = run(pt, rtol, atol)
        err = case.error(out, ref, rtol) if out is not None else float("inf")
        if out is not None and math.isfinite(err):
            pt.update(success=True, error=err, **case.metrics(out, ref))
            fails = 0
        else:
            pt.update(success=False, message=why if out is None else "non-finite")
            fails += 1
        stop = _stop_reason(pt, fails, quick)
    return points


def _run_numpy(label: str, case: Case, rtols, ref, quick: bool) -> list[dict]:
    def run(pt, rtol, atol):
        walls = []
        for _ in range(1 if quick else 3):
            r = case.run_numpy(label, rtol, atol, _cap(quick))
            walls.append(r["wall"])
            if not r["success"] or r["wall"] > 2.0:
                break
        pt.update(time_s=median(walls), repeats=len(walls), steps=r["steps"], rhs=r["nfev"],
                  jac=r["njev"], evals=(r["nfev"] or 0) + (r["njev"] or 0))  # fmt: skip
        return (r["out"], None) if r["success"] else (None, r["message"])

    return _tolerance_walk(case, rtols, ref, quick, run)


# ------------------------------------------------------------------------------ references
def _reference(case: Case, fns: dict, rodas: JaxSolver) -> tuple[np.ndarray, dict]:
    """pendax Rodas5P at REF_RTOL, and its disagreement with Rodas5P at 10·REF_RTOL and with
    SciPy Radau on the NumPy side (both in the case's error measure at rtol 1e-10)."""
    import diffrax
    import jax
    import jax.numpy as jnp

    fn = _compiled(fns, rodas, case)

    def solve(rtol):
        ys, stats, res = jax.block_until_ready(fn(case.y0, case.t1, jnp.asarray(case.ts),
                                                  case.args, rtol, case.ref_atol * rtol / REF_RTOL))  # fmt: skip
        if res != diffrax.RESULTS.successful:
            raise RuntimeError(f"{case.name}: reference Rodas5P at rtol {rtol:g} failed: "
                               f"{_result_message(res)}")  # fmt: skip
        return np.asarray(ys), int(stats["steps"])

    info = {}
    t0 = time.perf_counter()
    ref, steps = solve(REF_RTOL)
    if id(fn) not in fns["warm"]:  # that call compiled: the same call again gives the run time
        fns["warm"].add(id(fn))
        t1 = time.perf_counter()
        ref, steps = solve(REF_RTOL)
        info["rodas5p_compile_s"] = (t1 - t0) - (time.perf_counter() - t1)
    info.update(rtol=REF_RTOL, atol=case.ref_atol, steps=steps,
                dev_rodas5p_1e12=case.error(solve(10 * REF_RTOL)[0], ref, 1e-10),
                wall_s=time.perf_counter() - t0)  # fmt: skip
    if case.cross_rtol is not None:
        cr = case.cross_rtol
        r = case.run_numpy("SciPy Radau", cr, case.ref_atol * cr / REF_RTOL, 60.0)
        n = len(r["out"])
        info.update(radau_rtol=cr, radau_success=r["success"], radau_outputs=n,
                    radau_outputs_of=len(case.ts), radau_wall_s=r["wall"],
                    dev_radau=case.error(r["out"], ref[:n], 1e-10) if n else None)  # fmt: skip
    return ref, info


# ------------------------------------------------------------------------------ checks
def _kencarp_verychord_check() -> str:
    """KenCarp5 with diffrax's default VeryChord on y' = −y, 10 constant steps over [0, 1]."""
    import diffrax
    import jax.numpy as jnp
    import optimistix as optx

    term = diffrax.MultiTerm(diffrax.ODETerm(_zero), diffrax.ODETerm(lambda t, y, a: -y))
    rf = diffrax.VeryChord(rtol=1e-10, atol=1e-12, norm=optx.rms_norm)
    sol = diffrax.diffeqsolve(term, diffrax.KenCarp5(root_finder=rf), 0.0, 1.0, 0.1,
                              jnp.array([1.0]), stepsize_controller=diffrax.ConstantStepSize(),
                              throw=False)  # fmt: skip
    return (f"KenCarp5 + VeryChord on y' = -y, 10 steps of 0.1: {_result_message(sol.result)} "
            f"after {int(sol.stats['num_steps'])} steps")  # fmt: skip
