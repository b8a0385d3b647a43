"""Scaling in n: the dynamics kernel (forward dynamics, vmapped over 256 states), the closed-loop
RHS Jacobian, and a controlled swing-up (case (i) geometry, θf = π, Rodas5P) for
n = 5, 10, 30, 100, with compile times apart; the growth exponent is the log-log slope."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from ._harness import median, record

NAME = "scaling"


def _time(fn, reps=5):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return median(ts), first - median(ts)


def run(quick: bool) -> list[dict]:
    import pendax as px

    ns = [5, 10] if quick else [5, 10, 30, 100]
    t1 = 0.5 if quick else 2.0
    recs, kern, solve = [], {}, {}
    for n in ns:
        case = px.paper_case("i", n=n)
        p, ctrl = case.p, case.controller
        rng = np.random.default_rng(n)
        th = jnp.asarray(rng.uniform(-1, 1, (256, n)))
        thd = jnp.asarray(rng.uniform(-1, 1, (256, n)))
        fd = jax.jit(jax.vmap(px.forward_dynamics, in_axes=(None, 0, 0)))
        tk, ck = _time(lambda fd=fd, p=p, th=th, thd=thd: fd(p, th, thd))
        vf = px.NominalLoop(p, ctrl)
        jac = jax.jit(
            jax.jacfwd(lambda y, vf=vf, n=n: jnp.concatenate(vf(0.0, (y[:n], y[n:]), None)))
        )
        y = jnp.concatenate([case.theta0, jnp.zeros(n)])
        tj, cj = _time(lambda jac=jac, y=y: jac(y))
        res = px.simulate(p, ctrl, case.theta0, t1=t1, throw=False, max_steps=20_000)
        walls = [
            px.simulate(p, ctrl, case.theta0, t1=t1, throw=False, max_steps=20_000).wall_time_s
            for _ in range(2 if n >= 30 else 3)
        ]
        ts = median(walls)
        kern[n], solve[n] = tk / 256, ts / max(res.stats["steps"], 1)
        recs.append(record(NAME, f"n = {n}: forward dynamics per state (batch 256)", tk / 256 * 1e6, "µs", quick=quick,
                           details=f"compile {ck:.2f} s; RHS Jacobian {tj * 1e6:.0f} µs (compile {cj:.2f} s)"))  # fmt: skip
        recs.append(record(NAME, f"n = {n}: swing-up over {t1} s (Rodas5P)", ts, "s", quick=quick,
                           details=f"{res.stats['steps']} steps, {ts / max(res.stats['steps'], 1) * 1e6:.0f} µs/step, "
                                   f"compile {max(res.wall_time_s - ts, 0):.1f} s, success {res.success}"))  # fmt: skip
    if len(ns) > 1:
        ln = np.log(ns)
        for label, d in (("forward dynamics per state", kern), ("solver cost per step", solve)):
            slope = float(np.polyfit(ln, np.log([d[n] for n in ns]), 1)[0])
            recs.append(record(NAME, f"growth exponent of {label}", slope, "", quick=quick,
                               details="log-log slope over n = " + ", ".join(map(str, ns))))  # fmt: skip
    return recs
