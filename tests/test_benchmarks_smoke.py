"""Smoke test of the benchmark harness: `python -m benchmarks --quick --only kernel` in a
subprocess writes valid JSON records with the required keys (and leaves README.md alone)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `pytest` (not `python -m pytest`) does not add the root
    sys.path.insert(0, str(ROOT))

pytestmark = [
    pytest.mark.skipif(
        importlib.util.find_spec("scipy") is None,
        reason="scipy is not installed: the benchmark baselines need it (pip install '.[bench]')",
    ),
    pytest.mark.slow,
]


def test_quick_kernel_writes_json(tmp_path):
    from benchmarks._harness import REQUIRED_KEYS

    out = tmp_path / "kernel.json"
    readme = ROOT / "benchmarks" / "README.md"
    before = readme.read_text() if readme.exists() else None
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--quick", "--only", "kernel", "--results", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    recs = json.loads(out.read_text())
    assert isinstance(recs, list) and recs
    for r in recs:
        missing = [k for k in REQUIRED_KEYS if k not in r]
        assert not missing, (r.get("figure"), missing)
        assert r["quick"] is True and r["benchmark"] == "kernel"
        assert {"cpu", "cores", "memory_gib"} <= set(r["machine"])
        assert {"python", "jax", "diffrax", "equinox", "numpy", "scipy"} <= set(r["versions"])
    figs = {r["figure"] for r in recs}
    assert any(f.startswith("closed-loop RHS vmapped, batch 1024") for f in figs), figs
    assert any(f.startswith("compile time: RHS Jacobian") for f in figs), figs
    # quick mode never rewrites the committed README tables
    assert (readme.read_text() if readme.exists() else None) == before


def test_readme_table_regeneration(tmp_path):
    from benchmarks import _harness as H

    rec = H.record(
        "nominal",
        "nominal speed-up vs SciPy BDF",
        0.2,
        "s",
        baseline="SciPy BDF",
        baseline_value=8.0,
        ratio=40.0,
        goal="≥ 20×",
        goal_met=True,
        headline=True,
    )
    md = tmp_path / "README.md"
    md.write_text(f"intro\n{H.BEGIN}\nold\n{H.END}\noutro\n")
    assert H.regenerate_readme({"nominal": [rec]}, path=md)
    txt = md.read_text()
    assert "old" not in txt and txt.startswith("intro") and txt.rstrip().endswith("outro")
    assert "40.0×" in txt and "**met**" in txt


def test_solvers_stiff_problems_rhs_and_jacobians():
    """The stiff set's JAX and NumPy right-hand sides agree, and the hand-written NumPy
    Jacobians match central differences and `jax.jacfwd`."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import pendax  # noqa: F401  (float64)
    from benchmarks import stiff_problems as sp

    rng = np.random.default_rng(0)
    for P in sp.stiff_set(bruss_n=8, mus=(1e1, 1e6)):
        y = P.y0 * (1 + 0.1 * rng.standard_normal(P.y0.shape)) + 1e-3 * rng.random(P.y0.shape)
        f_np = P.numpy_rhs(0.0, y)
        f_jax = np.asarray(P.jax_rhs(0.0, jnp.asarray(y), jnp.asarray(P.p)))
        # measured: these two agree bitwise; the bounds leave round-off room
        np.testing.assert_allclose(f_jax, f_np, rtol=1e-13, atol=1e-300, err_msg=P.name)
        J = P.numpy_jac(0.0, y)
        J_ad = np.asarray(jax.jacfwd(lambda z, P=P: P.jax_rhs(0.0, z, P.p))(jnp.asarray(y)))
        scale = np.abs(J).max()
        np.testing.assert_allclose(J, J_ad, rtol=1e-12, atol=1e-12 * scale, err_msg=P.name)
        h = 1e-6 * np.maximum(np.abs(y), 1e-3)
        J_fd = np.stack(
            [(P.numpy_rhs(0.0, y + hi * e) - P.numpy_rhs(0.0, y - hi * e)) / (2 * hi)
             for hi, e in zip(h, np.eye(len(y)), strict=True)], axis=1,
        )  # fmt: skip
        # measured: at most 0.25 % of this tolerance (8e-8 relative), the difference quotient's
        # round-off (eps |f| / h): tightened 10x, leaving a factor of 40 for it
        np.testing.assert_allclose(J, J_fd, rtol=1e-6, atol=1e-7 * scale, err_msg=P.name)
    assert P.error(P.y0[None], P.y0[None], 1e-6) == 0.0


