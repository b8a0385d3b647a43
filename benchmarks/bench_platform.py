"""Is this jaxlib a slow one? Three tiny float64 kernels, each iterated inside one jitted
`jax.lax.fori_loop` (so dispatch is amortised and only the compiled loop body is timed):

- the elementwise outer product of two 10-vectors, cos θ_i cos θ_j + sin θ_i sin θ_j (the
  angle-difference term of `mass_matrix`);
- `pendax.mass_matrix` of the paper's 10-body pendulum (`pendax.paper_pendulum(10)`);
- the baseline: `jax.scipy.linalg.cho_solve` with a fixed 10×10 SPD factor (a LAPACK custom
  call, which cost the same on the good and on the slow jaxlib).

Each loop carries its state into the next iteration, so nothing is hoisted, and it sums the
whole n×n matrix into that state (with only one row of it, XLA computes only that row).
The loops are timed round-robin (interleaved, medians) in one process, and the figure compared
with the goal is the ratio cho_solve time / kernel time, which does not depend on how loaded
the shared machine is. Measured (Intel Xeon, 2 cores): jaxlib 0.12.0 / 0.12.0.1 (Python 3.12
and 3.13) mass_matrix 0.21 µs, outer 0.18 µs, cho_solve 0.66 µs (ratios 3.1× and 3.6×);
jaxlib 0.12.1 mass_matrix 7.5 µs, outer 2.4 µs, cho_solve 0.61 µs (0.08× and 0.25×): 36× and
13× slower elementwise code, LAPACK unchanged. A ratio below 1 is the slow release's signature."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from ._harness import median, record

NAME = "platform"

#: the goals: on a good jaxlib both kernels are ~3× cheaper than one 10×10 cho_solve, on the
#: slow one 4× (outer) and 12× (mass_matrix) dearer; 1× sits between with margin on both sides
GOAL_MASS = 1.0
GOAL_OUTER = 1.0


def _loops(p, n_iter: int):
    import pendax as px

    n = int(p.l.shape[0])
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n))
    spd = jnp.asarray(a @ a.T + n * np.eye(n))
    fac = jax.scipy.linalg.cho_factor(spd, lower=True)
    theta0 = jnp.asarray(rng.uniform(-1.0, 1.0, n))
    b0 = jnp.asarray(rng.standard_normal(n))

    @jax.jit
    def outer(t):
        def body(_, t):
            c, s = jnp.cos(t), jnp.sin(t)
            k = c[:, None] * c[None, :] + s[:, None] * s[None, :]
            return t + 1e-9 * k.sum(0)

        return jax.lax.fori_loop(0, n_iter, body, t)

    @jax.jit
    def mass(t):
        def body(_, t):
            return t + 1e-9 * px.mass_matrix(p, t).sum(0)

        return jax.lax.fori_loop(0, n_iter, body, t)

    @jax.jit
    def chol(b):
        def body(_, b):
            return b0 + 1e-3 * jax.scipy.linalg.cho_solve(fac, b)

        return jax.lax.fori_loop(0, n_iter, body, b)

    return {
        "outer": (outer, theta0),
        "mass_matrix": (mass, theta0),
        "cho_solve": (chol, b0),
    }


def run(quick: bool) -> list[dict]:
    import jaxlib

    import pendax as px

    n_iter = 20_000 if quick else 100_000
    rounds = 3 if quick else 7
    p = px.paper_pendulum(10)
    loops = _loops(p, n_iter)
    compile_s, times = {}, {k: [] for k in loops}
    for k, (fn, x) in loops.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x))
        compile_s[k] = time.perf_counter() - t0
    for _ in range(rounds):  # round-robin: the three share the machine's load
        for k, (fn, x) in loops.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x))
            times[k].append((time.perf_counter() - t0) / n_iter * 1e6)
    us = {k: median(v) for k, v in times.items()}
    spread = {k: (min(v), max(v)) for k, v in times.items()}
    jl = jaxlib.__version__
    base = us["cho_solve"]

    def det(k):
        lo, hi = spread[k]
        return (
            f"median of {rounds} loops of {n_iter:,} iterations (range {lo:.3g}–{hi:.3g} µs), "
            f"first call incl. compile {compile_s[k]:.2f} s; jax {jax.__version__}, jaxlib {jl}"
        )

    recs = [
        record(NAME, "baseline: cho_solve of a 10×10 SPD factor, per fori_loop iteration",
               base, "µs", quick=quick, details=det("cho_solve"), us_per_iter=base),
    ]  # fmt: skip
    for key, label, goal in (
        ("mass_matrix", "pendax.mass_matrix (n = 10), per fori_loop iteration", GOAL_MASS),
        ("outer", "outer product cos θ_i cos θ_j + sin θ_i sin θ_j (n = 10), per iteration", GOAL_OUTER),
    ):  # fmt: skip
        ratio = base / us[key]
        recs.append(record(
            NAME, label, us[key], "µs", baseline="cho_solve 10×10", baseline_value=base,
            ratio=ratio, goal=f"≥ {goal:g}× (cho_solve / kernel; good jaxlib ≈ 3×, 0.12.1 ≤ 0.25×)",
            goal_met=bool(ratio >= goal), quick=quick, headline=key == "mass_matrix",
            details=det(key), us_per_iter=us[key], jaxlib=jl,
        ))  # fmt: skip
    ok = all(r["goal_met"] for r in recs[1:])
    recs.append(record(
        NAME, f"jaxlib {jl}: fast elementwise kernels", ok, "", quick=quick,
        details=("ok" if ok else "SLOW: elementwise loop bodies cost more than a 10×10 cho_solve, "
                 "the signature of jaxlib 0.12.1; install the pinned jaxlib (make venv, "
                 "constraints.txt)"),
        jaxlib=jl,
    ))  # fmt: skip
    return recs
