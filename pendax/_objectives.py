r"""Differentiable tuning objectives: the closed-loop runs and the terms computed from them.

The gains (`pendax._gains`) are those of the quadratic Lyapunov function (Eq. 35, corrected cross term),
$a_1, a_2, a_{12}$ and the decay rate $\alpha$ (tied to $2a_{12}/a_2$ by default), and of the
sliding-mode add-on (Eqs. 40, 44), $k, \varepsilon, \beta$. Every objective below is a
differentiable function of the gains through an implicit (Rosenbrock, `Rodas5P`) solve of the
closed loop over a horizon $[0, T]$.

**Objectives** (`OBJECTIVE_TERMS`; an objective is a weighted sum of terms, optionally each
divided by its value at the initial gains, `normalize=True`):

- `"effort"`: $\int_0^T \|Q^C\|^2\,dt$ (the nominal control effort);
- `"peak"`: the smooth maximum $\frac1\kappa\log\sum_{j,i} e^{\kappa|Q^C_i(t_j)|}$ over the saved
  grid $t_j$ and the bodies $i$ (an upper bound of $\max|Q^C|$, within $\log(N)/\kappa$;
  `kappa_peak`, 1/(N m), default 1);
- `"settle"`: $\int_0^T t\,V\,dt$ (time-weighted Lyapunov value: rewards early convergence);
- `"terminal"`: $\|\theta(T) - \theta^{final}\|^2$;
- `"singular"`: $-\operatorname{softmin}_\kappa r(t_j)$ with
  $r = |A|^2/(2a_2V) = 1 - c|e|^2/(2a_2V) \in [0, 1]$, the scale-free distance from the
  singular manifold $A = 0$ (docs/paper-notes.md, 'The singular manifold': $a_2V = \frac12|A|^2 + \frac12c|e|^2$), and
  $\operatorname{softmin}_\kappa r = -\frac1\kappa\log\frac1N\sum_j e^{-\kappa r(t_j)}$
  (`kappa_singular`, default 50). The mean inside the log makes it also count *how long* the
  run stays near $A = 0$, which gives a useful gradient even while the run slides along it;
- uncertain system only (`uncertain=True`): `"track"` $\int_0^T\|e_a\|^2dt$ and
  `"Qu"` $\int_0^T\|Q^u\|^2dt$ (Eqs. 39, 44), from the tracking error of the actual
  pendulum against the nominal run (`TrackingErrorLoop`; the nominal terms come from the
  nominal solve alone);
- any user function `extra(traj, gains) -> scalar` of the `Trajectory` and the gains dict
  (added to the weighted sum; it must be JAX-traceable).

The integrals are running integrals in the state (exact to the solver's tolerance, not
quadratures); the smooth max/min use the saved grid (`n_save` points, default 301).

**Gradients** go through the solver's frozen steps ("discretise then optimise"; the step
choice is not differentiated, as in diffrax), which both solves round to `TUNE_STEP_LEVELS`
sizes per octave so that every route of a gradient takes the same ones. Reverse mode uses
`diffrax.RecursiveCheckpointAdjoint` (one system: one checkpoint per step up to 4,096,
`checkpoints=`; a batch: diffrax's logarithmic default), with any diffrax solver
(`BacksolveAdjoint` would integrate an adjoint ODE backwards through the stiff, nearly singular
loop: inexact and unstable here); `mode="forward"` uses `diffrax.ForwardMode`, one tangent
per tuned gain.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._cache import cached_program
from ._closed_loop import ERROR_DT0, NominalLoop, TrackingErrorLoop, solve_loop
from ._control import DEFAULT_DELTA, LyapunovController, exportable
from ._equilibrium import static_equilibrium
from ._gains import GAIN_NAMES, GainMap, controllers
from ._lyapunov import QuadraticLyapunov
from ._paper import PAPER_CASES, paper_case
from ._pendulum import Pendulum
from ._simulate import _check_approach_limit, _check_controller, _state_vector
from ._solver.quantized import check_levels
from ._uncertainty import UncertaintyModel, sample_actual_pendulums

__all__ = [
    "OBJECTIVE_TERMS",
    "UNCERTAIN_TERMS",
    "TuningProblem",
    "Trajectory",
    "make_problem",
    "start_gains",
    "trajectory",
    "objective_terms",
    "check_weights",
    "make_objective",
    "value_and_grad",
]

OBJECTIVE_TERMS = ("effort", "peak", "settle", "terminal", "singular", "track", "Qu")
"""The built-in objective terms (module docstring)."""

UNCERTAIN_TERMS = ("track", "Qu")

TUNE_RTOL, TUNE_ATOL = 1e-9, 1e-11  # the nominal tuning solve's, with TUNE_APPROACH_LIMIT
TUNE_APPROACH_LIMIT = 0.03
"""The nominal tuning solve's limit on the change of `NominalLoop.approach`, log(rho^2 + w^2),
over one step (`solve_loop(approach_limit=...)`): as the loop approaches A = 0 (Jacobian ~
1/|A|) error control alone leaves the derivative through the steps unresolved."""
TUNE_STEP_LEVELS = 8
"""The tuner's solves round each step down to one of 8 sizes per octave (`QuantizedSteps`):
every route of a gradient (jit or not, reverse or forward) then takes the same steps, where
round-off had moved them and the gradients 1e-6 apart (docs/tuning.md)."""

TUNE_ERROR_RTOL, TUNE_ERROR_ATOL = 1e-10, 1e-20
"""An uncertain tuning problem's default tolerances for the tracking error (`TrackingErrorLoop`):
it is ~1e-10 rad and resolved relatively (atol far below it); at rtol 1e-9 its gradient moved
with the steps (the routes 5.4e-8 apart), at 1e-10 the routes agree to 1.4e-10 (docs/tuning.md)."""


class TuningProblem(eqx.Module):
    """What is solved for each gain value: the nominal pendulum `p`, the actual one(s)
    `p_actual` (uncertain only; a batch of pendulums with a leading axis for robust tuning, see
    `sample_actual_pendulums`), the start `theta0` at rest, the target `theta_f`, the horizon
    `t1`, the save grid `ts`, the A = 0 guard `delta`, the nominal solve's `rtol`, `atol` and
    `approach_limit`, the tracking error's `error_rtol`, `error_atol` (uncertain), the
    `step_levels` of both solves, `max_steps`, the first step `dt0`, the gradient `mode`
    ("reverse" or "forward"), for reverse mode the number of step-loop `checkpoints` (None:
    diffrax's default), and the `controller` template (None: `LyapunovController(V,
    delta=delta)`, the paper's; else a user's `LyapunovController` whose weight `N`, `guard`,
    `method` and sliding band are kept and whose quadratic V (Eq. 35) and `delta` are replaced
    by the tuned gains, `theta_f` and `delta` in each solve)."""

    p: Pendulum
    p_actual: Pendulum | None
    theta0: Float[Array, " n"]
    theta_f: Float[Array, " n"]
    ts: Float[Array, " T"]
    delta: Float[Array, ""]
    t1: Float[Array, ""]
    rtol: Float[Array, ""]
    atol: Float[Array, ""]
    error_rtol: Float[Array, ""]
    error_atol: Float[Array, ""]
    dt0: Float[Array, ""]
    approach_limit: Float[Array, ""]
    uncertain: bool = eqx.field(static=True)
    batched: bool = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    kappa_peak: float = eqx.field(static=True)
    kappa_singular: float = eqx.field(static=True)
    checkpoints: int | None = eqx.field(static=True, default=None)
    controller: LyapunovController | None = None
    step_levels: int | None = eqx.field(static=True, default=TUNE_STEP_LEVELS)


def make_problem(
    case: str = "i",
    n: int | None = None,
    t1: float = 2.0,
    *,
    p: Pendulum | None = None,
    theta0: Float[ArrayLike, " n"] | None = None,
    theta_f: Float[ArrayLike, " n"] | float | None = None,
    controller: LyapunovController | None = None,
    uncertainty: UncertaintyModel | None = None,
    uncertain: bool = False,
    p_actual: Pendulum | None = None,
    samples: int = 0,
    seed: int = 0,
    n_save: int = 301,
    rtol: float | None = None,
    atol: float | None = None,
    error_rtol: float | None = None,
    error_atol: float | None = None,
    max_steps: int = 20_000,
    dt0: float | None = None,
    approach_limit: float | None = None,
    step_levels: int | None = TUNE_STEP_LEVELS,
    delta: float | None = None,
    mode: str = "reverse",
    kappa_peak: float = 1.0,
    kappa_singular: float = 50.0,
    checkpoints: int | None | str = "auto",
) -> TuningProblem:
    """A `TuningProblem` over [0, `t1`]: the paper's case `case` with `n` bodies, or any
    pendulum, start, target, controller and uncertainty of one's own.

    The paper's cases are the shortcut: `make_problem("i", 10, 2.0)` is case (i) of Sect. 3.2
    (the L-body pendulum, its equilibrium start, θf = π). Each of the following replaces one
    part of it; what is not given comes from `case`:

    - `p`: the nominal `Pendulum` (default `paper_pendulum(n)`); `n` defaults to 10, or to
      `p.n` (and must equal it);
    - `theta0`: the start, at rest, `(n,)` (default the static equilibrium of `p`, as in the
      paper);
    - `theta_f`: the target, a scalar for every body or `(n,)` (default `controller.V.theta_f`,
      else the case's angle, `PAPER_CASES`);
    - `controller`: a `LyapunovController` with a `QuadraticLyapunov` V (the gains tuned are
      Eq. 35's): its `N`, `guard`, `method` and sliding band are kept, its `delta` is the
      default `delta`, and its a1, a2, a12 are where `tune` starts (`start_gains`);
    - `uncertainty`: an `UncertaintyModel` for robust tuning (`uncertain=True, samples > 0`:
      `samples` actual pendulums drawn around `p` with `PRNGKey(seed)`); default the paper's
      densities (7850 ± 150 kg/m³), which only the paper's pendulum may use.

    `uncertain=True` adds the actual system (Eqs. 46–47): the paper's actual densities (the
    paper's pendulum only), or `p_actual`, or (`samples > 0`) a batch of `samples` draws (robust
    tuning: the objective is the batch mean). The nominal loop is solved once, with dense
    output, then each actual pendulum's tracking error against it (`TrackingErrorLoop`, the
    sweeps' form): the nominal terms are those of the nominal problem and the error keeps its
    ~1e-10 digits. Tolerances: `rtol`/`atol` of the nominal solve (default `TUNE_RTOL`/
    `TUNE_ATOL`, 1e-9/1e-11) and `approach_limit`, the most its log-distance from A = 0 may
    change over a step (default `TUNE_APPROACH_LIMIT`, 0.03; inf: no limit; `solve_loop`);
    `error_rtol`/`error_atol` of the tracking error (default `TUNE_ERROR_RTOL`/
    `TUNE_ERROR_ATOL`, 1e-10/1e-20). `step_levels`: both solves round their steps down to one
    of this many sizes per octave (default `TUNE_STEP_LEVELS`, 8; None: the error control's
    own steps), so that every route of a gradient takes the same steps. `checkpoints`
    (reverse mode): `"auto"` (one per step up to 4,096 for a single system, diffrax's
    logarithmic default for a batch), an integer, or None (diffrax's default). Bad input is a
    `ValueError` naming the argument, before any compute.
    """
    if mode not in ("reverse", "forward"):
        raise ValueError(f"mode: must be 'reverse' or 'forward', got {mode!r}.")
    if not (np.isfinite(t1) and t1 > 0):
        raise ValueError(f"t1: must be positive, got {t1}.")
    for name, v in (("rtol", rtol), ("atol", atol), ("error_rtol", error_rtol),
                    ("error_atol", error_atol)):  # fmt: skip
        if v is not None and not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be positive, got {v}.")
    _check_approach_limit(approach_limit)
    check_levels(step_levels, "step_levels")
    if case not in PAPER_CASES:
        raise ValueError(f"case: must be one of {sorted(PAPER_CASES)}, got {case!r}.")
    if p is not None and not isinstance(p, Pendulum):
        raise ValueError(f"p: must be a Pendulum, got {type(p).__name__}.")
    if p is not None and n is not None and n != p.n:
        raise ValueError(f"n: {n} bodies, but the pendulum p has n = {p.n}.")
    n = (10 if n is None else n) if p is None else p.n
    pc = paper_case(case, n=n) if p is None else None
    p = pc.p if p is None else p
    if controller is not None:
        _check_controller(p, controller)
        if not isinstance(controller.V, QuadraticLyapunov):
            raise ValueError(
                "controller: the tuner tunes the gains (a1, a2, a12, alpha) of Eq. 35's V, so "
                f"controller.V must be a QuadraticLyapunov, got {type(controller.V).__name__}."
            )
    own = None if controller is None else controller.V.theta_f  # the controller's target
    if theta_f is None:
        theta_f = PAPER_CASES[case] if own is None else own
    theta_f = jnp.asarray(theta_f, jnp.float64)
    theta_f = _state_vector("theta_f", jnp.full((n,), theta_f) if theta_f.ndim == 0 else theta_f, n)
    if own is not None and not np.array_equal(np.broadcast_to(own, (n,)), np.asarray(theta_f)):
        raise ValueError(
            f"theta_f: {np.asarray(theta_f)} differs from the controller's target "
            f"controller.V.theta_f = {np.asarray(own)}; give one of them."
        )
    theta0 = _state_vector(
        "theta0", theta0, n, pc.theta0 if pc is not None else static_equilibrium(p)
    )
    if np.array_equal(np.asarray(theta0), np.asarray(theta_f)):
        raise ValueError("theta0: equals the target theta_f (V = 0 at the start: no control).")
    if uncertainty is not None and not isinstance(uncertainty, UncertaintyModel):
        raise ValueError(f"uncertainty: an UncertaintyModel, not {type(uncertainty).__name__}.")
    if uncertainty is not None and uncertainty.draws_start:
        raise ValueError(
            "uncertainty: robust tuning draws the actual pendulums' parameters, each started on "
            "the nominal start; a drawn start (theta0, thetadot0) is for sweeps."
        )
    if uncertainty is not None and not (uncertain and samples > 0):
        raise ValueError(
            "uncertainty: draws the actual pendulums of robust tuning, so it needs "
            f"uncertain=True and samples > 0 (got uncertain={uncertain}, samples={samples})."
        )
    batched = False
    if uncertain:
        if samples > 0:
            if uncertainty is not None:
                p_actual = uncertainty.sample(jax.random.PRNGKey(seed), p, samples)[1]
            elif pc is not None:
                p_actual = sample_actual_pendulums(n, samples, seed)
            else:
                raise ValueError(
                    "uncertainty: robust tuning (samples > 0) of a pendulum of one's own needs "
                    "an UncertaintyModel to draw its actual pendulums from (the default, the "
                    "paper's densities, is for the paper's L-bodies)."
                )
            batched = True
        elif p_actual is None:
            if pc is None:
                raise ValueError(
                    "p_actual: an uncertain problem for a pendulum of one's own needs the "
                    "actual pendulum p_actual, or uncertainty= with samples > 0."
                )
            p_actual = pc.p_actual
        elif not isinstance(p_actual, Pendulum) or p_actual.n != n:
            got = p_actual.n if isinstance(p_actual, Pendulum) else type(p_actual).__name__
            raise ValueError(f"p_actual: must be a Pendulum of n = {n} bodies, got {got}.")
    else:
        p_actual = None
    if delta is None:  # the controller's guard; with none, the default one's (as the paper's)
        delta = DEFAULT_DELTA if controller is None else controller.delta
    f64 = lambda x: jnp.asarray(x, jnp.float64)  # traced: a new t1 or tolerance, no recompile
    return TuningProblem(
        p=p, p_actual=p_actual, theta0=theta0, theta_f=theta_f, ts=jnp.linspace(0.0, t1, n_save),
        delta=f64(delta), t1=f64(t1), rtol=f64(TUNE_RTOL if rtol is None else rtol),
        atol=f64(TUNE_ATOL if atol is None else atol),
        error_rtol=f64(TUNE_ERROR_RTOL if error_rtol is None else error_rtol),
        error_atol=f64(TUNE_ERROR_ATOL if error_atol is None else error_atol),
        dt0=f64(1e-4 if dt0 is None else dt0),
        approach_limit=f64(TUNE_APPROACH_LIMIT if approach_limit is None else approach_limit),
        uncertain=bool(uncertain), batched=batched, max_steps=int(max_steps), mode=mode,
        kappa_peak=float(kappa_peak), kappa_singular=float(kappa_singular),
        checkpoints=_checkpoints(checkpoints, batched, max_steps), controller=controller,
        step_levels=step_levels,
    )  # fmt: skip


def start_gains(problem: TuningProblem) -> dict[str, float]:
    """Where `tune` starts by default: the a1, a2, a12 of the problem's `controller` (its
    alpha is tied unless `init_gains` names one); {} for the paper's shortcut (the paper's
    gains)."""
    if problem.controller is None:
        return {}
    V = problem.controller.V
    return {k: float(getattr(V, k)) for k in ("a1", "a2", "a12")}


def _checkpoints(checkpoints, batched: bool, max_steps: int) -> int | None:
    """ "auto": one checkpoint per step up to 4,096 for a single system (a few kB each: the
    backward pass then recomputes every step once instead of O(log n) times), diffrax's
    logarithmic default for a batch (memory × samples)."""
    if checkpoints == "auto":
        return None if batched else min(int(max_steps), 4096)
    ok = checkpoints is None or (isinstance(checkpoints, (int, np.integer))
                                 and not isinstance(checkpoints, bool) and checkpoints >= 1)  # fmt: skip
    if not ok:
        raise ValueError(
            f"checkpoints: must be a positive integer, None or 'auto', got {checkpoints!r}."
        )
    return None if checkpoints is None else int(checkpoints)


class Trajectory(eqx.Module):
    """A differentiable run: `ts`; nominal `theta`, `thetadot` `(T, n)`, `Q_c`, `V`, `r`
    ($|A|^2/(2a_2V)$); uncertain runs also `e` ($\\theta_a - \\theta$), `edot`, `Q_u`; `integrals`
    (dict: `effort`, `settle`[, `track`, `Qu`] over [0, T]); `theta_T` (θ at T); `num_steps`
    (solver steps: the nominal's, plus the tracking error's when uncertain); `ok` (every solve
    succeeded)."""

    ts: Array
    theta: Array
    thetadot: Array
    Q_c: Array
    V: Array
    r: Array
    e: Array | None
    edot: Array | None
    Q_u: Array | None
    integrals: dict
    theta_T: Array
    num_steps: Array
    ok: Array


def _adjoint(problem: TuningProblem):
    if problem.mode == "forward":
        return diffrax.ForwardMode()
    return diffrax.RecursiveCheckpointAdjoint(checkpoints=problem.checkpoints)


def problem_controllers(gains, problem: TuningProblem):
    """The `LyapunovController` and `SlidingModeController` that `problem` runs for `gains`:
    the paper's with V (Eq. 35) of these gains, or the problem's own `controller` with its V
    and `delta` replaced."""
    ctrl, smc = controllers(gains, problem.theta_f, problem.delta)
    if problem.controller is not None:  # the user's N, guard, method, band; the tuned V
        ctrl = eqx.tree_at(lambda c: (c.V, c.delta), problem.controller, (ctrl.V, ctrl.delta))
    return ctrl, smc


def _nominal_run(gains, problem: TuningProblem, ctrl) -> tuple[Trajectory, diffrax.Solution]:
    """The nominal closed loop with its integrals, and (uncertain) its dense output; `observe`
    runs on the saved grid after the solve, not in its save loop (docs/tuning.md)."""
    z = jnp.zeros(problem.p.n)
    loop = NominalLoop(problem.p, ctrl, integrals=True)
    saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=problem.ts), diffrax.SubSaveAt(t1=True)],
                            dense=problem.uncertain)  # fmt: skip
    sol = solve_loop(
        loop, ((problem.theta0, z), jnp.zeros(2)), problem.t1, saveat=saveat, rtol=problem.rtol,
        atol=problem.atol, dt0=problem.dt0, max_steps=problem.max_steps,
        adjoint=_adjoint(problem), approach_limit=problem.approach_limit,
        step_levels=problem.step_levels,
    )  # fmt: skip
    obs = jax.vmap(loop.observe, in_axes=(0, 0, None))(problem.ts, sol.ys[0], None)
    state_T, I = sol.ys[1]
    r = obs["norm_A"] ** 2 / (2 * gains["a2"] * obs["V"])
    traj = Trajectory(
        problem.ts, obs["theta"], obs["thetadot"], obs["Q_c"], obs["V"], r, None, None, None,
        {"effort": I[-1][0], "settle": I[-1][1]}, state_T[0][-1], sol.stats["num_steps"],
        sol.result == diffrax.RESULTS.successful,
    )  # fmt: skip
    return traj, sol


def _tracking_run(
    nominal: diffrax.Solution, problem: TuningProblem, ctrl, smc, p_actual, replay: bool
):
    """The tracking error of one actual pendulum against the nominal run (Eqs. 46-47, the
    sweeps' form): `e`, `edot`, `Q_u` on the grid, the `track` and `Qu` integrals, steps, ok;
    with `replay`, reverse mode goes through the accepted steps (`solve_loop`)."""
    loop = TrackingErrorLoop(nominal, problem.p, p_actual, ctrl, smc, integrals=True)
    z = jnp.zeros(problem.p.n)
    saveat = diffrax.SaveAt(
        subs=[diffrax.SubSaveAt(ts=problem.ts, fn=loop.observe_errors), diffrax.SubSaveAt(t1=True)]
    )
    sol = solve_loop(
        loop, ((z, z), jnp.zeros(2)), problem.t1, saveat=saveat, rtol=problem.error_rtol,
        atol=problem.error_atol, dt0=ERROR_DT0, max_steps=problem.max_steps,
        adjoint=_adjoint(problem), replay=replay, step_levels=problem.step_levels,
    )  # fmt: skip
    I = sol.ys[1][1][-1]
    ok = sol.result == diffrax.RESULTS.successful
    return sol.ys[0], {"track": I[0], "Qu": I[1]}, sol.stats["num_steps"], ok


def trajectory(
    gains: Mapping[str, Array], problem: TuningProblem, *, replay: bool | None = None
) -> Trajectory:
    """The (differentiable) run for `gains` (dict over `GAIN_NAMES`). An uncertain problem
    solves the nominal loop once (dense output) and the tracking error of each actual pendulum
    against it (`TrackingErrorLoop`); for a batched `problem.p_actual` every leaf has a leading
    batch axis (the actual systems one after another, `lax.map`; the nominal leaves repeated).
    `replay` (default: in reverse mode): the stiff error solve runs once more through its
    accepted steps, so that reverse mode is its derivative through them (`solve_loop`); False
    saves that solve where nothing is differentiated."""
    replay = problem.mode == "reverse" if replay is None else replay
    ctrl, smc = problem_controllers(gains, problem)
    traj, nominal = _nominal_run(gains, problem, ctrl)
    if not problem.uncertain:
        return traj

    def track(pa):
        return _tracking_run(nominal, problem, ctrl, smc, pa, replay)

    if problem.batched:
        # the single problem's tracking solve in a loop: vmapped, the differentiated, checkpointed
        # solve's first value_and_grad took 1.6x as long and each later one 5.7x (bench_tuning)
        obs, I, steps, ok = jax.lax.map(track, problem.p_actual)
        traj = jax.tree.map(lambda x: jnp.broadcast_to(x, (ok.shape[0], *jnp.shape(x))), traj)
    else:
        obs, I, steps, ok = track(problem.p_actual)
    return eqx.tree_at(
        lambda t: (t.e, t.edot, t.Q_u, t.integrals, t.num_steps, t.ok),
        traj,
        (obs["e"], obs["edot"], obs["Q_u"], {**traj.integrals, **I}, traj.num_steps + steps,
         traj.ok & ok),
        is_leaf=lambda x: x is None,
    )  # fmt: skip


def _smooth_max(x, kappa):
    m = jax.lax.stop_gradient(jnp.max(x))
    return m + jnp.log(jnp.sum(jnp.exp(kappa * (x - m)))) / kappa


def _smooth_min_mean(x, kappa):
    m = jax.lax.stop_gradient(jnp.min(x))
    return m - jnp.log(jnp.mean(jnp.exp(-kappa * (x - m)))) / kappa


def objective_terms(traj: Trajectory, problem: TuningProblem) -> dict[str, Array]:
    """Every built-in term (module docstring) of one (unbatched) `Trajectory`."""
    ef = traj.theta_T - problem.theta_f
    out = {
        "effort": traj.integrals["effort"],
        "peak": _smooth_max(jnp.abs(traj.Q_c), problem.kappa_peak),
        "settle": traj.integrals["settle"],
        "terminal": ef @ ef,
        "singular": -_smooth_min_mean(jnp.clip(traj.r, 0.0, 1.0), problem.kappa_singular),
    }
    if problem.uncertain:
        out["track"] = traj.integrals["track"]
        out["Qu"] = traj.integrals["Qu"]
    return out


def check_weights(weights, problem):
    if not weights:
        raise ValueError("weights: give at least one objective term.")
    for k, v in weights.items():
        if k not in OBJECTIVE_TERMS:
            raise ValueError(f"weights: unknown term {k!r}; known: {OBJECTIVE_TERMS}.")
        if k in UNCERTAIN_TERMS and not problem.uncertain:
            raise ValueError(f"weights: term {k!r} needs an uncertain problem (uncertain=True).")
        if not np.isfinite(float(v)):
            raise ValueError(f"weights: {k!r} must be finite, got {v}.")


def _term_names(problem):
    return OBJECTIVE_TERMS if problem.uncertain else OBJECTIVE_TERMS[:5]


def _objective(z, problem, gain_map, weights, scales, extra, replay=None):
    """J(z) for `weights`/`scales` given as dicts over every term of the problem (arrays, so
    one compilation serves every weighting); `replay` as in `trajectory`."""

    def one(traj):
        terms = objective_terms(traj, problem)
        val = sum(weights[k] * terms[k] / scales[k] for k in weights)
        if extra is not None:
            val = val + jnp.asarray(extra(traj, gains), jnp.float64).reshape(())
        return val, terms

    gains = gain_map.to_gains(z)
    traj = trajectory(gains, problem, replay=replay)
    if problem.batched:
        vals, terms = jax.vmap(one)(traj)
        val = jnp.mean(vals)
        terms = {k: jnp.mean(v) for k, v in terms.items()}
    else:
        val, terms = one(traj)
    # checks, computed in the same compiled call: V(t) = V0 exp(-alpha t), Eq. (45)
    decay = traj.V / (traj.V[..., :1] * jnp.exp(-gains["alpha"] * traj.ts))
    aux = dict(
        terms=terms,
        ok=jnp.all(traj.ok),
        steps=jnp.mean(traj.num_steps),
        V_decay_error=jnp.max(jnp.abs(decay - 1.0)),
    )
    if problem.uncertain:
        aux["eq45_e"] = jnp.max(jnp.abs(traj.e)) * gains["k"] / gains["eps"]
        aux["eq45_edot"] = jnp.max(jnp.abs(traj.edot)) / (2 * gains["eps"])
    return val, aux


_value_jit = eqx.filter_jit(functools.partial(_objective, replay=False))  # not differentiated


def _vg_reverse(z, problem, gain_map, weights, scales, extra):
    """`((value, aux), grad)` of `_objective` by reverse mode (`jax.value_and_grad`)."""
    vg = jax.value_and_grad(_objective, has_aux=True)
    return vg(z, problem, gain_map, weights, scales, extra)


def _vg_forward(zt, zfix, problem, gain_map, weights, scales, extra):
    """`((value, aux), grad)` of `_objective` by forward mode (`jax.jacfwd`) in the gains `zt`."""

    def f(zt_):
        v, aux = _objective({**zfix, **zt_}, problem, gain_map, weights, scales, extra)
        return v, (v, aux)

    g, (v, aux) = jax.jacfwd(f, has_aux=True)(zt)
    return (v, aux), g


def _full_weights(problem, weights, scales):
    check_weights(weights, problem)
    names = _term_names(problem)
    w = {k: jnp.asarray(float(weights.get(k, 0.0))) for k in names}
    sc = {k: jnp.asarray(float((scales or {}).get(k, 1.0))) for k in names}
    return w, sc


def make_objective(
    problem: TuningProblem,
    weights: Mapping[str, float],
    gain_map: GainMap | None = None,
    *,
    scales: Mapping[str, float] | None = None,
    extra: Callable[[Trajectory, dict], Array] | None = None,
) -> Callable:
    r"""`J(z) -> (value, aux)` (jitted) with
    $J = \sum_i w_i\,\mathrm{term}_i / \mathrm{scale}_i$ (+ `extra(traj, gains)`), averaged over
    the batch for a batched problem; `z` is a dict over `GAIN_NAMES` (`GainMap.to_z`).
    `aux` = dict(`terms` (raw), `ok` (every solve succeeded), `steps` (mean solver steps)).
    The pure, traceable version is `J.raw`."""
    gain_map = gain_map or GainMap()
    w, sc = _full_weights(problem, weights, scales)

    def J(z):
        return _value_jit(z, problem, gain_map, w, sc, extra)

    J.raw = lambda z: _objective(z, problem, gain_map, w, sc, extra)
    return J


def value_and_grad(
    problem: TuningProblem,
    weights: Mapping[str, float],
    gain_map: GainMap | None = None,
    *,
    scales: Mapping[str, float] | None = None,
    extra: Callable[[Trajectory, dict], Array] | None = None,
    names: Sequence[str] | None = None,
) -> Callable:
    """`z -> ((value, aux), grad)`, jitted once per problem structure (not per weighting).

    `problem.mode == "reverse"`: `jax.value_and_grad` with `RecursiveCheckpointAdjoint`;
    `grad` has every coordinate. `"forward"`: `jax.jacfwd` with `diffrax.ForwardMode`, one
    tangent per name in `names` (default: all); `grad` has only those. With the program cache
    on (`enable_compilation_cache`, `pendax`) later processes load it traced (no user N)."""
    gain_map = gain_map or GainMap()
    w, sc = _full_weights(problem, weights, scales)
    cache = exportable(problem.controller)
    args = (problem, gain_map, w, sc, extra)
    if problem.mode == "reverse":
        return lambda z: cached_program(_vg_reverse, z, *args, cache=cache)
    names = tuple(names or GAIN_NAMES)

    def vg(z):
        zt = {k: z[k] for k in names}
        zfix = {k: v for k, v in z.items() if k not in names}
        return cached_program(_vg_forward, zt, zfix, *args, cache=cache)

    return vg