def test_solvers_work_precision_tiny(tmp_path):
    """The work-precision machinery on HIRES at two tolerances: every solver gives a point,
    errors fall with rtol, pendax's counts are exact, diffrax's are counted, and the records
    compare at equal error; plus the equal-error interpolation on a made-up curve."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    from helpers import counting_lu, counting_vector_field

    import pendax  # noqa: F401  (float64)
    from benchmarks import _harness as H
    from benchmarks import _solver_cases as sc
    from benchmarks import _solver_runs as sr
    from benchmarks import _workprecision as wp
    from benchmarks import bench_solvers as bs
    from benchmarks import stiff_problems as sp
    from pendax.solvers import Rodas5P

    front = wp._frontier([dict(success=True, error=e, time_s=t) for e, t in
                          [(1e-2, 1.0), (1e-4, 4.0), (1e-3, 5.0)]])  # fmt: skip
    assert front == [(1e-4, 4.0), (1e-2, 1.0)]
    assert abs(wp._time_at(front, 1e-3) - 2.0) < 1e-12 and wp._time_at(front, 1e-5) is None
    assert wp._time_at(front, 1.0) == 1.0

    recs = bs.run(True, cases=[sc._stiff_case(sp.hires())], rtols=(1e-4, 1e-7), out_dir=tmp_path)
    for r in recs:
        assert not [k for k in H.REQUIRED_KEYS if k not in r], r["figure"]
    kv = next(r for r in recs if r["figure"] == "HIRES: best pendax vs Kvaerno5 at equal error")
    curves = kv["curves"]
    assert {"Rodas5P", "ROS34PW2", "Kvaerno5", "SciPy Radau", "SciPy BDF"} <= set(curves)
    for label, pts in curves.items():
        assert len(pts) == 2 and all(p["success"] for p in pts), (label, pts)
        assert pts[1]["error"] < pts[0]["error"], label
        assert all(p["evals"] > 0 for p in pts), label
    # pendax's counts (rosenbrock_stats) against a host count of the same solve, HIRES's
    # right-hand side instrumented (tests/helpers.py): per step 7 plain stage evaluations, one
    # ∂f/∂t and one Jacobian pass (their shared primal is stage 1), one LU
    case = sc._stiff_case(sp.hires())
    f, counts = counting_vector_field(case.f)
    solver = Rodas5P(linear_solver=counting_lu(counts))
    solve = sr._jax_solve_fn(
        sr.JaxSolver("Rodas5P", "pendax", lambda: solver), dataclasses.replace(case, f=f)
    )
    for pt in curves["Rodas5P"]:
        counts.update(dict.fromkeys(counts, 0))
        _, stats, _ = solve(
            case.y0, case.t1, jnp.asarray(case.ts), case.args, pt["rtol"], pt["atol"]
        )
        jax.effects_barrier()
        assert int(stats["steps"]) == pt["steps"] == counts["lu"] == counts["dy"], (counts, pt)
        assert pt["rhs"] == counts["f"] + counts["dt"] and pt["jac"] == counts["dy"], (counts, pt)
        assert counts["dt"] == counts["dy"] and counts["f"] == 7 * counts["dy"], counts
    assert kv["ratio"] is not None and kv["comparisons"]
    assert (tmp_path / "solvers_hires.png").stat().st_size > 10_000


def test_cvode_baseline_nominal_across_t_star():
    """scikit-sundae's CVODE at max order 2 on case (i) for 1 s (through A = 0 at t* ≈ 0.65 s):
    finishes, its counters are consistent, V = V0 e^{-t}. Measured (scikit-sundae 1.2.0): 2,821
    steps, 66 Jacobians, 195 LU, V within 2.5e-6."""
    pytest.importorskip("sksundae")
    from benchmarks.baselines import cvode_baseline as cb

    r = cb.solve_nominal("i", t_end=1.0, max_order=2)
    assert r["success"], r["message"]
    assert r["t"][-1] == pytest.approx(1.0) and r["t_reached"] == pytest.approx(1.0)
    assert 2000 < r["n_steps"] < 4000 and r["nfev"] >= r["n_steps"], r["n_steps"]
    assert 1 <= r["njev"] <= r["nlu"] <= r["n_steps"], (r["njev"], r["nlu"])
    assert r["nfev_total"] >= r["nfev"] and r["last_order"] == 2
    assert r["n_err_test_fails"] >= 0 and r["last_step"] > 0
    assert r["V_dev_rel"] < 1e-5, r["V_dev_rel"]


def test_cvode_default_order_succeeds_with_the_wrong_v():
    """docs/paper-notes.md, 'Solver experience': CVODE at its default max order 5 reports
    success on case (i) over 25 s while V(t) leaves V0 e^{-t} (measured: V / (V0 e^{-t}) - 1 =
    3.45 from t = 20 s, 1.2e-4 at 15 s)."""
    pytest.importorskip("sksundae")
    from benchmarks.baselines import cvode_baseline as cb

    r = cb.solve_nominal("i", t_end=25.0, max_order=5)
    assert r["success"] and r["t_reached"] == pytest.approx(25.0), r["message"]
    assert 1.0 < r["V_dev_rel"] < 10.0, r["V_dev_rel"]
    assert abs(r["V_rel_at"][5.0]) < 5e-4, r["V_rel_at"]
