"""Work-precision benchmark of the stiff solvers (issue #14, item 3).

Error against a tight reference versus wall time and versus RHS + Jacobian evaluations, for
rtol 1e-3 … 1e-10 (quick: 1e-4, 1e-7), of pendax's `Rodas5P`, `Rodas4` and the W-method
`ROS34PW2` against diffrax `Kvaerno5`, `KenCarp4`, `KenCarp5`, SciPy `Radau`, `BDF`, `LSODA` and
SUNDIALS CVODE (BDF, Newton, dense), on

- the paper's **nominal** closed loop, case (i), 25 s (20 states; `pendax.NominalLoop`), and the
  **coupled** nominal + actual system of Sect. 4.2 (40 states, β/ε = 1e9; `pendax.CoupledLoop`),
  both with the A = 0 guard δ = 1e-12 of bench_nominal; the SciPy/CVODE side runs the
  independent NumPy model of `baselines/` (finite-difference Jacobians, as there);
- the stiff set of `stiff_problems.py`: HIRES, E5, Van der Pol μ = 1e1 … 1e6 and the 1-D
  Brusselator (N = 64: 128 states, dense LU), with analytic NumPy Jacobians for SciPy/CVODE.

**Errors.** Stiff set: the IVP Test Set's mixed error (`StiffProblem.error`) at t1 (E5: at
t = 10^k, scaled by each component's peak). Pendulum: after the A = 0 grazing at t* ≈ 0.64 s the states are not unique across
solvers, V(t) is (docs/paper-notes.md, 'Non-uniqueness'), so the error is
max |V/V_ref − 1| on the 0.1 s grid where V_ref ≥ 1e-6 V0 (t ≲ 14 s: below that, atol, not rtol,
sets V's relative accuracy); coupled: the same for V and for V_a (V of the actual state, which
carries the stiff sliding-mode tracking error), max|e_a − e_a,ref| is kept in the curve data.
The reference is pendax `Rodas5P` at rtol 1e-13 (atol scaled alike; E5: 1e-30), cross-checked
against Rodas5P at 1e-12 and against SciPy Radau on the NumPy right-hand side (stiff set: rtol
1e-12; pendulum: 1e-11, full mode only, up to where it gets in 60 s); the disagreements are
in the records: errors below them are not resolved.

**Tolerances.** atol = ratio · rtol per problem (HIRES 1e-4, VdP and Brusselator 1, nominal
1e-2 and coupled 1e-3 as in the paper's 1e-7/1e-9 and 1e-7/1e-10), E5 atol = 1.7e-24 fixed.
Every solver gets the same rtol/atol, diffrax a `PIDController(rtol, atol)` and a fixed first
step dt0 per problem (diffrax's automatic choice made Kvaerno5 reject every step on VdP μ = 1e3).

**Solvers.** diffrax `Kvaerno5` three ways: as shipped (VeryChord root finder, I-controller),
with the PI controller pcoeff = icoeff = 0.3 bench_nominal found best, and with optimistix
`Newton` as root finder; "Kvaerno5" in the comparisons is the best of the three at each error.
`KenCarp4`/`KenCarp5` are IMEX methods used fully implicit: `MultiTerm(ODETerm(0), ODETerm(f))`,
with `Newton` (with diffrax's default VeryChord their k-form stage solves report divergence from
the third step on, even for y' = −y: `_kencarp_verychord_check`).

**Work.** Wall time: JAX solvers jitted once per (solver, problem family) with y0, t1, args and
rtol/atol traced (no recompilation per tolerance; compile time kept apart), the median of up to
5 calls (2 in quick mode) with `block_until_ready`; SciPy/CVODE the median of up to 3 calls
(1 above 2 s). Evaluations: pendax from `rosenbrock_stats` (exact for Rodas; for ROS34PW2 the
Jacobians of kept steps); diffrax does not count them, so a second, instrumented compile counts
every RHS call and every Jacobian-type pass (jacfwd / linearize / JVP) with a host callback
(`_count_calls`; at most `COUNT_CAP` callbacks a run, beyond that estimated from the evaluations
per step of the nearest counted tolerance, flagged `evals_estimated`; if every run is over it,
the cheapest is counted up to 5 × `COUNT_CAP`); SciPy/CVODE nfev + njev.

**Caps.** JAX runs are bounded by max_steps; a SciPy/CVODE run by a wall-clock cap (30 s, quick
10 s). After a successful run over the cap, or two failures in a row, the tighter tolerances of
that solver are not run; every failed or skipped run is recorded with its reason.

**Comparisons at equal error.** For each problem and each Kvaerno5 point not dominated by
another Kvaerno5 point (error and time), the best pendax time at that error, from log-log
interpolation along each pendax solver's non-dominated points (for an error above a solver's
largest, the time of that point: conservative), leaving out errors below `RESOLVED` × the
reference disagreement; the headline is the smallest ratio (goal ≥ 10×), the same against the
best of SciPy/CVODE. Figures: results/solvers_<problem>.png (quick:
results/quick/), produced by `python -m benchmarks --only solvers`, not committed.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import stiff_problems as sp
from ._harness import RESULTS, median, record
from .bench_nominal import DELTA

NAME = "solvers"
RTOLS = tuple(10.0**-k for k in range(3, 11))
RTOLS_QUICK = (1e-4, 1e-7)
REF_RTOL = 1e-13
GOAL = 10.0
V_FLOOR = 1e-6  # V_ref/V0 below which the pendulum errors are not taken
RESOLVED = 10.0  # errors below RESOLVED × the reference disagreement are not compared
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


# ------------------------------------------------------------------------------ problems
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
    """RHS and Jacobian-pass counts of diffrax runs by an instrumented solve (module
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


# ------------------------------------------------------------------------------ comparisons
def _frontier(points: list[dict]) -> list[tuple[float, float]]:
    """Non-dominated (error, time) points of successful runs, error ascending."""
    pts = sorted((max(p["error"], 1e-300), p["time_s"]) for p in points if p.get("success"))
    out = []
    for e, t in pts:
        if not out or t < out[-1][1]:
            out.append((e, t))
    return out


def _time_at(front: list[tuple[float, float]], err: float) -> float | None:
    """Time to reach error `err` along a frontier (log-log interpolation); above its largest
    error the time of that point; None below its smallest error."""
    if not front or err < front[0][0]:
        return None
    if err >= front[-1][0]:
        return front[-1][1]
    for (e0, t0), (e1, t1) in zip(front, front[1:], strict=False):
        if e0 <= err <= e1:
            w = math.log(err / e0) / math.log(e1 / e0) if e1 > e0 else 0.0
            return math.exp((1 - w) * math.log(t0) + w * math.log(t1))
    return None


def compare(px_curves: dict, base_curves: dict, min_error: float = 0.0) -> list[dict]:
    """At each non-dominated baseline point: the best pendax time at its error.

    `px_curves`, `base_curves`: {solver label: [points]}; points with an error below
    `min_error` (not resolved by the reference) are left out on both sides. Returns one dict
    per baseline point (baseline solver, rtol, error, time, best pendax solver and time,
    ratio = base/pendax)."""

    def resolved(pts):
        return [p for p in pts if p.get("success") and p["error"] >= min_error]

    fronts = {k: _frontier(resolved(v)) for k, v in px_curves.items()}
    base = [(p["error"], p["time_s"], k, p["rtol"]) for k, v in base_curves.items()
            for p in resolved(v)]  # fmt: skip
    out = []
    for e, t, k, r in base:
        if any(e2 <= e and t2 <= t and (e2, t2) != (e, t) for e2, t2, _, _ in base):
            continue
        best = min(((tt, s) for s, f in fronts.items() if (tt := _time_at(f, e)) is not None),
                   default=None)  # fmt: skip
        out.append(dict(baseline=k, rtol=r, error=e, time_s=t,
                        pendax=None if best is None else best[1],
                        pendax_time_s=None if best is None else best[0],
                        ratio=None if best is None else t / best[0]))  # fmt: skip
    return sorted(out, key=lambda c: -c["error"])


# ------------------------------------------------------------------------------ records
def _failures(curves: dict) -> str:
    parts = []
    for label, pts in curves.items():
        bad = [p for p in pts if not p.get("success")]
        if bad:
            first = bad[0]
            msg = re.sub(r"\s+", " ", str(first.get("message")))[:90]
            parts.append(f"{label} failed at {len(bad)} rtol (from {first['rtol']:.0e}: {msg})")
    return "; ".join(parts)


def _comparison_record(case, quick, what, goal, cmp, curves, base_labels, extra):
    ok = [c for c in cmp if c["ratio"] is not None]
    fig = f"{case.name}: best pendax vs {what} at equal error"
    fails = _failures({k: v for k, v in curves.items() if k in base_labels})
    if not ok:
        why = "no baseline point succeeded" if not cmp else "pendax reached none of its errors"
        return record(NAME, fig, None, "s", baseline=what, quick=quick, goal=goal,
                      comparisons=cmp, details=f"not comparable: {why}. {fails}", **extra)  # fmt: skip
    worst = min(ok, key=lambda c: c["ratio"])
    ratios = [c["ratio"] for c in ok]
    met = None if goal is None else worst["ratio"] >= GOAL
    det = (
        f"worst at error {worst['error']:.1e}: {worst['pendax']} {worst['pendax_time_s']:.3g} s "
        f"vs {worst['baseline']} (rtol {worst['rtol']:.0e}) {worst['time_s']:.3g} s; "
        f"{len(ok)} matched errors {max(c['error'] for c in ok):.0e} … "
        f"{min(c['error'] for c in ok):.0e}, ratios {min(ratios):.3g}–{max(ratios):.3g}×"
    )
    unreached = len(cmp) - len(ok)
    if unreached:
        det += f"; {unreached} baseline point(s) more accurate than any pendax run"
    if goal is not None and not met:
        below = [c for c in ok if c["ratio"] < GOAL]
        det += (f"; below {GOAL:g}× at {len(below)} of {len(ok)} (errors "
                f"{', '.join(f'{c['error']:.0e}' for c in below)})")  # fmt: skip
    if fails:
        det += f". {fails}"
    return record(NAME, fig, worst["pendax_time_s"], "s", baseline=worst["baseline"],
                  baseline_value=worst["time_s"], ratio=worst["ratio"], goal=goal, goal_met=met,
                  quick=quick, comparisons=cmp, details=det, **extra)  # fmt: skip


def _case_records(case: Case, curves: dict, groups: dict, ref_info: dict, quick) -> list[dict]:
    px = {k: v for k, v in curves.items() if groups[k] == "pendax"}
    kv = {k: v for k, v in curves.items() if k.startswith("Kvaerno5")}
    npy = {k: v for k, v in curves.items() if groups[k] == "numpy"}
    floor = RESOLVED * max(ref_info["dev_rodas5p_1e12"], ref_info.get("dev_radau") or 0.0)
    extra = dict(problem=case.name, reference=ref_info, min_error_compared=floor)
    r_kv = _comparison_record(case, quick, "Kvaerno5", f"≥ {GOAL:g}×", compare(px, kv, floor),
                              curves, kv, dict(extra, curves=curves, groups=groups))  # fmt: skip
    r_np = _comparison_record(case, quick, "best SciPy/CVODE", None, compare(px, npy, floor),
                              curves, npy, extra)  # fmt: skip
    ref_det = (f"reference Rodas5P rtol {REF_RTOL:g}: vs rtol {10 * REF_RTOL:g} "
               f"{ref_info['dev_rodas5p_1e12']:.1e}")  # fmt: skip
    if ref_info.get("dev_radau") is not None:
        ref_det += (f", vs SciPy Radau rtol {ref_info['radau_rtol']:g} "
                    f"{ref_info['dev_radau']:.1e} ({ref_info['radau_outputs']} of "
                    f"{ref_info['radau_outputs_of']} outputs)")  # fmt: skip
    r_kv["details"] += f". {ref_det}: errors below {floor:.0e} not compared"
    return [r_kv, r_np]


def _summary_records(recs: list[dict], quick: bool) -> list[dict]:
    kv = [r for r in recs if r["figure"].endswith("vs Kvaerno5 at equal error")]
    met = [r for r in kv if r["goal_met"] is True]
    missed = [r for r in kv if r["goal_met"] is False]
    none = [r for r in kv if r["goal_met"] is None]
    det = "missed: " + (", ".join(f"{r['problem']} ({r['ratio']:.3g}×)" for r in missed) or "none")
    if none:
        det += "; not comparable: " + ", ".join(r["problem"] for r in none)
    out = [
        record(NAME, "problems where the best pendax solver is ≥ 10× Kvaerno5 at equal error",
               len(met), "problems", baseline="problems compared", baseline_value=len(kv),
               goal=f"all {len(kv)}", goal_met=not missed and not none, quick=quick,
               headline=True, details=det),
    ]  # fmt: skip
    ratios = [r["ratio"] for r in recs if "SciPy/CVODE" in r["figure"] and r["ratio"]]
    if ratios:
        gm = math.exp(sum(math.log(x) for x in ratios) / len(ratios))
        out.append(record(
            NAME, "best pendax vs best SciPy/CVODE at equal error, worst case per problem",
            gm, "× (geometric mean)", quick=quick, headline=True,
            details=f"{len(ratios)} problems; worst-case ratios {min(ratios):.3g}–"
                    f"{max(ratios):.3g}×",
        ))  # fmt: skip
    return out


# ------------------------------------------------------------------------------ figures
_STYLE = {"pendax": "-", "diffrax": "--", "numpy": ":"}


def plot_case(case: Case, curves: dict, groups: dict, path: Path) -> Path:
    """Two log-log panels: time and RHS + Jacobian evaluations against the error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    markers = "osD^vP*Xh<>"
    for i, (label, pts) in enumerate(curves.items()):
        ok = [p for p in pts if p.get("success")]
        if not ok:
            continue
        style = dict(ls=_STYLE[groups[label]], marker=markers[i % len(markers)], ms=4, label=label)
        e = [max(p["error"], 1e-16) for p in ok]
        if any(p.get("evals_estimated") for p in ok):
            style["label"] += " (evals partly estimated)"
        axes[0].loglog(e, [p["time_s"] for p in ok], **style)
        ev = [(max(p["error"], 1e-16), p["evals"]) for p in ok if p.get("evals")]
        if ev:
            axes[1].loglog(*zip(*ev, strict=True), **style)
    for ax, ylab in zip(axes, ("wall time [s]", "RHS + Jacobian evaluations"), strict=True):
        ax.set_xlabel(f"error vs reference ({case.error_label})")
        ax.set_ylabel(ylab)
        ax.invert_xaxis()
        ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=7, frameon=False)
    rtols = [p["rtol"] for v in curves.values() for p in v]
    fig.suptitle(f"{case.title}: rtol {max(rtols):.0e} … {min(rtols):.0e}")
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").lower()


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


# ------------------------------------------------------------------------------ run
def run(quick: bool, cases: list[Case] | None = None, rtols=None, out_dir: Path | None = None):
    """Every case × solver × tolerance; records and one figure per case."""
    import pendax  # noqa: F401  (float64)

    rtols = (RTOLS_QUICK if quick else RTOLS) if rtols is None else rtols
    cases = _cases(quick) if cases is None else cases
    out_dir = (RESULTS / "quick" if quick else RESULTS) if out_dir is None else Path(out_dir)
    jax_solvers = _jax_solvers(quick)
    rodas = next(s for s in jax_solvers if s.label == "Rodas5P")
    why_no_cvode = _cvode_available()
    numpy_labels = [s for s in (NUMPY_SOLVERS_QUICK if quick else NUMPY_SOLVERS)
                    if s != "CVODE" or why_no_cvode is None]  # fmt: skip
    fns: dict = {"warm": set(), "counts": {"rhs": 0, "jac": 0}}
    recs: list[dict] = []
    for case in cases:
        t_case = time.perf_counter()
        ref, ref_info = _reference(case, fns, rodas)
        curves, groups = {}, {}
        for js in jax_solvers:
            curves[js.label] = _run_jax(js, case, rtols, fns, ref, quick)
            groups[js.label] = js.group
        for label in numpy_labels:
            curves[label] = _run_numpy(label, case, rtols, ref, quick)
            groups[label] = "numpy"
        fig = plot_case(case, curves, groups, out_dir / f"solvers_{_slug(case.name)}.png")
        recs += _case_records(case, curves, groups, ref_info, quick)
        recs[-2]["figure_png"] = str(fig)
        print(f"   {case.name}: {time.perf_counter() - t_case:.0f} s", flush=True)
    recs += _summary_records(recs, quick)
    notes = [_kencarp_verychord_check()]
    if why_no_cvode is not None:
        notes.append(f"CVODE not run: scikit-sundae (sksundae) not importable ({why_no_cvode}); "
                     "benchmarks/setup_baselines.sh installs it")  # fmt: skip
    recs.append(record(NAME, "solver notes", None, "", quick=quick, details="; ".join(notes)))
    return recs
