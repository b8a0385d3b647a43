"""Quick self-test of the baselines: ``python -m benchmarks.baselines.selfcheck``.

Prints one line per check and exits non-zero if any check fails.  Skips the
MuJoCo / CVODE checks when those packages are not installed
(``bash benchmarks/setup_baselines.sh``).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
from scipy.integrate import solve_ivp

from . import numpy_model as nm

ROWS: list[tuple[str, str, str, float]] = []


def record(name, ok, detail, t0):
    status = "SKIP" if ok is None else ("PASS" if bool(ok) else "FAIL")
    ROWS.append((name, status, detail, time.perf_counter() - t0))
    print(f"{status:4}  {name:<34} {detail}  ({ROWS[-1][3]:.2f}s)", flush=True)


def check_geometry():
    t0 = time.perf_counter()
    g = nm.l_body_geometry()
    psi = math.degrees(g["psi"])
    ok = (
        abs(psi - 27.681) < 5e-4
        and abs(g["bl"] - 0.302076) < 5e-7
        and abs(g["l"] - 0.570088) < 5e-7
        and abs(g["mass"] - 6.28) < 1e-12
        and abs(g["J"] - 0.2224) < 1e-4
        and np.allclose(g["cm"], [0.125, 0.175])
    )
    record(
        "L geometry (ψ, b·l, l, m, J)",
        ok,
        f"ψ={psi:.4f}° b·l={g['bl']:.6f} l={g['l']:.6f} m={g['mass']:.4f} J={g['J']:.6f}",
        t0,
    )


def check_matrices():
    t0 = time.perf_counter()
    p = nm.paper_pendulum(densities=nm.ACTUAL_DENSITIES)
    rng = np.random.default_rng(0)
    th = rng.uniform(-2 * np.pi, 2 * np.pi, (500, p.n))
    M, S = nm.mass_matrix(p, th), nm.s_matrix(p, th)
    sym = np.abs(M - np.swapaxes(M, -1, -2)).max()
    lmin = np.linalg.eigvalsh(M).min()
    skew = np.abs(S + np.swapaxes(S, -1, -2)).max()
    record(
        "M symmetric positive definite",
        sym == 0 and lmin > 0,
        f"max|M-Mᵀ|={sym:.1e}, min eig={lmin:.4f}",
        t0,
    )
    record("S skew-symmetric", skew == 0, f"max|S+Sᵀ|={skew:.1e}", t0)
    # C θ̇ + D(θ̇) equals the generalized force of the hinge torques, Eq. (24)
    thd = rng.normal(size=(50, p.n))
    rel = np.diff(thd, axis=-1, prepend=0.0)
    tau = p.c_hat * rel + p.d_hat * rel**3
    gen = tau - np.concatenate([tau[:, 1:], np.zeros((50, 1))], -1)
    err = np.abs(thd @ p.C.T + nm.cubic_damping(p, thd) - gen).max()
    record("C, D = hinge torques (Eq. 24)", err < 1e-14, f"max err={err:.1e}", t0)


def check_equilibrium():
    t0 = time.perf_counter()
    p = nm.paper_pendulum()
    eq = nm.static_equilibrium(p)
    th = eq["theta"]
    ok = (
        eq["success"]
        and eq["stable"]
        and eq["residual"] < 1e-12
        and abs(th[-1] + p.psi[-1]) < 1e-12
        and abs(th[0] + 0.026) < 1e-3
    )
    record(
        "static equilibrium F(θ)=0, stable",
        ok,
        f"θ1={th[0]:.5f} θ10={th[-1]:.5f} |F|={eq['residual']:.1e} "
        f"min eig M⁻¹K={eq['eig_Minv_K'][0]:.3f}",
        t0,
    )


def check_energy():
    t0 = time.perf_counter()
    p = nm.paper_pendulum().replace(c_hat=np.zeros(10), d_hat=np.zeros(10))
    rng = np.random.default_rng(1)
    y0 = np.concatenate([rng.uniform(-1, 1, 10), rng.uniform(-1, 1, 10)])
    sol = solve_ivp(
        nm.make_uncontrolled_rhs(p),
        (0, 2),
        y0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        dense_output=True,
    )
    t = np.linspace(0, 2, 201)
    Y = sol.sol(t)
    E = nm.energy(p, Y[:10].T, Y[10:].T)
    drift = np.abs(E - E[0]).max() / (np.abs(E[0]) + 1.0)
    record(
        "energy conserved (undamped, 2 s)",
        sol.success and drift < 1e-9,
        f"max|ΔE|/(|E0|+1)={drift:.1e}, E0={E[0]:.3f} J, {len(sol.t) - 1} steps",
        t0,
    )
    # with damping, energy must decrease at rate -θ̇ᵀ(Cθ̇ + D)
    pd = nm.paper_pendulum()
    th, thd = y0[:10], y0[10:]
    acc = nm.uncontrolled_accel(pd, th, thd)
    h = 1e-30  # complex-step derivative of s -> E(θ + sθ̇, θ̇ + sθ̈) at s = 0
    dE = nm.energy(pd, th + 1j * h * thd, thd + 1j * h * acc).imag / h
    diss = -thd @ (pd.C @ thd + nm.cubic_damping(pd, thd))
    record(
        "dE/dt = -θ̇ᵀ(Cθ̇+D) (damped)",
        abs(dE - diss) < 1e-6 * (1 + abs(diss)),
        f"dE/dt={dE:.6e} vs {diss:.6e}",
        t0,
    )


def check_constraint_pointwise():
    t0 = time.perf_counter()
    p = nm.paper_pendulum()
    c = nm.Controller(theta_f=math.pi)
    rng = np.random.default_rng(2)
    th = rng.uniform(-2, 5, (200, 10))
    thd = rng.uniform(-2, 2, (200, 10))
    acc = nm.closed_loop_accel(p, c, th, thd)
    e = th - c.theta_f
    dV = np.sum((c.a1 * e + c.a12 * thd) * thd, -1) + np.sum((c.a2 * thd + c.a12 * e) * acc, -1)
    V = nm.lyapunov(c, th, thd)
    err = np.abs(dV + c.alpha * V).max() / V.max()
    record("Q^C enforces dV/dt = -αV", err < 1e-10, f"max|dV/dt+αV|/max V={err:.1e}", t0)


def check_mujoco():
    t0 = time.perf_counter()
    try:
        import mujoco  # noqa: F401
    except ImportError:
        record("MuJoCo θ̈ agreement", None, "mujoco not installed", t0)
        return
    from . import mujoco_model as mm

    mp = mm.MujocoPendulum()
    a = mm.agreement(B=1000, mp=mp)
    b = mm.agreement(B=200, method="rollout", mp=mp, seed=3)
    mp.close()
    err = max(a["max_abs"], b["max_abs"])
    record(
        "MuJoCo θ̈ agreement (1200 states)",
        err <= 1e-9,
        f"max|Δθ̈|={err:.1e} (max|θ̈|={a['max_acc']:.1f})",
        t0,
    )


def check_lyapunov_run():
    t0 = time.perf_counter()
    from .scipy_baselines import solve_nominal

    r = solve_nominal("BDF", "i", t_end=2.0)
    record(
        "nominal (i) BDF 2 s: V = V0e^{-t}",
        r["success"] and r["V_dev_abs"] < 1e-5,
        f"max|V-V0e^-t|/V0={r['V_dev_abs']:.1e}, {r['n_steps']} steps, {r['wall']:.2f}s",
        t0,
    )


def check_cvode():
    t0 = time.perf_counter()
    from .cvode_baseline import cvode_available, solve_nominal

    why = cvode_available()
    if why is not None:
        record("CVODE (q2) 2 s: V = V0e^{-t}", None, f"scikit-sundae not installed ({why})", t0)
        return

    r = solve_nominal("i", t_end=2.0, max_order=2)
    record(
        "CVODE (q2) 2 s: V = V0e^{-t}",
        r["success"] and r["V_dev_abs"] < 1e-5,
        f"max|V-V0e^-t|/V0={r['V_dev_abs']:.1e}, {r['n_steps']} steps, {r['wall']:.2f}s",
        t0,
    )


def main():
    for f in (
        check_geometry,
        check_matrices,
        check_equilibrium,
        check_energy,
        check_constraint_pointwise,
        check_mujoco,
        check_lyapunov_run,
        check_cvode,
    ):
        try:
            f()
        except Exception as exc:  # report, keep going
            record(f.__name__, False, f"{type(exc).__name__}: {exc}", time.perf_counter())
    n_fail = sum(r[1] == "FAIL" for r in ROWS)
    n_pass = sum(r[1] == "PASS" for r in ROWS)
    n_skip = sum(r[1] == "SKIP" for r in ROWS)
    print(f"{n_pass} passed, {n_fail} failed" + (f", {n_skip} skipped" if n_skip else ""))
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
