"""`pendax` command line: `pendax reproduce` (Sects. 3.2 and 4.2) and `pendax info`."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from ._control import GUARDS


def _summary_nominal(case, res, res_timed, compile_s, args, solver_name, a2):
    t = np.asarray(res.t)
    V = np.asarray(res.V)
    theta = np.asarray(res.theta)
    thf = case.theta_final
    ref = V[0] * np.exp(-float(case.controller.V.alpha) * t)
    err = np.abs(theta - thf)
    late = t >= min(20.0, t[-1])
    scale = np.abs(np.asarray(res.residual)) / np.maximum(
        float(case.controller.V.alpha) * ref, 1e-300
    )
    nA = np.asarray(res.norm_A)
    tA, nA_all, V_all = t, nA, V
    if res.t_steps is not None:
        tA = np.concatenate([t, np.asarray(res.t_steps)])
        nA_all = np.concatenate([nA, np.asarray(res.norm_A_steps)])
        V_all = np.concatenate([V, np.asarray(res.V_steps)])
    j = int(np.argmin(nA_all))
    early = tA <= 2.0
    je = int(np.argmin(np.where(early, nA_all, np.inf)))
    dist = nA_all**2 / (2 * a2 * np.maximum(V_all, 1e-300))
    jd = int(np.argmin(dist))
    return {
        "case": case.name,
        "theta_final": thf,
        "start": args.start,
        "t1": float(t[-1]),
        "rtol": args.rtol,
        "atol": args.atol,
        "solver": solver_name,
        "delta": float(case.controller.delta),
        "guard": case.controller.guard,
        "success": bool(res.success),
        **{k: int(v) for k, v in res_timed.stats.items()},
        "wall_time_s": res_timed.wall_time_s,
        "compile_time_s": compile_s,
        "max_abs_error_20_25": err[late].max(axis=0).tolist(),
        "final_abs_error": err[-1].tolist(),
        "V0": float(V[0]),
        "V_final": float(V[-1]),
        "max_rel_dev_V_from_exponential": float(np.max(np.abs(V / ref - 1.0))),
        "max_constraint_residual": float(np.max(np.abs(np.asarray(res.residual)))),
        "max_constraint_residual_rel_alphaV": float(np.max(scale)),
        "peak_abs_Qc": np.abs(np.asarray(res.Q_c)).max(axis=0).tolist(),
        "min_norm_A": float(nA_all[j]),
        "t_min_norm_A": float(tA[j]),
        "min_norm_A_first_2s": float(nA_all[je]),
        "t_min_norm_A_first_2s": float(tA[je]),
        "min_singular_distance": float(dist[jd]),
        "t_min_singular_distance": float(tA[jd]),
        "singular_distance_definition": "|A|^2 / (2 a2 V), in [0, 1]; 0 on the manifold A = 0",
    }


def _run_nominal(px, case, args, out: Path):
    kw = dict(t1=args.t1, rtol=args.rtol, atol=args.atol, save_steps=True, progress=args.progress)
    res = px.simulate(case.p, case.controller, case.theta0, **kw)
    timed = px.simulate(case.p, case.controller, case.theta0, **{**kw, "progress": False})
    compile_s = max(res.wall_time_s - timed.wall_time_s, 0.0)
    a2 = float(case.controller.V.a2)
    summary = _summary_nominal(case, res, timed, compile_s, args, "Rodas5P", a2)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(
        out / "trajectory.npz", t=np.asarray(res.t), theta=np.asarray(res.theta),
        thetadot=np.asarray(res.thetadot), Qc=np.asarray(res.Q_c), V=np.asarray(res.V),
        norm_A=np.asarray(res.norm_A), lam=np.asarray(res.lam),
    )  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if not args.no_figures:
        from . import plots as pl

        tag = f"Case ({case.name})"
        pl.plot_angles(res.t, res.theta, f"{tag}: angles", out / "angles.png")
        pl.plot_errors(
            res.t, res.theta, case.theta_final, title=f"{tag}: errors", path=out / "errors.png"
        )
        pl.plot_lyapunov(
            res.t,
            res.V,
            float(case.controller.V.alpha),
            title=f"{tag}: V",
            path=out / "lyapunov.png",
        )
        pl.plot_torques(res.t, res.Q_c, f"{tag}: control torques", out / "torques.png")
        pl.plot_configuration(
            case.p, res.theta[-1], f"{tag}: final configuration", out / "final_configuration.png"
        )
        pl.plot_singular_manifold(
            res.t, res.norm_A, res.V, res.lam, res.Q_c, a2, res.t_steps, res.norm_A_steps,
            res.V_steps, title=f"{tag}: the singular manifold A = 0", path=out / "singular_manifold.png",
        )  # fmt: skip
        if not args.no_gif:
            pl.animate(case.p, res.t, res.theta, out / "swing_up.gif", fps=args.gif_fps, title=tag)
    return summary


def _run_uncertain(px, case, args, out: Path):
    kw = dict(t1=args.t1, rtol=args.rtol, atol=args.atol_uncertain, progress=args.progress)
    res = px.simulate_uncertain(case.p, case.p_actual, case.controller, case.smc, case.theta0, **kw)
    timed = px.simulate_uncertain(
        case.p, case.p_actual, case.controller, case.smc, case.theta0, **{**kw, "progress": False}
    )
    compile_s = max(res.wall_time_s - timed.wall_time_s, 0.0)
    e, edot = np.abs(np.asarray(res.e)), np.abs(np.asarray(res.edot))
    smc = case.smc
    bound_e, bound_edot = float(smc.bound_e), float(smc.bound_edot)
    beta_req = float(np.max(np.asarray(res.beta_required)))
    summary = {
        "case": case.name,
        "theta_final": case.theta_final,
        "t1": float(np.asarray(res.t)[-1]),
        "rtol": args.rtol,
        "atol": args.atol_uncertain,
        "solver": "Rodas5P",
        "success": bool(res.success),
        **{k: int(v) for k, v in timed.stats.items()},
        "wall_time_s": timed.wall_time_s,
        "compile_time_s": compile_s,
        "densities_actual": list(map(float, px.PAPER_ACTUAL_DENSITIES[: case.p.n])),
        "epsilon": float(smc.eps),
        "k": float(smc.k),
        "beta": float(smc.beta),
        "max_abs_e": e.max(axis=0).tolist(),
        "max_abs_edot": edot.max(axis=0).tolist(),
        "bound_e": bound_e,
        "bound_edot": bound_edot,
        "within_bounds": bool(e.max() <= bound_e and edot.max() <= bound_edot),
        "max_norm_s": float(np.linalg.norm(np.asarray(res.s), axis=1).max()),
        "beta_required": beta_req,
        "beta_margin": float(smc.beta) / beta_req if beta_req > 0 else float("inf"),
        "beta_guaranteed": bool(float(smc.beta) >= beta_req),
        "peak_abs_Qu": np.abs(np.asarray(res.Q_u)).max(axis=0).tolist(),
        "peak_abs_Qc": np.abs(np.asarray(res.Q_c)).max(axis=0).tolist(),
        "note": "beta_required is max over saved times of Eq. (53)'s right side",
    }
    out.mkdir(parents=True, exist_ok=True)
    np.savez(
        out / "trajectory.npz", t=np.asarray(res.t), theta=np.asarray(res.theta),
        thetadot=np.asarray(res.thetadot), theta_a=np.asarray(res.theta_a),
        thetadot_a=np.asarray(res.thetadot_a), e=np.asarray(res.e), edot=np.asarray(res.edot),
        Qc=np.asarray(res.Q_c), Qu=np.asarray(res.Q_u),
        V=np.asarray(res.V), V_a=np.asarray(res.V_a), beta_required=np.asarray(res.beta_required),
    )  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if not args.no_figures:
        from . import plots as pl

        tag = f"Case ({case.name}), actual system"
        pl.plot_angles(res.t, res.theta_a, f"{tag}: angles", out / "angles.png", sym=r"\theta_{a}")
        pl.plot_tracking(res.t, res.e, res.edot, bound_e, bound_edot, title=f"{tag}: tracking errors",
                         path=out / "tracking_errors.png")  # fmt: skip
        pl.plot_torques(
            res.t, res.Q_u, f"{tag}: additional torques", out / "torques_Qu.png", sym="Q^u"
        )
        pl.plot_lyapunov(res.t, res.V_a, float(case.controller.V.alpha), V_other=res.V,
                         title=f"{tag}: V of the actual system", path=out / "lyapunov.png")  # fmt: skip
    return summary


def _reproduce(args) -> int:
    import pendax as px

    cases = ["i", "ii", "iii"] if args.case == "all" else [args.case]
    out = Path(args.out)
    for name in cases:
        case = px.paper_case(name, start=args.start, delta=args.delta, guard=args.guard)
        t0 = time.perf_counter()
        print(f"[pendax] case ({name}): theta_f = {case.theta_final:.6f}, nominal ...", flush=True)
        s = _run_nominal(px, case, args, out / f"case_{name}")
        print(
            f"[pendax]   nominal: success={s['success']} steps={s['steps_accepted']}+{s['steps_rejected']} "
            f"rejected, run {s['wall_time_s']:.2f} s (compile {s['compile_time_s']:.1f} s), "
            f"max |V/V0e^-t - 1| = {s['max_rel_dev_V_from_exponential']:.2e}, "
            f"final max |e| = {max(s['final_abs_error']):.2e} rad  [{time.perf_counter() - t0:.1f} s]",
            flush=True,
        )
        if args.uncertain:
            t0 = time.perf_counter()
            print(f"[pendax] case ({name}): uncertain (coupled nominal + actual) ...", flush=True)
            u = _run_uncertain(px, case, args, out / f"case_{name}_uncertain")
            print(
                f"[pendax]   uncertain: success={u['success']} within_bounds={u['within_bounds']} "
                f"max|e_a| = {max(u['max_abs_e']):.2e} (bound {u['bound_e']:.0e}), "
                f"beta required {u['beta_required']:.1f} vs beta {u['beta']:.0e}, "
                f"run {u['wall_time_s']:.2f} s  [{time.perf_counter() - t0:.1f} s]",
                flush=True,
            )
    print(f"[pendax] results in {out.resolve()}")
    return 0


def _sweep(args) -> int:
    import pendax as px

    if args.samples <= 0:
        raise ValueError(f"--samples must be positive, got {args.samples}")
    case = px.paper_case(args.case)
    model = px.paper_uncertainty(case.p.n, args.halfwidth)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"[pendax] sweep: {args.samples} samples, case ({args.case}), density 7850 ± {args.halfwidth}"
          f" kg/m^3, seed {args.seed}, chunk {args.chunk}", flush=True)  # fmt: skip
    res = px.sweep(
        case.p, case.controller, case.smc, case.theta0, model, args.samples, args.seed,
        t1=args.t1, chunk_size=args.chunk, progress=not args.no_progress,
    )  # fmt: skip
    summary = {"case": args.case, "seed": args.seed, "t1": args.t1,
               "density_halfwidth": args.halfwidth, **res.summary()}  # fmt: skip
    np.savez(out / "sweep.npz", **{f"param_{k}": v for k, v in res.params.items()},
             **{k: v for k, v in res.stats.items()})  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if not args.no_figures:
        from . import plots as pl

        pl.plot_sweep(res, f"Case ({args.case})", out / "histograms.png")
        w = summary["worst_sample"]["index"]
        pa = case.p.with_densities(res.params["density"][w], px.PAPER_DENSITY)
        u = px.simulate_uncertain(case.p, pa, case.controller, case.smc, case.theta0, t1=args.t1)
        pl.plot_tracking(u.t, u.e, u.edot, res.bound_e, res.bound_edot,
                         title=f"worst sample #{w}: tracking errors", path=out / "worst_sample_tracking.png")  # fmt: skip
    print(f"[pendax] {summary['succeeded']}/{summary['samples']} succeeded, within bounds "
          f"{summary['within_bounds_fraction']:.1%}, beta required max {summary['beta_required_max']:.1f}, "
          f"{summary['samples_per_second']:.2f} samples/s on {summary['devices']} device(s); results in {out.resolve()}")  # fmt: skip
    return 0


def _tune(args) -> int:
    import pendax as px

    if args.steps <= 0:
        raise ValueError(f"--steps must be positive, got {args.steps}")
    summary = px.run_tuning_report(
        args.objective, args.steps, args.out, args.t1, case=args.case, optimizer=args.optimizer,
        lr=args.lr, n=args.n, eval_t1=args.eval_t1, samples=args.samples, free_alpha=args.free_alpha,
    )  # fmt: skip
    print(
        json.dumps({k: v for k, v in summary.items() if not isinstance(v, list | dict)}, indent=1)
    )
    print(f"[pendax] tuning report in {Path(args.out).resolve()}")
    return 0


def _info(args) -> int:
    import jax
    import jax.numpy as jnp

    import pendax as px

    p = px.paper_pendulum()
    th0 = px.static_equilibrium(p)
    z = jnp.zeros(p.n)
    print("pendax: the paper's 10-body L pendulum (Sect. 3.2)")
    print(f"  m = {float(p.m[0]):.4f} kg, J = {float(p.J[0]):.6f} kg m^2, l = {float(p.l[0]):.6f} m, "
          f"b l = {float(p.b[0] * p.l[0]):.6f} m, psi = {np.degrees(float(p.psi[0])):.4f} deg")  # fmt: skip
    print("  M(0) first row:", np.round(np.asarray(px.mass_matrix(p, z))[0], 4))
    print("  F(0):", np.round(np.asarray(px.gravity_forces(p, z)), 4))
    print("  static equilibrium theta (rad):", np.round(np.asarray(th0), 5))
    print(f"  energy at rest at the equilibrium: {float(px.energy(p, th0, z)):.6f} J")
    print(f"  devices: {jax.devices()}, x64: {jax.config.jax_enable_x64}")
    return 0


def _positive(x: str) -> float:
    v = float(x)
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be positive, got {x}")
    return v


def _nonneg(x: str) -> float:
    v = float(x)
    if not (np.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be non-negative, got {x}")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="pendax", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reproduce", help="reproduce Sect. 3.2 (and with --uncertain Sect. 4.2)")
    r.add_argument("--case", choices=["i", "ii", "iii", "all"], default="i")
    r.add_argument(
        "--uncertain", action="store_true", help="also the uncertain system of Sect. 4.2"
    )
    r.add_argument("--out", default="results")
    r.add_argument("--t1", type=_positive, default=25.0, help="final time (s), default 25")
    r.add_argument("--rtol", type=_positive, default=1e-7)
    r.add_argument("--atol", type=_positive, default=1e-9, help="nominal atol (paper: 1e-9)")
    r.add_argument(
        "--atol-uncertain", type=_positive, default=1e-10, help="coupled atol (paper: 1e-10)"
    )
    r.add_argument("--delta", type=_nonneg, default=None, help="A = 0 guard of the controller")
    r.add_argument(
        "--guard",
        choices=GUARDS,
        default="tikhonov",
        help="how the A = 0 layer is treated: Tikhonov (default) or exact (A θ̈ = b kept to "
        "round-off; more steps)",
    )
    r.add_argument("--start", choices=["equilibrium", "zero"], default="equilibrium")
    r.add_argument("--no-figures", action="store_true")
    r.add_argument("--no-gif", action="store_true")
    r.add_argument("--gif-fps", type=int, default=8)
    r.add_argument("--progress", action="store_true", help="diffrax progress bar")
    r.set_defaults(func=_reproduce)
    w = sub.add_parser(
        "sweep", help="Monte-Carlo sweep over uncertain densities (Sect. 4.2 at scale)"
    )
    w.add_argument("--samples", type=int, default=1000)
    w.add_argument("--seed", type=int, default=0)
    w.add_argument("--case", choices=["i", "ii", "iii"], default="i")
    w.add_argument("--out", default="results/sweep")
    w.add_argument("--t1", type=_positive, default=25.0)
    w.add_argument("--halfwidth", type=_positive, default=150.0, help="density ± (kg/m^3)")
    w.add_argument("--chunk", type=int, default=64, help="samples per device per chunk")
    w.add_argument("--no-figures", action="store_true")
    w.add_argument("--no-progress", action="store_true")
    w.set_defaults(func=_sweep)
    t = sub.add_parser(
        "tune", help="tune a1, a2, a12 (and k) by gradient descent through the solves"
    )
    t.add_argument("--objective", default="effort",
                   help="effort | peak | settle | terminal | singular | robust | 'term=w,term=w,...'")  # fmt: skip
    t.add_argument("--steps", type=int, default=20)
    t.add_argument("--out", default="results/tune")
    t.add_argument("--t1", type=_positive, default=3.0, help="horizon tuned over (s)")
    t.add_argument(
        "--eval-t1", type=_positive, default=None, help="horizon of the before/after check"
    )
    t.add_argument("--case", choices=["i", "ii", "iii"], default="i")
    t.add_argument("--optimizer", choices=["adam", "lbfgs"], default="adam")
    t.add_argument("--lr", type=_positive, default=None)
    t.add_argument("--n", type=int, default=10)
    t.add_argument(
        "--samples", type=int, default=0, help="robust tuning over S sampled actual systems"
    )
    t.add_argument("--free-alpha", action="store_true")
    t.set_defaults(func=_tune)
    i = sub.add_parser("info", help="print the paper system's parameters, M and F at rest")
    i.set_defaults(func=_info)
    return ap


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, RuntimeError) as err:
        print(f"pendax: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
