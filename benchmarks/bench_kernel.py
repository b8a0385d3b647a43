"""Kernel timings (n = 10): one closed-loop RHS evaluation (single, vmapped over 1/64/1024
states), its Jacobian (jacfwd), forward_dynamics throughput against MuJoCo's mj_forward, a flop
estimate of forward_dynamics against the machine's measured float64 matmul peak, and the compile
times of forward_dynamics, the RHS and its Jacobian measured apart.

Every timed call ends in jax.block_until_ready; the dispatch overhead of a single call is part of
the single-call figures (that is what an adaptive solver loop outside jit would pay).
"""

from __future__ import annotations

import time

import numpy as np

from ._harness import median, per_call, record

NAME = "kernel"
TRIG_FLOPS = 20  # flop-equivalents charged per sin/cos (a common convention; stated in README)


def forward_dynamics_flops(n: int) -> dict:
    """Operation count of the dense `pendax.forward_dynamics(..., method="dense")` as
    implemented (the readable reference of Eqs. 4–8; full n×n pair terms, not
    exploiting symmetry; the angle differences by the addition theorems, `_pair_terms`):

    - shared by M and S: cos θ, sin θ, cos ψ, sin ψ (4n trig); cos θ_ij = c_i c_j + s_i s_j and
      sin θ_ij = s_i c_j − c_i s_j: 6n²
    - M (Eqs. 4–5): u_j = m_j b_j cos ψ_j + m̄_j, w_j = m_j b_j sin ψ_j (≈ 4n); cos θ_ij u_j +
      sin θ_ij w_j (3n²); × l_i l_j (2n²); symmetric assembly and diagonal (n² + ≈ 5n): 6n²
    - S (Eq. 7): sin θ_ij u_j − cos θ_ij w_j (3n²), × l_i l_j (n²), skew assembly (n²): 5n²
    - S[θ̇]²: n squares + 2n² (mat-vec)
    - damping C θ̇ + D(θ̇) (Eqs. 24–27): ≈ 8n; gravity F (Eq. 8): n sin + ≈ 7n; Q + τ: 3n
    - Cholesky of M: n³/3 + n sqrt; the two triangular solves: 2n²
    """
    arith = 6 * n * n + 6 * n * n + 5 * n * n + 2 * n * n + 2 * n * n + n**3 / 3 + 28 * n
    trig = 5 * n
    return dict(
        arith=int(round(arith)),
        trig=trig,
        sqrt=n,
        flop_equiv=int(round(arith + TRIG_FLOPS * (trig + n))),
    )


def _peak_gflops(N: int, reps: int) -> float:
    import jax
    import jax.numpy as jnp

    a = jnp.asarray(np.random.default_rng(0).normal(size=(N, N)))
    b = jnp.asarray(np.random.default_rng(1).normal(size=(N, N)))
    mm = jax.jit(jnp.matmul)
    jax.block_until_ready(mm(a, b))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(mm(a, b))
        ts.append(time.perf_counter() - t0)
    return 2 * N**3 / min(ts) / 1e9  # best of reps: a peak


