"""Sweep throughput (samples/s) of `pendax.sweep` for chunk sizes 64 … 1024 and 1–2 devices,
against a SciPy BDF loop over the same uncertain problem (the coupled 40-state solve of
`baselines.scipy_baselines.solve_uncertain`, one sample after another).

pendax solves the nominal system once and integrates each sample's 20-state tracking error
(`pendax/_sweeps.py`) through the one 64-lane program (`pendax._distributed.LANES`; a chunk
is a run of such groups); the per-sample work is what is timed (compile excluded by a first
call).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from ._harness import record

NAME = "sweep"


def _pendax_rate(px, case, model, chunk, samples, t1, **extra):
    import jax

    from pendax._distributed import sweep_plan

    kw = dict(t1=t1, chunk_size=chunk, **extra)
    # compile on every device the timed run uses (a sweep of `chunk` samples fills only one)
    lanes, devices, _ = sweep_plan(samples, chunk, jax.local_device_count())
    warm = lanes * devices
    px.sweep(case.p, case.controller, case.smc, case.theta0, model, warm, seed=1, **kw)
    t0 = time.perf_counter()
    r = px.sweep(case.p, case.controller, case.smc, case.theta0, model, samples, seed=2, **kw)
    wall = time.perf_counter() - t0
    s = r.summary()
    return samples / wall, wall, s


def _child(chunk: int, samples: int, t1: float) -> None:
    import pendax as px

    case = px.paper_case("i")
    rate, wall, s = _pendax_rate(px, case, px.paper_uncertainty(), chunk, samples, t1)
    print("RESULT " + json.dumps({"rate": rate, "wall": wall, "devices": s["devices"]}))


def run(quick: bool) -> list[dict]:
    import pendax as px

    from .baselines import numpy_model as nm
    from .baselines import scipy_baselines as sb

    t1 = 2.0 if quick else 25.0
    chunks = [64] if quick else [64, 256, 1024]
    case = px.paper_case("i")
    model = px.paper_uncertainty()
    recs = []
    rates = {}
    for c in chunks:
        samples = c
        rate, wall, s = _pendax_rate(px, case, model, c, samples, t1)
        rates[c] = rate
        ok = s["succeeded"] == s["samples"] and s["within_bounds_fraction"] == 1.0
        recs.append(record(NAME, f"pendax sweep, chunk {c} (1 device)", rate, "samples/s", quick=quick,
                           details=f"{samples} samples in {wall:.1f} s, all within Eq. (45): {ok}",
                           samples=samples, wall_s=wall, all_ok=ok))  # fmt: skip
    # what the envelopes over time cost: the same sweep with a grid of 2 points (t = 0, t1)
    c0 = chunks[0]
    rate2, wall2, _ = _pendax_rate(px, case, model, c0, c0, t1, envelope_points=2)
    recs.append(record(NAME, f"pendax sweep, chunk {c0}, envelope grid of 2 points (not 201)", rate2,
                       "samples/s", baseline=f"chunk {c0}, 201 points (the default)",
                       baseline_value=rates[c0], ratio=rate2 / rates[c0], quick=quick,
                       details="the cost of recording the envelopes over time: ratio - 1"))  # fmt: skip
    # two forced host devices, same per-device chunk, in a child process
    c2 = chunks[-1] if quick else 64
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    cmd = [sys.executable, "-m", "benchmarks.bench_sweep", str(c2), str(2 * max(c2, 8)), str(t1)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    if line:
        d = json.loads(line[-1][7:])
        recs.append(record(NAME, f"pendax sweep, chunk {c2} per device, 2 forced host devices", d["rate"],
                           "samples/s", baseline=f"1 device, chunk {c2}", baseline_value=rates.get(c2),
                           ratio=d["rate"] / rates[c2] if rates.get(c2) else None, quick=quick,
                           details="2 virtual CPU devices on the same 2 cores"))  # fmt: skip
    # SciPy BDF loop on the coupled NumPy RHS, a few samples
    rng = np.random.default_rng(0)
    n_sc = 1 if quick else 2
    walls, oks = [], []
    for _ in range(n_sc):
        dens = 7850 + rng.uniform(-150, 150, 10)
        t0 = time.perf_counter()
        r = sb.solve_uncertain("BDF", "i", t_end=t1, densities=dens, max_wall=900)
        walls.append(time.perf_counter() - t0)
        oks.append(bool(r["success"]) and r["e_a_max"] <= 1e-5 and r["edot_a_max"] <= 2e-4)
    del nm
    sc_rate = n_sc / sum(walls)
    recs.append(record(NAME, "SciPy BDF loop (coupled 40-state solve per sample)", sc_rate, "samples/s",
                       quick=quick, details=f"{n_sc} samples, {np.mean(walls):.1f} s each, bounds held: {all(oks)}"))  # fmt: skip
    big = max(c for c in chunks if c <= 1024)
    best = max(rates[c] for c in chunks if c >= min(256, big))
    recs.append(record(NAME, f"sweep throughput, chunk ≥ {min(256, big)}", best, "samples/s",
                       baseline="SciPy BDF loop", baseline_value=sc_rate, ratio=best / sc_rate,
                       goal="≥ 50× SciPy loop", goal_met=best / sc_rate >= 50, quick=quick, headline=True))  # fmt: skip
    est = 10_000 / best
    recs.append(record(NAME, "10,000-sample sweep of case (i), estimated from that rate", est / 60, "min",
                       goal="< 15 min", goal_met=est < 900, quick=quick,
                       details="extrapolated: 10,000 / best samples/s (not run)"))  # fmt: skip
    return recs


if __name__ == "__main__":
    _child(int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]))
