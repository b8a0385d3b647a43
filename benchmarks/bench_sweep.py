"""Sweep throughput (samples/s) of `pendax.sweep` for chunk sizes 64 … 1024, 1–2 devices and
one or `host_threads` groups at once, against a SciPy BDF loop over the same uncertain problem
(the coupled 40-state solve of `baselines.scipy_baselines.solve_uncertain`, one sample after
another).

pendax solves the nominal system once and integrates each sample's 20-state tracking error
(`pendax/_sweeps.py`) through the one 64-lane program (`pendax._distributed.LANES`; a chunk
is a run of such groups); the per-sample work is what is timed (compile excluded by a first
call).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ._harness import interleaved_medians, record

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


def _program_rates(px, case, model, reps: int) -> dict:
    """The sweep's 64-lane per-sample program (`_TrackOne`, `Recording`, the nominal drive), the
    same program through diffrax's `SaveAt` (`_saveat_sweep`, the route before it) and the same
    program with the controller evaluated at every stage (`drive=None`, the route before the
    nominal drive), interleaved in this process, best of `reps`; the first call of each (its
    compile) apart; also the flops per lane and step (XLA's cost analysis of one solver step)."""
    import jax
    import jax.numpy as jnp

    from pendax import _sweeps
    from pendax._distributed import LANES, device_map
    from pendax._nominal_drive import tabulate_drive

    from ._saveat_sweep import SaveAtTrackOne

    p, n, t1 = case.p, case.p.n, 25.0
    nominal = px.solve_nominal_dense(p, case.controller, case.theta0, t1, 1e-10, 1e-12)
    _, acts = model.sample(jax.random.PRNGKey(2), p, LANES)
    tol = tuple(jnp.asarray(x, jnp.float64) for x in (t1, 1e-7, 1e-14))
    drive = tabulate_drive(nominal, p, case.controller)
    theta_f = case.controller.V.theta_f * jnp.ones(n)
    shared = (nominal, drive, p, case.controller, case.smc, theta_f, tol)
    batch = (acts, jnp.zeros((LANES, n)), jnp.zeros((LANES, n)))
    dev = tuple(jax.local_devices()[:1])
    exact = (nominal, None, *shared[2:])
    runs = {"recording": (device_map(_sweeps._TrackOne(20_000), dev), shared),
            "saveat": (device_map(SaveAtTrackOne(20_000), dev), shared),
            "exact": (device_map(_sweeps._TrackOne(20_000), dev), exact)}  # fmt: skip
    out, first = {}, {}
    for k, (r, sh) in runs.items():
        t0 = time.perf_counter()
        out[k] = jax.block_until_ready(r(sh, batch))
        first[k] = time.perf_counter() - t0
    best = dict.fromkeys(runs, math.inf)
    for _ in range(reps):
        for k, (r, sh) in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(r(sh, batch))
            best[k] = min(best[k], time.perf_counter() - t0)
    first = {k: first[k] - best[k] for k in runs}
    steps = float(np.mean(out["recording"]["steps"]))
    return dict(rates={k: LANES / w for k, w in best.items()}, steps=steps, compile=first,
                flops_per_step=_step_flops(case, nominal, drive, acts), lanes=LANES)  # fmt: skip


def _step_flops(case, nominal, drive, acts) -> float:
    """Flops of one Rodas5P step of the tracking-error solve per lane (XLA's cost analysis
    of the 64-lane step: 8 stages, the Jacobian, the LU and its solves)."""
    import diffrax
    import jax
    import jax.numpy as jnp

    from pendax._closed_loop import TrackingErrorLoop
    from pendax.solvers import Rodas5P

    n = case.p.n

    def step(pa, y):
        loop = TrackingErrorLoop(nominal, case.p, pa, case.controller, case.smc, drive=drive)
        term = diffrax.ODETerm(loop)
        return Rodas5P().step(term, 1.0, 1.1, y, None, None, False)[0]

    y = (jnp.full((64, n), 1e-9), jnp.zeros((64, n)))
    cost = jax.jit(jax.vmap(step)).lower(acts, y).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", float("nan"))) / 64


def _eigenvalue_times(px, case, model, reps: int) -> tuple[float, float, float]:
    """Eq. (53)'s λ_max(M_a) over what a chunk's envelope series evaluates (the 64 lanes'
    actual pendulums at the nominal states of the 201 grid times): the O(n) route
    (`pendax._chain.largest_mass_eigenvalue`) and the one it replaced (the mass matrix formed,
    reduced to tridiagonal form and bisected), median times interleaved, and their largest
    relative difference."""
    import jax
    import jax.numpy as jnp

    from pendax._chain import largest_mass_eigenvalue
    from pendax._distributed import LANES

    from ._bisection_eigenvalue import largest_eigenvalue_bisection

    p = case.p
    nominal = px.solve_nominal_dense(p, case.controller, case.theta0, 25.0, 1e-10, 1e-12)
    theta = jax.vmap(lambda t: nominal.evaluate(t)[0])(jnp.linspace(0.0, 25.0, 201))
    _, acts = model.sample(jax.random.PRNGKey(2), p, LANES)
    old = lambda pa, th: largest_eigenvalue_bisection(px.mass_matrix(pa, th))
    fns = [
        jax.jit(jax.vmap(lambda pa, f=f: jax.vmap(lambda th: f(pa, th))(theta)))
        for f in (largest_mass_eigenvalue, old)
    ]
    new_v, old_v = (np.asarray(f(acts)) for f in fns)
    t_new, t_old = interleaved_medians([lambda f=f: f(acts) for f in fns], reps)
    return t_new, t_old, float(np.max(np.abs(new_v / old_v - 1)))


def _cli_sweep(samples: int, t1: float) -> tuple[float, dict]:
    """`pendax sweep --samples N` as a user runs it, compile included (a fresh process, its
    compilation cache off): the wall time and the summary."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "PENDAX_NO_CACHE": "1"}
        cmd = [sys.executable, "-m", "pendax._cli", "sweep", "--samples", str(samples), "--t1",
               str(t1), "--out", tmp, "--no-figures"]  # fmt: skip
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=7200)
        wall = time.perf_counter() - t0
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    return wall, summary


def run(quick: bool) -> list[dict]:
    import pendax as px

    from .baselines import numpy_model as nm
    from .baselines import scipy_baselines as sb
    from .bench_kernel import _peak_gflops

    t1 = 2.0 if quick else 25.0
    chunks = [64] if quick else [64, 256, 1024]
    case = px.paper_case("i")
    model = px.paper_uncertainty()
    recs = []
    rates = {}
    pr = _program_rates(px, case, model, 2 if quick else 5)  # first: its first calls compile
    # several chunks (or groups) a sweep, so that the next one runs while one is handed over
    sizes = {c: max(c, 128 if quick else 256) for c in chunks}
    for c in chunks:
        samples = sizes[c]
        rate, wall, s = _pendax_rate(px, case, model, c, samples, t1)
        rates[c] = rate
        ok = s["succeeded"] == s["samples"] and s["within_bounds_fraction"] == 1.0
        recs.append(record(NAME, f"pendax sweep, chunk {c} (1 device)", rate, "samples/s", quick=quick,
                           details=f"{samples} samples in {wall:.1f} s (the nominal solve included), "
                                   f"all within Eq. (45): {ok}",
                           samples=samples, wall_s=wall, all_ok=ok))  # fmt: skip
    # the same sweep with one group at a time on the device (the route before host_threads)
    from pendax._distributed import host_threads

    c0, threads = chunks[0], host_threads(1)
    one, many = [], []
    for _ in range(1 if quick else 3):  # alternating, best of each
        one.append(_pendax_rate(px, case, model, c0, sizes[c0], t1, threads=1)[0])
        many.append(_pendax_rate(px, case, model, c0, sizes[c0], t1)[0])
    recs.append(record(NAME, f"pendax sweep, chunk {c0}, host_threads groups at once",
                       max(many), "samples/s", baseline="one group at a time (threads=1)",
                       baseline_value=max(one), ratio=max(many) / max(one), quick=quick,
                       details=f"{sizes[c0]} samples; host_threads = {threads} here; alternating runs, "
                               "best of each; the same numbers bit for bit (tests/test_sweeps.py)"))  # fmt: skip
    # the per-sample program alone, against diffrax's SaveAt route, in this process (timed
    # first, above, so that its first calls include the compiles)
    new, old = pr["rates"]["recording"], pr["rates"]["saveat"]
    recs.append(record(NAME, "the 64-lane per-sample program, case (i) over 25 s (Recording)", new,
                       "samples/s", baseline="the same program through diffrax SaveAt(steps, ts)",
                       baseline_value=old, ratio=new / old, quick=quick, headline=True,
                       details=f"best of interleaved runs; {pr['steps']:.1f} steps a sample; "
                               "per-sample numbers identical (tests/test_sweeps.py)"))  # fmt: skip
    ex = pr["rates"]["exact"]
    recs.append(record(NAME, "the 64-lane per-sample program, the nominal drive", new, "samples/s",
                       baseline="the same program evaluating the controller at every stage",
                       baseline_value=ex, ratio=new / ex, quick=quick,
                       details=f"best of interleaved runs; compile {pr['compile']['recording']:.1f} s "
                               f"against {pr['compile']['exact']:.1f} s; numbers within the error "
                               "solve's tolerance (tests/test_nominal_drive.py)"))  # fmt: skip
    peak = _peak_gflops(1024 if quick else 2048, 3)
    per_sample = pr["flops_per_step"] * pr["steps"]
    achieved = per_sample * new / 1e9
    recs.append(record(NAME, "per-sample work of the tracking-error solve, case (i)", per_sample / 1e6,
                       "Mflop", baseline="float64 matmul peak (GFLOP/s)", baseline_value=peak,
                       ratio=achieved / peak, quick=quick,
                       details=f"{pr['flops_per_step']:.3g} flops a lane and Rodas5P step (XLA cost "
                               f"analysis) × {pr['steps']:.1f} steps; at {new:.0f} samples/s "
                               f"{achieved:.2f} GFLOP/s, {achieved / peak * 100:.2g} % of peak "
                               "(ratio = fraction of peak)"))  # fmt: skip
    lag, bis, diff = _eigenvalue_times(px, case, model, 3 if quick else 15)
    recs.append(record(NAME, "λ_max(M_a) over a 64-lane chunk's 201 grid states, O(n)", lag * 1e3,
                       "ms", baseline="M formed, tridiagonalised and bisected (benchmarks/"
                       "_bisection_eigenvalue.py)", baseline_value=bis * 1e3, ratio=bis / lag,
                       quick=quick,
                       details="Eq. (53)'s largest eigenvalue as the sweep takes it at every step "
                               "and grid time (Laguerre's iteration on the pivots of M - λI); "
                               f"median of interleaved runs; largest relative difference {diff:.1e}"))  # fmt: skip
    # what the envelopes over time cost: the same sweep with a grid of 2 points (t = 0, t1)
    rate2, wall2, _ = _pendax_rate(px, case, model, c0, sizes[c0], t1, envelope_points=2)
    recs.append(record(NAME, f"pendax sweep, chunk {c0}, envelope grid of 2 points (not 201)", rate2,
                       "samples/s", baseline=f"chunk {c0}, 201 points (the default)",
                       baseline_value=rates[c0], ratio=rate2 / rates[c0], quick=quick,
                       details="the cost of recording the envelopes over time: ratio - 1"))  # fmt: skip
    # from the command line, compile included
    n_cli = 256 if quick else 10_000
    wall_cli, s_cli = _cli_sweep(n_cli, t1)
    recs.append(record(NAME, f"pendax sweep --samples {n_cli} (CLI, compile included)", wall_cli / 60,
                       "min", baseline=f"pendax sweep, chunk 64 rate × {n_cli} samples",
                       baseline_value=n_cli / rates[64] / 60, quick=quick,
                       details=f"{s_cli['succeeded']} of {s_cli['samples']} succeeded, within "
                               f"Eq. (45): {s_cli['within_bounds_fraction']:.4g}; "
                               f"{n_cli / wall_cli:.1f} samples/s overall"))  # fmt: skip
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
    return recs


if __name__ == "__main__":
    _child(int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]))
