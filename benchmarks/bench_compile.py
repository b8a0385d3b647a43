"""Compilation: what a first and a second run pay before they solve (issues 22 and 25).

- `pendax reproduce --case i` (no figures, no GIF) twice, each in a fresh process, against one
  fresh compilation-cache folder: the first run compiles, the second loads the compiled solve
  from the cache (it still traces and lowers it). The figure is the `compile_time_s` each
  run's `summary.json` reports (first call − timed second call); the ratio first / second.
- In one process, `simulate` on a 4-body pendulum of one's own: the first call (compile
  included), the same call again, and calls with a new t1 (same padded grid length), new
  tolerances, a new step cap and first step. Baseline: the repeated call; ratio = baseline /
  new-settings call (≈ 1 when nothing recompiles).
- One Rodas5P step of case (i)'s closed loop (n = 10) and its reverse-mode derivative, each a
  fresh `jit` lowered and compiled, with the stages in one `lax.scan` (as pendax runs them)
  against the stages written out (`benchmarks._unrolled_stages`); and `simulate` of case (i)
  over 25 s with each, timed interleaved after compilation (ratio = unrolled / scanned).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ._harness import interleaved_medians, median, record

NAME = "compile"
GOAL_SECOND = 1.5  # s, issue 22: a second `pendax reproduce` compiles in at most this


def _reproduce(cache: str, out: Path, t1: float) -> dict:
    env = {**os.environ, "PENDAX_CACHE_DIR": cache}
    env.pop("PENDAX_NO_CACHE", None)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd = [sys.executable, "-m", "pendax._cli", "reproduce", "--no-figures", "--no-gif",
           "--quiet", "--t1", str(t1), "--out", str(out)]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    s = json.loads((out / "case_i" / "summary.json").read_text())
    return dict(compile_s=float(s["compile_time_s"]), wall_s=wall,
                programs=s["meta"]["program_cache"])  # fmt: skip


def _own_pendulum():
    import pendax as px

    bodies = [
        px.polygon_body(
            [[0, -0.025], [0.6, -0.025], [0.6, 0.025], [0, 0.025]], [0, 0], [0.6, 0], 0.02, 7850
        ),
        px.polygon_body([[0, 0], [0.5, -0.1], [0.4, 0.2]], [0, 0], [0.5, -0.1], 0.01, 7850),
        px.l_body(upper_hinge="b", mirror=True, density=2700.0),
        px.polygon_body(
            [[0, -0.05], [0.4, -0.12], [0.45, 0.1], [0.1, 0.08]], [0, 0], [0.42, 0], 0.01, 2700
        ),
    ]
    p = px.Pendulum.from_bodies(bodies)
    V = px.QuadraticLyapunov(3 * np.pi / 4, a1=2.0, a2=1.0, a12=0.8, n=p.n)
    return p, px.LyapunovController(V), px.static_equilibrium(p)


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _compile_s(fn, *args) -> float:
    import jax

    t0 = time.perf_counter()
    jax.jit(fn).lower(*args).compile()
    return time.perf_counter() - t0


def _stage_rows(px, quick: bool) -> list[dict]:
    import diffrax
    import jax
    import jax.numpy as jnp

    from ._unrolled_stages import UnrolledRodas5P

    case = px.paper_case("i")
    term = diffrax.ODETerm(px.NominalLoop(case.p, case.controller))
    y = (case.theta0, jnp.zeros_like(case.theta0))
    recs = []
    for what, grad in (("one step", False), ("the reverse-mode derivative of one step", True)):
        ts = {}
        # two rounds, a fresh function each time: in the second, pendax's inner jitted
        # functions are already traced for both alike (in the first, for whichever ran first)
        for _ in range(2):
            for name, solver in (("scan", px.Rodas5P()), ("unrolled", UnrolledRodas5P())):

                def f(y, solver=solver):
                    y1 = solver.step(term, 0.0, 1e-3, y, None, None, False)[0]
                    return jnp.sum(y1[0])

                ts[name] = _compile_s(jax.grad(f) if grad else f, y)
        recs.append(record(NAME, f"Rodas5P, case (i) closed loop (n = 10), {what}: compile, stages in a scan", ts["scan"], "s",
                           baseline="stages unrolled", baseline_value=ts["unrolled"],
                           ratio=ts["unrolled"] / ts["scan"], quick=quick,
                           details="fresh jit, lower + compile; the second of two alternating rounds"))  # fmt: skip
    t1 = 2.0 if quick else 25.0
    runs = {
        "scan": lambda: px.simulate(case.p, case.controller, case.theta0, t1=t1),
        "unrolled": lambda: px.simulate(case.p, case.controller, case.theta0, t1=t1,
                                        solver=UnrolledRodas5P()),
    }  # fmt: skip
    reps = 3 if quick else 9
    scan, unrolled = interleaved_medians([runs["scan"], runs["unrolled"]], reps)
    recs.append(record(NAME, f"simulate, case (i), t1 = {t1:g} s, stages in a scan: run time", scan, "s",
                       baseline="stages unrolled", baseline_value=unrolled, ratio=unrolled / scan,
                       goal="≥ 0.9 (no slower)", goal_met=unrolled / scan >= 0.9, quick=quick,
                       details=f"medians of {reps} interleaved calls after compilation"))  # fmt: skip
    return recs


def run(quick: bool) -> list[dict]:
    import pendax as px

    recs = _stage_rows(px, quick)
    t1 = 2.0 if quick else 25.0
    with tempfile.TemporaryDirectory(prefix="pendax-bench-cache-") as tmp:
        cache = str(Path(tmp) / "xla")
        first = _reproduce(cache, Path(tmp) / "r1", t1)
        seconds = [_reproduce(cache, Path(tmp) / f"r{k}", t1) for k in range(2, 5)]
    second = sorted(seconds, key=lambda r: r["compile_s"])[1]  # the median of three
    what = f"`pendax reproduce --case i` (t1 = {t1:g} s, no figures)"
    recs.append(
        record(
            NAME,
            f"{what}: compile, first run (fresh cache)",
            first["compile_s"],
            "s",
            quick=quick,
            details=f"process wall {first['wall_s']:.1f} s",
        )  # fmt: skip
    )
    ok = second["compile_s"] <= GOAL_SECOND
    recs.append(
        record(
            NAME,
            f"{what}: compile, second run (cache filled by the first)",
            second["compile_s"],
            "s",
            baseline="first run",
            baseline_value=first["compile_s"],
            ratio=first["compile_s"] / second["compile_s"],
            goal=f"≤ {GOAL_SECOND} s",
            goal_met=ok,
            headline=True,
            quick=quick,
            details=f"median of 3 fresh processes; process wall {second['wall_s']:.1f} s; the "
            f"solve came from the program cache ({second['programs']['loaded']} loaded, "
            f"{second['programs']['exported']} exported): no tracing, what remains is loading "
            "XLA's executable and lowering the call of the exported solve",
        )  # fmt: skip
    )

    p, ctrl, theta0 = _own_pendulum()
    sim = lambda **kw: px.simulate(p, ctrl, theta0, **kw)
    base_t1 = 2.0 if quick else 5.0
    t_first = _timed(lambda: sim(t1=base_t1))
    reps = 2 if quick else 5
    same = median([_timed(lambda: sim(t1=base_t1)) for _ in range(reps)])
    recs.append(
        record(
            NAME,
            f"simulate, 4-body polygon pendulum, t1 = {base_t1:g} s: first call",
            t_first,
            "s",
            quick=quick,
            details="compile included",
        )  # fmt: skip
    )
    recs.append(
        record(
            NAME,
            "simulate, the same call again",
            same,
            "s",
            quick=quick,
            details=f"median of {reps}",
        )  # fmt: skip
    )
    news = {
        "new t1 (same padded grid)": dict(t1=base_t1 * 1.2),
        "new rtol / atol": dict(t1=base_t1, rtol=1e-8, atol=1e-10),
        "new dtmax / dt0": dict(t1=base_t1, dtmax=0.05, dt0=1e-5),
    }
    for label, kw in news.items():
        t = median([_timed(lambda kw=kw: sim(**kw)) for _ in range(reps)])
        recs.append(
            record(
                NAME,
                f"simulate with a {label}",
                t,
                "s",
                baseline="the same call again",
                baseline_value=same,
                ratio=same / t,
                goal="no recompile: ≤ 0.1 s more than the same call",
                goal_met=t <= same + 0.1,
                quick=quick,
                details=f"median of {reps}; {kw}",
            )  # fmt: skip
        )
    return recs
