r"""`pendax tune`'s report: tune for a named objective, evaluate the paper's and the tuned gains
with full-accuracy runs, and write `history.json`, `summary.json` and `before_after.png`."""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from ._objectives import (
    OBJECTIVE_TERMS,
    UNCERTAIN_TERMS,
    TuningProblem,
    make_problem,
    problem_controllers,
)
from ._outputs import run_metadata, write_atomic, write_json
from ._paper import paper_case
from ._simulate import simulate, simulate_uncertain
from ._tuning import tune

__all__ = ["PRESETS", "parse_objective", "run_tuning_report"]

PRESETS = {
    "effort": ({"effort": 1.0, "terminal": 1.0}, ("a1", "a12"), False),
    "peak": ({"peak": 1.0, "terminal": 1.0}, ("a1", "a12"), False),
    "settle": ({"settle": 1.0}, ("a1", "a12"), False),
    "terminal": ({"terminal": 1.0}, ("a1", "a12"), False),
    "singular": ({"singular": 1.0, "terminal": 0.3}, ("a12",), False),
    "robust": ({"track": 1.0, "Qu": 1.0}, ("k",), True),
}
"""`run_tuning_report`'s named objectives: (weights, tuned gains, uncertain)."""

_PRESET_LR = {"singular": 0.3, "robust": 0.3}


def parse_objective(objective: str) -> tuple[dict, tuple, bool]:
    """`(weights, tuned gains, uncertain)` of a preset name or a "term=weight,..." string."""
    if objective in PRESETS:
        return PRESETS[objective]
    weights = {}
    for part in objective.split(","):
        if "=" in part:
            k, v = part.split("=", 1)
            weights[k.strip()] = float(v)
        elif part.strip():
            weights[part.strip()] = 1.0
    for k in weights:
        if k not in OBJECTIVE_TERMS:
            raise ValueError(
                f"objective: unknown term {k!r}; use a preset {sorted(PRESETS)} or "
                f"'term=weight,...' with terms {OBJECTIVE_TERMS}."
            )
    unc = any(k in UNCERTAIN_TERMS for k in weights)
    return weights, (("k",) if unc else ("a1", "a12")), unc


def _evaluate(prob: TuningProblem, p_actual, t1, gains, uncertain):
    """Full-accuracy run (pendax.simulate*) for the summary: time, steps, peaks, min r."""
    ctrl, smc = problem_controllers({k: jnp.asarray(v) for k, v in gains.items()}, prob)
    if uncertain:
        run = lambda: simulate_uncertain(
            prob.p, p_actual, ctrl, smc, prob.theta0, t1=t1, throw=False
        )
    else:
        run = lambda: simulate(prob.p, ctrl, prob.theta0, t1=t1, save_steps=True, throw=False)
    run()  # compile
    res = run()
    out = dict(
        success=bool(res.success),
        solve_time_s=float(res.wall_time_s),
        steps=int(res.stats["steps"]),
        peak_torque=float(jnp.max(jnp.abs(res.Q_c))),
        V_final_over_V0=float(res.V[-1] / res.V[0]),
        terminal_error=float(jnp.linalg.norm(res.theta[-1] - prob.theta_f)),
    )
    if uncertain:
        out["peak_Qu"] = float(jnp.max(jnp.abs(res.Q_u)))
        out["max_tracking_error"] = float(jnp.max(jnp.abs(res.e)))
        r = res.norm_A**2 / (2 * gains["a2"] * res.V)
    else:
        r = res.norm_A_steps**2 / (2 * gains["a2"] * res.V_steps)
    out["min_distance_A0"] = float(jnp.min(r))
    return out, res


