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

**Layout.** This module runs the benchmark (`run`) and writes its records; the problems are in
`_solver_cases.py`, the solvers and their runs (JAX, SciPy, CVODE; evaluation counts; the
reference) in `_solver_runs.py`, the equal-error comparison in `_workprecision.py` and the
figures in `_solver_plots.py`.
"""

from __future__ import annotations

import math
import re
import time
from pathlib import Path

from ._harness import RESULTS, record
from ._solver_cases import _cases
from ._solver_plots import _slug, plot_case
from ._solver_runs import (
    NUMPY_SOLVERS,
    NUMPY_SOLVERS_QUICK,
    REF_RTOL,
    Case,
    _cvode_available,
    _jax_solvers,
    _kencarp_verychord_check,
    _reference,
    _run_jax,
    _run_numpy,
)
from ._workprecision import compare

NAME = "solvers"
RTOLS = tuple(10.0**-k for k in range(3, 11))
RTOLS_QUICK = (1e-4, 1e-7)
GOAL = 10.0
RESOLVED = 10.0  # errors below RESOLVED × the reference disagreement are not compared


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