def run(quick: bool) -> list[dict]:
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import pendax as px

    B = NAME
    recs = []
    mt = 0.1 if quick else 0.5
    case = px.paper_case("i")
    p, ctrl = case.p, case.controller
    n = p.n
    vf = px.NominalLoop(p, ctrl)
    rng = np.random.default_rng(0)

    def rand_states(k):
        th = np.asarray(case.theta0)[None] + rng.uniform(-1.0, 1.0, (k, n))
        thd = rng.uniform(-1.0, 1.0, (k, n))
        return jnp.asarray(th), jnp.asarray(thd)

    # closed-loop RHS as a flat function y (2n,) -> ydot (2n,)
    def rhs_flat(vf, y):
        a, b = vf(0.0, (y[:n], y[n:]), None)
        return jnp.concatenate([a, b])

    def jac_flat(vf, y):
        return jax.jacfwd(lambda z: rhs_flat(vf, z))(y)

    th, thd = rand_states(1024)
    Y = jnp.concatenate([th, thd], -1)
    y1 = Y[0]

    # --- compile times, each on a fresh jit (lower + compile, then first call)
    fd = jax.jit(lambda p, a, b, t: px.forward_dynamics(p, a, b, t))
    # jax.jit over the array leaves of the vector field (eqx.filter_jit adds ≈ 50 µs of
    # Python-side filtering per call, which is not what is being measured)
    params, static = eqx.partition(vf, eqx.is_array)
    _rhs = jax.jit(lambda prm, y: rhs_flat(eqx.combine(prm, static), y))
    _jac = jax.jit(lambda prm, y: jac_flat(eqx.combine(prm, static), y))

    def rhs_j(vf_, y):
        return _rhs(params, y)

    def jac_j(vf_, y):
        return _jac(params, y)

    for label, f, args in (
        ("forward_dynamics", fd, (p, th[0], thd[0], jnp.zeros(n))),
        ("closed-loop RHS", _rhs, (params, y1)),
        ("RHS Jacobian (jacfwd)", _jac, (params, y1)),
    ):
        t0 = time.perf_counter()
        f.lower(*args).compile()
        c = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        first = time.perf_counter() - t0
        recs.append(
            record(
                B,
                f"compile time: {label}",
                c,
                "s",
                quick=quick,
                first_call_s=first,
                details=(
                    f"trace + lower + XLA compile of a fresh jit; the first call "
                    f"after it took {first:.3f} s"
                ),
            )
        )

    # --- single calls
    t_rhs, nrep = per_call(lambda: rhs_j(vf, y1), jax.block_until_ready, mt)
    t_jac, _ = per_call(lambda: jac_j(vf, y1), jax.block_until_ready, mt)
    t_fd, _ = per_call(lambda: fd(p, th[0], thd[0], jnp.zeros(n)), jax.block_until_ready, mt)
    recs.append(
        record(
            B,
            "closed-loop RHS, one call",
            t_rhs * 1e6,
            "µs",
            quick=quick,
            details="jit, block_until_ready; includes dispatch",
        )
    )
    recs.append(
        record(
            B,
            "RHS Jacobian (jacfwd, 20×20), one call",
            t_jac * 1e6,
            "µs",
            baseline="closed-loop RHS",
            baseline_value=t_rhs * 1e6,
            ratio=t_rhs / t_jac,
            quick=quick,
            details="single calls include dispatch; see the inside-jit rows for the kernel cost",
        )
    )
    recs.append(record(B, "forward_dynamics, one call", t_fd * 1e6, "µs", quick=quick))

    # --- per-step cost breakdown inside jit (no dispatch): K dependent iterations in a
    # fori_loop, so nothing is hoisted; what one Rodas5P step is made of (1 Jacobian, 1 LU of
    # the 20×20 W = I − γhJ, 8 RHS stages, 8 LU solves)
    K = 200 if quick else 1000

    def in_jit(body):
        def loop(prm, y):
            return jax.lax.fori_loop(0, K, lambda i, c: body(prm, c), y)

        f = jax.jit(loop)
        jax.block_until_ready(f(params, y1))
        t, _ = per_call(lambda: f(params, y1), jax.block_until_ready, mt)
        return t / K

    def b_rhs(prm, y):
        return y + 1e-12 * rhs_flat(eqx.combine(prm, static), y)

    def b_jac(prm, y):
        return y + 1e-12 * jac_flat(eqx.combine(prm, static), y)[0]

    def b_lu(prm, y):
        W = jnp.eye(2 * n) - 1e-3 * jnp.outer(y, y)
        lu = jax.scipy.linalg.lu_factor(W)
        return y + 1e-12 * lu[0][0]

    def b_solve(prm, y):
        W = jnp.eye(2 * n) + 1e-3 * jnp.diag(y)
        return jax.scipy.linalg.lu_solve(jax.scipy.linalg.lu_factor(W), y)

    t_in = {
        k: in_jit(b)
        for k, b in (("RHS", b_rhs), ("Jacobian", b_jac), ("LU", b_lu), ("LU + solve", b_solve))
    }
    t_in["solve"] = max(t_in["LU + solve"] - t_in["LU"], 0.0)
    step_est = t_in["Jacobian"] + t_in["LU"] + 8 * (t_in["RHS"] + t_in["solve"])
    for k in ("RHS", "Jacobian", "LU", "solve"):
        recs.append(
            record(
                B,
                f"inside jit: {k} (n = 10, 20 states)",
                t_in[k] * 1e6,
                "µs",
                quick=quick,
                details=f"fori_loop of {K} dependent iterations",
            )
        )
    recs.append(
        record(
            B,
            "inside jit: estimated Rodas5P step (Jac + LU + 8 × (RHS + solve))",
            step_est * 1e6,
            "µs",
            quick=quick,
            breakdown_us={k: v * 1e6 for k, v in t_in.items()},
            details=(
                f"Jacobian {t_in['Jacobian'] / step_est:.0%}, LU {t_in['LU'] / step_est:.0%}, "
                f"8 RHS {8 * t_in['RHS'] / step_est:.0%}, 8 solves "
                f"{8 * t_in['solve'] / step_est:.0%}; compare the measured µs/step of "
                "the nominal benchmark"
            ),
        )
    )

    # --- vmapped RHS
    _rhs_v = jax.jit(
        jax.vmap(lambda prm, y: rhs_flat(eqx.combine(prm, static), y), in_axes=(None, 0))
    )
    per_state = {}
    for k in (1, 64, 1024):
        Yk = Y[:k]
        jax.block_until_ready(_rhs_v(params, Yk))
        t, _ = per_call(lambda Yk=Yk: _rhs_v(params, Yk), jax.block_until_ready, mt)
        per_state[k] = t / k
        recs.append(
            record(
                B,
                f"closed-loop RHS vmapped, batch {k}",
                t / k * 1e6,
                "µs/state",
                quick=quick,
                batch=k,
                details=f"{t * 1e6:.1f} µs per batch call",
            )
        )

    # --- forward_dynamics vmapped, flops vs peak
    fd_v = jax.jit(jax.vmap(lambda p, a, b: px.forward_dynamics(p, a, b), in_axes=(None, 0, 0)))
    jax.block_until_ready(fd_v(p, th, thd))
    t_fdv, _ = per_call(lambda: fd_v(p, th, thd), jax.block_until_ready, mt)
    sps = 1024 / t_fdv
    fd_d = jax.jit(
        jax.vmap(lambda p, a, b: px.forward_dynamics(p, a, b, method="dense"), in_axes=(None, 0, 0))
    )
    jax.block_until_ready(fd_d(p, th, thd))
    t_fdd, _ = per_call(lambda: fd_d(p, th, thd), jax.block_until_ready, mt)
    fl = forward_dynamics_flops(n)
    N = 1024 if quick else 2048
    peak = _peak_gflops(N, 3 if quick else 5)
    achieved = fl["flop_equiv"] * (1024 / t_fdd) / 1e9
    recs.append(
        record(
            B,
            "forward_dynamics vmapped, batch 1024",
            sps,
            "states/s",
            quick=quick,
            details=f"{t_fdv / 1024 * 1e6:.2f} µs/state (default route; dense route "
            f"{t_fdd / 1024 * 1e6:.2f} µs/state)",
        )
    )
    recs.append(
        record(
            B,
            "forward_dynamics (dense route) fraction of float64 matmul peak",
            achieved,
            "GFLOP/s",
            baseline=f"jnp.matmul {N}×{N} float64 (best of reps)",
            baseline_value=peak,
            ratio=achieved / peak,
            quick=quick,
            flops=fl,
            details=(
                f"{fl['arith']} arithmetic flops + {fl['trig']} sin/cos + {fl['sqrt']} sqrt "
                f"per state, charged {TRIG_FLOPS} flops per transcendental = "
                f"{fl['flop_equiv']} flop-equivalents; ratio = fraction of peak "
                f"({achieved / peak * 100:.2g} %)"
            ),
        )
    )

    # --- MuJoCo comparison
    try:
        from .baselines import mujoco_model as mm

        mp = mm.MujocoPendulum()
    except Exception as exc:  # noqa: BLE001
        recs.append(
            record(
                B,
                "MuJoCo comparison",
                None,
                "states/s",
                quick=quick,
                success=False,
                details=f"not available ({type(exc).__name__}: {exc})",
                headline=True,
                goal="within 2× of MuJoCo (ratio ≥ 0.5)",
            )
        )
        return recs
    p0 = px.paper_pendulum(c_hat=0.0, d_hat=0.0)  # MJCF cannot express the cubic damping
    X = mm.random_states(np.random.default_rng(3), 1024, n)
    a_mj = mp.forward_dynamics_batch(X, "forward")
    a_px = np.asarray(fd_v(p0, jnp.asarray(X[:, :n]), jnp.asarray(X[:, n:])))
    err = float(np.abs(a_mj - a_px).max())
    agrees = err <= 1e-9
    recs.append(
        record(
            B,
            "MuJoCo vs pendax θ̈ agreement (1024 random states)",
            err,
            "rad/s²",
            quick=quick,
            agrees=agrees,
            goal="≤ 1e-9",
            goal_met=agrees,
            details=f"max|θ̈| = {np.abs(a_px).max():.1f}; undamped, uncontrolled",
        )
    )
    thp, thdp = jnp.asarray(X[:, :n]), jnp.asarray(X[:, n:])
    jax.block_until_ready(fd_v(p0, thp, thdp))
    # interleave pendax and MuJoCo measurements (noisy shared machine), median of each
    px_sps, mj_fwd, mj_roll = [], [], []
    for _ in range(2 if quick else 5):
        t_px, _ = per_call(lambda: fd_v(p0, thp, thdp), jax.block_until_ready, mt)
        px_sps.append(1024 / t_px)
        mj_fwd.append(mm.throughput((1024,), "forward", mp, min_time=mt)[1024])
        try:
            mj_roll.append(mm.throughput((1024,), "rollout", mp, min_time=mt)[1024])
        except Exception:  # noqa: BLE001
            pass
    sps_px, tp_fwd = median(px_sps), median(mj_fwd)
    tp_roll = median(mj_roll) if mj_roll else None
    mp.close()
    recs.append(
        record(
            B,
            "forward dynamics batch 1024 vs MuJoCo mj_forward loop",
            sps_px,
            "states/s",
            baseline="MuJoCo mj_forward loop",
            baseline_value=tp_fwd,
            ratio=sps_px / tp_fwd if agrees else None,
            goal="within 2× of MuJoCo (ratio ≥ 0.5)",
            goal_met=(sps_px / tp_fwd >= 0.5) if agrees else None,
            quick=quick,
            headline=True,
            agrees=agrees,
            details=(
                "pendax jit(vmap(forward_dynamics)) vs a Python loop of mj_forward (1 thread)"
                + ("" if agrees else "; θ̈ DISAGREE: ratio not counted")
            ),
        )
    )
    if tp_roll is not None:
        recs.append(
            record(
                B,
                "forward dynamics batch 1024 vs MuJoCo rollout (threads)",
                sps_px,
                "states/s",
                baseline="mujoco.rollout, 2 threads",
                baseline_value=tp_roll,
                ratio=sps_px / tp_roll if agrees else None,
                quick=quick,
                agrees=agrees,
                details="rollout of one 1 s Euler step per state: includes state copies",
            )
        )
    return recs
