"""Scaling in n (case (i) L-body chains, n = 10, 30, 100, 300, 1000): forward dynamics per
state (single and vmapped over 256) by both routes (`method="chain"`, O(n), and `"dense"`,
Eqs. 4-8 + Cholesky, up to `DENSE_MAX`), MuJoCo's `mj_forward` on the same chains (the MJCF
of `baselines/mujoco_model.py`, as in `bench_kernel.py`; through `mujoco.MjSpec` beyond its
XML depth limit), the closed-loop RHS Jacobian (jacfwd, 2n tangents) by both routes, the LU
of the 2n x 2n Rosenbrock matrix, and the 25 s case (i) swing-up (Rodas5P; n = 1000 with the
A = 0 guard δ = 1e-12, minutes): wall time, steps, cost per step, max |V/(V0 e^-t) - 1|.
Growth exponents are log-log slopes. Quick mode: n = 10, 30, 0.5 s swing-ups."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from ._harness import per_call, record

NAME = "scaling"
NS = (10, 30, 100, 300, 1000)
NS_QUICK = (10, 30)
DENSE_MAX = 300  # the dense forward dynamics beyond this is minutes of benchmark for nothing
DENSE_JAC_MAX = 100  # its RHS Jacobian: 0.16 s a call at n = 100 (~4 s at 300)
SWING_MAX = 1000  # 25 s swing-ups up to this n; beyond, SWING_SHORT s
SWING_SHORT = 0.5
# the A = 0 guard of the swing-up: with the Tikhonov guard alone (the default before the
# sliding guard) the n = 1000 run crawled through the A = 0 layer and needed delta = 1e-12
SWING_DELTA: dict[int, float] = {}  # per-n A = 0 guard overrides (none: the default sliding guard)


def run(quick: bool) -> list[dict]:
    import pendax as px

    ns = NS_QUICK if quick else NS
    mt = 0.05 if quick else 0.2
    t_full = 0.5 if quick else 25.0
    recs = []
    fd_b, jac_c, step, swing = {}, {}, {}, {}

    def _t(fn, *args):  # seconds per call (harness.per_call: median of batches)
        return per_call(lambda: fn(*args), jax.block_until_ready, mt)[0]

    def rec(fig, value, unit, **kw):
        recs.append(record(NAME, fig, value, unit, quick=quick, **kw))

    try:
        from .baselines import mujoco_model as mm
        from .baselines import numpy_model as nm
    except Exception:  # noqa: BLE001
        mm = None
    spec_err = mm.spec_agreement() if mm is not None else None
    for n in ns:
        case = px.paper_case("i", n=n)
        rng = np.random.default_rng(n)
        th = jnp.asarray(rng.uniform(-1, 1, (256, n)))
        thd = jnp.asarray(rng.uniform(-1, 1, (256, n)))
        methods = ("chain", "dense") if n <= DENSE_MAX else ("chain",)
        fd, fd1 = {}, {}
        for m in methods:
            fv = jax.jit(jax.vmap(lambda p, a, b, m=m: px.forward_dynamics(p, a, b, method=m),
                                  in_axes=(None, 0, 0)))  # fmt: skip
            f1 = jax.jit(lambda p, a, b, m=m: px.forward_dynamics(p, a, b, method=m))
            fd[m] = _t(fv, case.p, th, thd) / 256
            fd1[m] = _t(f1, case.p, th[0], thd[0])
        fd_b[n] = fd["chain"]
        dense_txt = (f"; dense {fd['dense'] * 1e6:.1f} µs/state batched, {fd1['dense'] * 1e6:.1f} µs "
                     f"single" if "dense" in fd else "; dense not run (n > DENSE_MAX)")  # fmt: skip
        rec(f"n = {n}: forward dynamics per state (batch 256, O(n))", fd["chain"] * 1e6, "µs",
            details=f"single state {fd1['chain'] * 1e6:.1f} µs" + dense_txt,
            goal="≤ 20 µs" if n == 100 else None,
            goal_met=fd["chain"] * 1e6 <= 20 if n == 100 else None, headline=n == 100)  # fmt: skip

        # MuJoCo mj_forward (Python loop, 1 thread) on the same chain, undamped
        if mm is not None:
            try:
                mp = mm.MujocoPendulum(nm.paper_pendulum(n=n, c_hat=0.0, d_hat=0.0))
                p0 = px.paper_pendulum(n, c_hat=0.0, d_hat=0.0)
                X = mm.random_states(np.random.default_rng(3), 256, n)
                fv = jax.jit(jax.vmap(px.forward_dynamics, in_axes=(None, 0, 0)))
                xa, xb = jnp.asarray(X[:, :n]), jnp.asarray(X[:, n:])
                a_px = np.asarray(fv(p0, xa, xb))
                err = float(np.abs(mp.forward_dynamics_batch(X, "forward") - a_px).max())
                # cond(M) grows ~n^2 (~1e6 at n = 300): the agreement bound with it
                tol = 1e-9 * max(1.0, float(np.abs(a_px).max())) * max(1.0, (n / 10) ** 2)
                agrees = err <= tol
                t_px = _t(fv, p0, xa, xb) / 256
                t_mj = 1.0 / mm.throughput((256,), "forward", mp, min_time=mt)[256]
                rec(f"n = {n}: forward dynamics per state vs MuJoCo mj_forward loop", t_px * 1e6,
                    "µs", baseline="MuJoCo mj_forward loop", baseline_value=t_mj * 1e6,
                    ratio=t_mj / t_px if agrees else None, agrees=agrees,
                    goal="≥ 1 (as fast as MuJoCo)" if n == 100 else None,
                    goal_met=(t_mj / t_px >= 1) if n == 100 and agrees else None,
                    details=f"batch 256, undamped, pendax method='auto'; max |Δθ̈| = {err:.1e} "
                            f"(agreement bound {tol:.0e}); MuJoCo model "
                            + ("from the MJCF" if n <= mm.MJCF_MAX_BODIES else "through MjSpec "
                               f"(MJCF too deep; MJCF = MjSpec to {spec_err:.0e} at n = 10)"))  # fmt: skip
            except Exception as exc:  # noqa: BLE001
                rec(f"n = {n}: MuJoCo comparison", None, "µs", success=False,
                    details=f"not available ({type(exc).__name__}: {exc})")  # fmt: skip

        # the step: RHS Jacobian (jacfwd, 2n tangents) and LU of I/γ - hJ (2n x 2n)
        y = jnp.concatenate([case.theta0 + 0.1, jnp.full(n, 0.1)])
        jt = {}
        for m in ("chain", "dense") if n <= DENSE_JAC_MAX else ("chain",):
            C = case.controller
            vf = px.NominalLoop(case.p, px.LyapunovController(C.V, C.N, C.delta, C.guard, m))
            jac = jax.jit(
                jax.jacfwd(lambda y, vf=vf, n=n: jnp.concatenate(vf(0.0, (y[:n], y[n:]), None)))
            )
            jt[m] = _t(jac, y)
        jac_c[n] = jt["chain"]
        Jm = jnp.eye(2 * n) + 0.01 * jnp.asarray(rng.normal(size=(2 * n, 2 * n)))
        lu = jax.jit(jax.scipy.linalg.lu_factor)
        t_lu = _t(lu, Jm)
        rec(f"n = {n}: closed-loop RHS Jacobian (jacfwd, O(n) route)", jt["chain"] * 1e6, "µs",
            details=(f"dense route {jt['dense'] * 1e6:.0f} µs; " if "dense" in jt else "")
                    + f"LU of the {2 * n}x{2 * n} matrix {t_lu * 1e6:.0f} µs")  # fmt: skip

        # the 25 s case (i) swing-up (beyond SWING_MAX: SWING_SHORT s)
        t1 = t_full if n <= SWING_MAX else SWING_SHORT
        ctl = px.paper_case("i", n=n, delta=SWING_DELTA.get(n)).controller
        t0 = time.perf_counter()
        res = px.simulate(case.p, ctl, case.theta0, t1=t1, throw=False)
        first = time.perf_counter() - t0
        if n <= 100:  # time a second (compiled) run; beyond, the first call minus compile
            res = px.simulate(case.p, ctl, case.theta0, t1=t1, throw=False)
            wall = res.wall_time_s
        else:
            wall = first
        steps = int(res.stats["steps"])
        t, V = np.asarray(res.t), np.asarray(res.V)
        dev = float(np.max(np.abs(V / (V[0] * np.exp(-t)) - 1.0)))
        swing[n], step[n] = wall, wall / max(steps, 1)
        goal, met = None, None
        if n == 100 and 10 in swing:
            goal = "success, dev ≤ 1e-4, ≤ 60× the n = 10 run"
            met = bool(res.success) and dev <= 1e-4 and wall <= 60 * swing[10]
        elif n == 300 and t1 == 25.0:
            goal, met = "≤ 300 s", bool(res.success) and wall <= 300
        elif n == 1000 and t1 == 25.0:
            goal, met = "measured, whatever it takes", bool(res.success)
        d_txt = f", δ = {SWING_DELTA[n]:.0e}" if n in SWING_DELTA else ""
        rec(f"n = {n}: case (i) swing-up over {t1} s (Rodas5P{d_txt})", wall, "s", goal=goal,
            goal_met=met, headline=n in (100, 300, 1000),
            details=f"success {bool(res.success)}, {steps} steps, {step[n] * 1e3:.2f} ms/step, "
                    f"max |V/(V0 e^-t) - 1| = {dev:.1e}, first call {first:.1f} s"
                    + (f", {wall / swing[10]:.0f}× the n = 10 run" if 10 in swing and n > 10 else ""))  # fmt: skip
    if len(ns) > 1:
        ln = np.log(ns)
        for label, d in (("forward dynamics per state (batch 256, O(n))", fd_b),
                         ("RHS Jacobian (O(n) route)", jac_c), ("solver cost per step", step)):  # fmt: skip
            slope = float(np.polyfit(ln, np.log([d[n] for n in ns]), 1)[0])
            fd_goal = label.startswith("forward")
            rec(f"growth exponent of the {label}", slope, "",
                goal="≤ 1.2" if fd_goal else None,
                goal_met=slope <= 1.2 if fd_goal and not quick else None,
                details="log-log slope over n = " + ", ".join(map(str, ns)))  # fmt: skip
    return recs
