"""`pendax reproduce`: the paper's runs of Sects. 3.2 and 4.2 as the command writes them — each
case solved (compile + solve, then a timed solve), its `summary.json`, `trajectory.npz` and
figures. The command line (`pendax._cli`) checks the options and the folder first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._cache import program_counts
from ._outputs import run_metadata, write_atomic, write_json

NOMINAL_UNITS = {
    "t": "s", "theta": "rad", "thetadot": "rad/s", "Qc": "N m", "V": "V of Eq. (35) (J-like)",
    "norm_A": "|dV/dthetadot|", "lam": "lambda of Eq. (36)", "wall_time_s": "s",
    "peak_abs_Qc": "N m", "max_abs_error_20_25": "rad", "final_abs_error": "rad",
}  # fmt: skip
UNCERTAIN_UNITS = {
    "t": "s", "theta, theta_a, e": "rad", "thetadot, thetadot_a, edot": "rad/s",
    "Qc, Qu, peak_abs_Qc, peak_abs_Qu": "N m", "epsilon": "rad/s", "k": "1/s",
    "beta": "N m (Eq. 44)", "densities_actual": "kg/m^3", "wall_time_s": "s",
}  # fmt: skip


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
    order = np.argsort(tA, kind="stable")
    reached = order[dist[order] <= 1e-6]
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
        "t_reach_manifold": float(tA[reached[0]]) if reached.size else None,
        "singular_distance_definition": "|A|^2 / (2 a2 V), in [0, 1]; 0 on the manifold A = 0",
    }


def _write_run(out: Path, root: Path, summary: dict, arrays: dict) -> None:
    """`trajectory.npz` and `summary.json` of one run, atomically."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    write_atomic(out / "trajectory.npz", lambda tmp: np.savez(tmp, **arrays), root)
    write_json(out / "summary.json", summary, root)


def _figure_writer(out: Path, root: Path):
    """`fig(name, plot, *args, **kw)`: `plot(*args, **kw, path=tmp)` written atomically."""
    return lambda name, f, *a, **k: write_atomic(out / name, lambda tmp: f(*a, **k, path=tmp), root)


def _timed_runs(run, args, log, what):
    """`run(progress)` once with diffrax's progress meter if asked, then compiled + solved and
    solved again for the timing (same flags, so the timed run never recompiles)."""
    if args.progress:
        log(f"{what}: solve with diffrax's progress meter")
        run(True)
    log(f"{what}: compile + solve")
    res = run(False)
    log(f"{what}: solve again, timed")
    timed = run(False)
    return res, timed, max(res.wall_time_s - timed.wall_time_s, 0.0)


def run_nominal(px, case, args, out: Path, root: Path, log):
    before = program_counts()
    kw = dict(t1=args.t1, rtol=args.rtol, atol=args.atol, save_steps=True)
    tag = f"case ({case.name}) nominal"
    res, timed, compile_s = _timed_runs(
        lambda pr: px.simulate(case.p, case.controller, case.theta0, progress=pr, **kw), args,
        log, tag,
    )  # fmt: skip
    a2 = float(case.controller.V.a2)
    summary = _summary_nominal(case, res, timed, compile_s, args, "Rodas5P", a2)
    summary["meta"] = {**run_metadata(NOMINAL_UNITS, args.command_line),
                       "program_cache": program_counts(before)}  # fmt: skip
    arrays = dict(
        t=res.t, theta=res.theta, thetadot=res.thetadot, Qc=res.Q_c, V=res.V, norm_A=res.norm_A,
        lam=res.lam,
    )  # fmt: skip
    _write_run(out, root, summary, arrays)
    if not args.no_figures:
        from . import plots as pl

        log(f"{tag}: figures")
        tag = f"Case ({case.name})"
        fig = _figure_writer(out, root)
        fig("angles.png", pl.plot_angles, res.t, res.theta, f"{tag}: angles")
        fig(
            "errors.png", pl.plot_errors, res.t, res.theta, case.theta_final, title=f"{tag}: errors"
        )
        fig("lyapunov.png", pl.plot_lyapunov, res.t, res.V, float(case.controller.V.alpha),
            title=f"{tag}: V")  # fmt: skip
        fig("torques.png", pl.plot_torques, res.t, res.Q_c, f"{tag}: control torques")
        fig("final_configuration.png", pl.plot_configuration, case.p, res.theta[-1],
            f"{tag}: final configuration")  # fmt: skip
        fig("singular_manifold.png", pl.plot_singular_manifold, res.t, res.norm_A, res.V, res.lam,
            res.Q_c, a2, res.t_steps, res.norm_A_steps, res.V_steps,
            title=f"{tag}: the singular manifold A = 0")  # fmt: skip
        if not args.no_gif:
            log(f"case ({case.name}) nominal: GIF")
            fig("swing_up.gif", pl.animate, case.p, res.t, res.theta, fps=args.gif_fps, title=tag)
    return summary


def run_uncertain(px, case, args, out: Path, root: Path, log):
    before = program_counts()
    kw = dict(t1=args.t1, rtol=args.rtol, atol=args.atol_uncertain)
    res, timed, compile_s = _timed_runs(
        lambda pr: px.simulate_uncertain(
            case.p, case.p_actual, case.controller, case.smc, case.theta0, progress=pr, **kw
        ),
        args, log, f"case ({case.name}) uncertain",
    )  # fmt: skip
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
        "densities_actual": (np.asarray(case.p_actual.m / case.p.m) * px.PAPER_DENSITY).tolist(),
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
    summary["meta"] = {**run_metadata(UNCERTAIN_UNITS, args.command_line),
                       "program_cache": program_counts(before)}  # fmt: skip
    arrays = dict(
        t=res.t, theta=res.theta, thetadot=res.thetadot, theta_a=res.theta_a,
        thetadot_a=res.thetadot_a, e=res.e, edot=res.edot, Qc=res.Q_c, Qu=res.Q_u, V=res.V,
        V_a=res.V_a, beta_required=res.beta_required,
    )  # fmt: skip
    _write_run(out, root, summary, arrays)
    if not args.no_figures:
        from . import plots as pl

        log(f"case ({case.name}) uncertain: figures")
        tag = f"Case ({case.name}), actual system"
        fig = _figure_writer(out, root)
        fig("angles.png", pl.plot_angles, res.t, res.theta_a, f"{tag}: angles", sym=r"\theta_{a}")
        fig("tracking_errors.png", pl.plot_tracking, res.t, res.e, res.edot, bound_e, bound_edot,
            title=f"{tag}: tracking errors")  # fmt: skip
        fig("torques_Qu.png", pl.plot_torques, res.t, res.Q_u, f"{tag}: additional torques",
            sym="Q^u")  # fmt: skip
        fig("lyapunov.png", pl.plot_lyapunov, res.t, res.V_a, float(case.controller.V.alpha),
            V_other=res.V, title=f"{tag}: V of the actual system")  # fmt: skip
    return summary