def run_tuning_report(
    objective: str,
    steps: int,
    out_dir: str,
    t1: float,
    case: str = "i",
    optimizer: str = "adam",
    lr: float | None = None,
    *,
    n: int = 10,
    eval_t1: float | None = None,
    samples: int = 0,
    free_alpha: bool = False,
    names: Sequence[str] | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    progress: bool = True,
    problem: TuningProblem | None = None,
    **tune_kwargs,
) -> dict:
    """Tune for `objective` over [0, `t1`] and write `history.json`, `summary.json` and
    `before_after.png` (V, torques and errors with the paper's vs the tuned gains) to `out_dir`.

    `objective`: a preset in `PRESETS` ("effort", "peak", "settle", "terminal", "singular",
    "robust") or "term=weight,..." over `OBJECTIVE_TERMS` (normalised by the initial values).
    Uncertain objectives ("robust", "track", "Qu") tune `k` on the tracking error of the actual
    system against the nominal run (`make_problem(uncertain=True)`), over a batch of `samples`
    random actual systems when `samples > 0`. The before/after comparison is run with
    `pendax.simulate` / `simulate_uncertain` over `eval_t1` (default `t1`). `lr` defaults to
    the preset's (0.05; 0.3 for "singular" and "robust"); `rtol`/`atol` (the nominal tuning
    solve's, default `TUNE_RTOL`/`TUNE_ATOL`) and `**tune_kwargs` (e.g. `bounds`, `extra`,
    `ftol`) go to `make_problem` / `tune`. Returns the summary dict.

    `problem` (a `make_problem` of one's own pendulum, start, target, controller or
    uncertainty) replaces the paper's `case` and `n` (and `samples`, `rtol`, `atol`, which it
    already holds); an uncertain objective needs it built with `uncertain=True`. Its before/after
    runs use its own pendulum, start and target; a robust problem's, its first actual pendulum.
    """
    weights, default_names, uncertain = parse_objective(objective)
    if lr is None:
        lr = _PRESET_LR.get(objective, 0.05)
    names = tuple(names) if names is not None else default_names
    if free_alpha and "alpha" not in names:
        names = names + ("alpha",)
    if problem is None:
        prob = make_problem(case, n, t1, uncertain=uncertain, samples=samples, rtol=rtol,
                            atol=atol)  # fmt: skip
        pc = paper_case(case, n=n)
        p_actual = pc.p_actual  # the paper's densities, as in Sect. 4.2
        theta_final, label = pc.theta_final, case
    else:
        if not isinstance(problem, TuningProblem):
            raise ValueError(f"problem: must be a TuningProblem (from make_problem), got "
                             f"{type(problem).__name__}.")  # fmt: skip
        if uncertain != problem.uncertain:
            need = "uncertain=True" if uncertain else "uncertain=False (the default)"
            raise ValueError(
                f"problem: the objective {objective!r} is {'un' if not uncertain else ''}"
                f"certain{'' if uncertain else ' (nominal)'}; build the problem with "
                f"make_problem(..., {need})."
            )
        prob, t1, n, label = problem, float(problem.t1), problem.p.n, "own"
        p_actual = problem.p_actual
        if problem.batched:
            p_actual = jax.tree_util.tree_map(lambda x: x[0], p_actual)
        theta_final = problem.theta_f
    res = tune(
        prob, weights, names=names, free_alpha=free_alpha, steps=steps, optimizer=optimizer,
        lr=lr, progress=progress, **tune_kwargs,
    )  # fmt: skip
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, "history.json"), res.history)
    T = float(eval_t1 or t1)
    before, rb = _evaluate(prob, p_actual, T, res.initial_gains, uncertain)
    after, ra = _evaluate(prob, p_actual, T, res.gains, uncertain)
    summary = dict(
        objective=objective, weights=weights, tuned=list(names), case=label, n=n, t1=t1,
        eval_t1=T, optimizer=optimizer, lr=lr, iterations=res.iterations,
        stop_reason=res.stop_reason, initial_gains=res.initial_gains, final_gains=res.gains,
        objective_before=res.initial_objective, objective_after=res.objective,
        terms_before=res.initial_terms, terms_after=res.terms, scales=res.scales,
        before=before, after=after,
        solve_time_before_s=before["solve_time_s"], solve_time_after_s=after["solve_time_s"],
        steps_before=before["steps"], steps_after=after["steps"],
        peak_torque_before=before["peak_torque"], peak_torque_after=after["peak_torque"],
        min_distance_A0_before=before["min_distance_A0"],
        min_distance_A0_after=after["min_distance_A0"],
    )  # fmt: skip
    summary["meta"] = run_metadata({"t1, eval_t1, solve_time_*_s": "s", "peak_torque_*": "N m"})
    write_json(os.path.join(out_dir, "summary.json"), summary)
    from . import plots

    write_atomic(
        os.path.join(out_dir, "before_after.png"),
        lambda tmp: plots.plot_before_after(rb, ra, res, uncertain, tmp, theta_final),
    )
    return summary
