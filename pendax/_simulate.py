r"""Closed-loop simulation: the nominal system (Sect. 3, Eq. 29) and the coupled nominal + actual
system (Sect. 4, Eqs. 46–47), as thin users of `pendax._closed_loop.solve_loop`; and, with no
controller, the free pendulum $M\ddot\theta = Q$ (`simulate(p, None, ...)`).

Every diagnostic (V, |A|, λ, the constraint residual, $Q^C$, $Q^u$, Eq. 53's β) is saved during
the solve by the loop's `observe`; the results are pytrees (`stats` and `result` are leaves, as
in diffrax's `Solution`), so they pass through `jit` and `vmap`.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._cache import cached_program
from ._closed_loop import (
    CoupledLoop,
    NominalLoop,
    SimulationError,
    raise_on_failure,
    solve_loop,
    solver_stats,
)
from ._control import LyapunovController, SlidingModeController, exportable
from ._lyapunov import scalar_value
from ._pendulum import Pendulum
from ._solver import Rodas5P
from ._solver.quantized import check_levels

__all__ = ["NominalResult", "UncertainResult", "simulate", "simulate_uncertain"]


class _RunResult(eqx.Module):
    """What every run carries besides its samples: `stats` (dict of work counters), `result`
    (diffrax's `RESULTS`), `wall_time_s` (includes compilation on a first call), and whether
    the Lyapunov constraint held: `V_error` = max $|V/(V_0e^{-\\alpha t}) - 1|$ over the saved
    times where $V_0e^{-\\alpha t} \\ge 10^{-6}V_0$, against `V_tol` (`decay_error`)."""

    stats: dict
    result: diffrax.RESULTS
    wall_time_s: float
    V_error: Array
    V_tol: Array

    @property
    def solved(self) -> Array:
        """Whether the solver reached t1 (a boolean array; scalar unless batched)."""
        return self.result == diffrax.RESULTS.successful

    @property
    def constraint_held(self) -> Array:
        """Whether V followed $V_0e^{-\\alpha t}$ within `V_tol` (Eqs. 30-31)."""
        return self.V_error <= self.V_tol

    @property
    def success(self) -> Array:
        """Whether the solve reached t1 *and* the constraint held (`solved & constraint_held`)."""
        return self.solved & self.constraint_held

    @property
    def message(self) -> str:
        """Why the run failed ('' on success), for an unbatched result."""
        if not bool(self.solved):
            return str(diffrax.RESULTS[self.result]).strip()
        if not bool(self.constraint_held):
            return _constraint_message(self.V_error, self.V_tol)
        return ""


def decay_error(t: Array, V: Array, alpha: Array) -> Array:
    """max $|V/(V_0e^{-\\alpha t}) - 1|$ over the times where $V_0e^{-\\alpha t} \\ge 10^{-6}V_0$
    (below that V sits at the tolerances' floor), `V[0]` being $V_0$; inf if V is not finite."""
    ref = V[..., :1] * jnp.exp(-alpha * (t - t[..., :1]))
    keep = ref >= 1e-6 * V[..., :1]
    err = jnp.where(keep, jnp.abs(V / jnp.where(keep, ref, 1.0) - 1.0), 0.0)
    return jnp.where(jnp.all(jnp.isfinite(V), axis=-1), jnp.max(err, axis=-1), jnp.inf)


_decay_error_jit = jax.jit(decay_error)


def default_V_tol(rtol: float) -> float:
    """How far V may leave $V_0e^{-\\alpha t}$ before a run reports the constraint broken:
    max(50 rtol, 1e-4) (the sliding guard keeps it within max(50 rtol, 1e-6) on the paper's
    cases at rtol 1e-3 ... 1e-10; the older guards need the 1e-4 at the paper's tolerances)."""
    return max(50.0 * float(rtol), 1e-4)


def _constraint_message(err, tol) -> str:
    return (
        f"the Lyapunov constraint did not hold: V left V0 exp(-alpha t) by {float(err):.3g} "
        f"(allowed {float(tol):.3g}). Check that alpha is consistent with V (alpha <= "
        "2*a12/a2 for Eq. 35; for a user V, b = 0 wherever A = 0), and use the default "
        "guard='slide' (a large delta, or guard='tikhonov' at loose tolerances, breaks it)"
    )


def _constraint_check(sol_t, V, controller, ss, rtol, V_tol):
    """`(V_error, V_tol)` of a run (`decay_error`, `default_V_tol` unless `V_tol` is given);
    both arrays, as the results carry them. Taken on the padded grid (`_padded`: its padding
    repeats the last point, which leaves the maximum unchanged), jitted for its shape."""
    V_err = _decay_error_jit(sol_t, V, controller.V.alpha)
    V_tol = jnp.asarray(default_V_tol(getattr(ss, "rtol", rtol)) if V_tol is None else V_tol)
    return V_err, V_tol


def _raise_on_failure(result, V_err, V_tol, what) -> None:
    """`raise_on_failure` for the solve, then `SimulationError` if the constraint broke."""
    raise_on_failure(result, what)
    if not bool(V_err <= V_tol):
        raise SimulationError(f"{what} failed: {_constraint_message(V_err, V_tol)}.")


def _check_V_start(controller, theta0, thetadot0) -> None:
    """V must be a scalar, positive at the start (a Lyapunov function; `ValueError`
    otherwise)."""
    v = float(scalar_value(controller.V(theta0, thetadot0)))
    if not (np.isfinite(v) and v > 0):
        raise ValueError(
            f"controller.V: must be positive at the start state, got V(theta0, thetadot0) = {v} "
            "(a Lyapunov function is positive away from its target; at the target there is "
            "nothing to control)."
        )


ANGLE_PER_STEP = 2.0
"""A generous bound on how far one step turns the fastest body (rad), for `_check_reachable`:
case (i) with θ̇0 = 100 rad/s takes 4,007 steps for an estimated 100 rad (0.025 rad a step)."""


def _check_reachable(controller, thetadot0, t1, max_steps: int, *names: str) -> None:
    """A start so fast that no run fits in `max_steps`: a `ValueError` naming the state, before
    any compute. The estimate of the fastest body's travel, |θ̇0|(1 - e^{-αt1})/α (free:
    |θ̇0|t1), lets its speed fall as e^{-αt}, faster than the e^{-αt/2} of √V; a step is
    allowed `ANGLE_PER_STEP`. Skipped for a traced `t1` or α."""
    speeds = [float(np.max(np.abs(np.asarray(v)))) for v in thetadot0]
    w = max(speeds)
    try:
        T = float(t1)
        a = 0.0 if controller is None else float(controller.V.alpha)
    except jax.errors.ConcretizationTypeError:
        return
    angle = w * T if a <= 0 else w * (-np.expm1(-a * T)) / a
    if angle > ANGLE_PER_STEP * max_steps:
        name = names[speeds.index(w)]
        raise ValueError(
            f"{name}: max |{name}| = {w:.3g} rad/s turns the pendulum through at least "
            f"{angle:.3g} rad over t1 = {T:g} s, more than max_steps = {max_steps:,} steps can "
            f"cover (at most {ANGLE_PER_STEP:g} rad a step); start slower, shorten t1 or raise "
            "max_steps."
        )


def _state_vector(name: str, v, n: int, default=None) -> Array:
    """`v` as a float64 `(n,)` array (`default` when `v is None`), or a `ValueError` naming it."""
    v = default if v is None else jnp.asarray(v, dtype=jnp.float64)
    if v.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), one value per body, got {v.shape}.")
    c = np.asarray(v)
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name}: must be finite, got {c}.")
    return v


def _check_controller(p: Pendulum, controller: LyapunovController, free: bool = False) -> None:
    """The controller's target and weight fit the pendulum's n bodies (`ValueError` naming
    them); with `free`, None (no controller) is accepted too."""
    if free and controller is None:
        return
    if not isinstance(controller, LyapunovController):
        alt = " or None (the free pendulum)" if free else ""
        raise ValueError(
            f"controller: must be a LyapunovController{alt}, got {type(controller).__name__}."
        )
    theta_f = controller.V.theta_f
    if theta_f is not None and jnp.shape(theta_f) not in ((), (p.n,)):
        raise ValueError(
            f"controller: its target theta_f has shape {jnp.shape(theta_f)}, the pendulum has "
            f"n = {p.n} bodies."
        )
    controller.V.check_consistency()
    N = controller.N
    if N is not None and not callable(N) and jnp.shape(N) != (p.n, p.n):
        raise ValueError(f"controller.N: expected shape ({p.n}, {p.n}), got {jnp.shape(N)}.")


def _save_times(t1: float, ts, dt_save: float) -> tuple[Array, int]:
    """The save grid: `ts` (checked: 1-d, increasing, within [0, t1]) or every `dt_save`,
    padded (`_padded`); returns it and the number of real points."""
    if ts is None:
        if not (np.isfinite(dt_save) and 0 < dt_save <= t1):
            raise ValueError(f"dt_save: must be positive and at most t1 = {t1}, got {dt_save}.")
        return _padded(_default_ts(t1, dt_save))
    c = np.asarray(ts, dtype=np.float64)
    if c.ndim != 1 or c.size == 0 or not np.all(np.isfinite(c)):
        raise ValueError(
            f"ts: expected a non-empty 1-d array of finite times, got shape {c.shape}."
        )
    if np.any(np.diff(c) < 0) or c[0] < 0 or c[-1] > t1:
        raise ValueError(f"ts: must be non-decreasing and within [0, t1 = {t1}].")
    return _padded(c)


def _padded(c: np.ndarray) -> tuple[Array, int]:
    """The grid `c` repeated at its last time up to a power-of-two length (at least 16): the
    saved arrays' shapes are part of the compiled solve, so horizons and grids of the same
    bucket (2,049 to 4,096 points: 20.48 s to 40.95 s every 0.01 s) share one program, with t1,
    the tolerances and `dt0` as its inputs (`_traced`). The padding is cut off the results."""
    k = int(c.size)
    size = max(16, 1 << (k - 1).bit_length())
    return jnp.asarray(np.concatenate([c, np.full(size - k, c[-1])]), dtype=jnp.float64), k


def _traced(x):
    """A float as an array, so that the jitted solve takes it as an input (a Python float is
    static to `eqx.filter_jit`: each new value would compile a new program)."""
    return None if x is None else jnp.asarray(x, dtype=jnp.float64)


def _pid(rtol, atol, dtmax=None) -> diffrax.PIDController:
    """diffrax's PID step control with traced tolerances and cap (`_traced`)."""
    return diffrax.PIDController(rtol=_traced(rtol), atol=_traced(atol), dtmax=_traced(dtmax))


def _cut(ts, ys, k):
    """The saved times and values without the grid's padding (`_padded`), sliced on the host
    (an eager slice of a new length would compile an XLA program of its own)."""
    return jax.tree.map(lambda a: jnp.asarray(np.asarray(a)[:k]), (ts, ys))


def _check_tolerances(rtol, atol, t1, dt0=None, dtmax=None):
    for name, v in (("rtol", rtol), ("atol", atol), ("t1", t1)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be positive, got {v}.")
    for name, v in (("dt0", dt0), ("dtmax", dtmax)):
        if v is not None and not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be positive (or None), got {v}.")


def _refuse_traced(what: str, **args) -> None:
    """`ValueError` naming the first argument that holds a JAX tracer (`what` is called under
    `jax.grad`, `jit` or `vmap`): it checks its run on the host, so it is not traceable."""
    for name, v in args.items():
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(v)):
            raise ValueError(
                f"{name}: is traced (under jax.grad, jit or vmap), but {what} checks its inputs "
                "and its run on the host and is not differentiable; differentiate the tuning "
                "problem of the same run instead: make_problem(p=..., controller=..., "
                "theta0=..., t1=...) with value_and_grad, or trajectory and objective_terms "
                "(docs/tuning.md)."
            )


def _check_approach_limit(approach_limit):
    """`ValueError` unless None or positive (inf: no limit; `solve_loop(approach_limit=...)`)."""
    if approach_limit is not None and not approach_limit > 0:
        raise ValueError(f"approach_limit: must be positive, got {approach_limit}.")


def _default_ts(t1: float, dt_save: float) -> np.ndarray:
    k = int(np.floor(t1 / dt_save + 1e-9))
    ts = np.arange(k + 1) * dt_save
    if t1 - ts[-1] <= 1e-9 * dt_save:  # the grid reaches t1 up to round-off: end exactly on it
        ts[-1] = t1
        return ts
    return np.append(ts, t1)


class _Solved(NamedTuple):
    """What the simulations read of diffrax's `Solution`."""

    ts: Any
    ys: Any
    result: diffrax.RESULTS


_RESULT_TREE = jax.tree.structure(diffrax.RESULTS.successful)


def _solve(loop, y0, t1, saveat, solver, ss, dt0, max_steps, progress, approach_limit=None,
           step_levels=None):  # fmt: skip
    """The solve as tuples and dicts of arrays (`_cache.cached_program`'s outputs)."""
    sol = solve_loop(loop, y0, t1, saveat=saveat, solver=solver, stepsize_controller=ss,
                     dt0=dt0, max_steps=max_steps, progress=progress,
                     approach_limit=approach_limit, step_levels=step_levels)  # fmt: skip
    return sol.ts, sol.ys, jax.tree.leaves(sol.result), solver_stats(solver, sol)


def _timed_solve(loop, y0, t1, saveat, solver, ss, dt0, max_steps, progress, approach_limit=None,
                 step_levels=None):  # fmt: skip
    """The jitted solve, its work counters and its wall time (compilation included on a first
    call); `t1` and `dt0` go in traced (`_traced`). Through the program cache where it is on,
    except for a progress meter (a host callback) and a user weight N (`exportable`)."""
    t0 = time.perf_counter()
    cache = not progress and exportable(loop.controller)
    ts, ys, result, stats = cached_program(
        _solve, loop, y0, _traced(t1), saveat, solver, ss, _traced(dt0), max_steps, progress,
        _traced(approach_limit), step_levels, cache=cache,
    )  # fmt: skip
    jax.block_until_ready(ys)
    sol = _Solved(ts, ys, jax.tree.unflatten(_RESULT_TREE, result))
    return sol, stats, time.perf_counter() - t0


class NominalResult(_RunResult):
    """A nominal closed-loop run, or a free one (no controller), sampled at `t` (every 0.01 s
    by default).

    `theta`, `thetadot` `(T, n)`; `Q_c` `(T, n)`; `V`, `norm_A` (|A|), `lam` (λ of Eq. 36),
    `residual` ($A\\ddot\\theta - b$), `slide` (the sliding guard's weight: 1 on A = 0)
    `(T,)`; `energy` ($T + U$) and `dissipation` (the power lost in the hinges, Eqs. 24-27:
    $\\dot E = \\dot\\theta\\cdot Q^C - $ `dissipation`) `(T,)`. A free run holds zeros in
    `Q_c`, `V`, `norm_A`, `lam`, `residual` and `slide` (no controller, no V), `V_error` 0 and
    `V_tol` inf (no constraint: `success` is `solved`). With `save_steps=True` also `t_steps`,
    `norm_A_steps`, `V_steps` at every accepted solver step (the minimum of |A| is sharp).
    `stats`: steps accepted/rejected, RHS/Jacobian evaluations, LU factorisations; `result`,
    `success`, `message`, `wall_time_s` (includes compilation on a first call).
    """

    t: Float[Array, " T"]
    theta: Float[Array, "T n"]
    thetadot: Float[Array, "T n"]
    Q_c: Float[Array, "T n"]
    V: Float[Array, " T"]
    norm_A: Float[Array, " T"]
    lam: Float[Array, " T"]
    residual: Float[Array, " T"]
    slide: Float[Array, " T"]
    energy: Float[Array, " T"]
    dissipation: Float[Array, " T"]
    t_steps: Float[Array, " S"] | None
    norm_A_steps: Float[Array, " S"] | None
    V_steps: Float[Array, " S"] | None


def _saved_steps(sol, k):
    """The saved-at-steps part `k` of `sol` without its unused (infinite-time) rows."""
    keep = np.isfinite(np.asarray(sol.ts[k]))
    return sol.ts[k][keep], {name: v[keep] for name, v in sol.ys[k].items()}


def simulate(
    p: Pendulum,
    controller: LyapunovController | None,
    theta0: Float[ArrayLike, " n"],
    thetadot0: Float[ArrayLike, " n"] | None = None,
    t1: float = 25.0,
    *,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = 1e-7,
    atol: float = 1e-9,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    ts: ArrayLike | None = None,
    dt_save: float = 0.01,
    dt0: float | None = 1e-4,
    max_steps: int = 200_000,
    dtmax: float | None = 0.2,
    save_steps: bool = False,
    throw: bool = True,
    progress: bool = False,
    V_tol: float | None = None,
    approach_limit: float | None = None,
    step_levels: int | None = None,
) -> NominalResult:
    """Simulate the nominal closed loop $M\\ddot\\theta = Q + Q^C$ from $(\\theta_0, \\dot\\theta_0)$,
    or the free pendulum $M\\ddot\\theta = Q$ (`controller=None`).

    **Arguments:**

    - `p`, `controller`: the pendulum and its `LyapunovController`, or None: no torque, the
      pendulum swings (and, where it has hinge damping, loses `dissipation`) on its own —
      `energy` is conserved to the tolerances without damping; no V, so no constraint check
      and no `save_steps`.
    - `theta0`, `thetadot0`: the initial state (`thetadot0` default: at rest).
    - `t1`: the horizon (default 25 s, Sect. 3.2).
    - `solver`: any diffrax solver (default `Rodas5P`); `rtol`, `atol` (default the paper's
      1e-7, 1e-9) and `dtmax` of the default PID controller, or a `stepsize_controller`.
    - `ts`: the save times (default every `dt_save` = 0.01 s); `save_steps`: also save |A|
      and V at every step.
    - `dt0`, `max_steps`: first step and step budget.
    - `throw`: raise `SimulationError` with diffrax's reason and a hint on failure, or when
      the constraint did not hold (else return the result with `success=False`).
    - `progress`: diffrax's progress meter.
    - `V_tol`: how far V may leave $V_0e^{-\\alpha t}$ (`V_error`) before the run counts as
      failed; default `default_V_tol(rtol)` = max(50 rtol, 1e-4); unused by a free run.
    - `approach_limit`: also limit each step so that the log-distance from A = 0
      (`NominalLoop.approach`) changes by at most this much, as the tuner does
      (`TUNE_APPROACH_LIMIT` = 0.03): for gradients through the run, whose steps must resolve
      the approach to the manifold (docs/tuning.md); default None, no limit.
    - `step_levels`: round every step down to one of this many sizes per octave, as the tuner
      does (`TUNE_STEP_LEVELS` = 8; `QuantizedSteps`); default None, the error control's own.

    `dtmax` (default 0.2 s; None: unbounded) caps the step: while the loop slides along A = 0
    the error estimate allows steps of 0.7 s, and one of them can jump over the exit from the
    guarded layer (case iii: V off by 1.7e-2 after one such step at t ≈ 17.6 s; with the cap
    8e-6, at +30 % steps on case i, fewer on case iii).

    `t1`, `rtol`, `atol`, `dtmax` and `dt0` are inputs of the compiled solve, not constants
    of it: a new value does not compile a new program, nor does a new save grid of the same
    power-of-two padded length (`_padded`; e.g. any t1 from 20.48 to 40.95 s at 0.01 s).

    **Returns:** a `NominalResult`.
    """
    _refuse_traced("simulate", p=p, controller=controller, theta0=theta0, thetadot0=thetadot0,
                   t1=t1, rtol=rtol, atol=atol)  # fmt: skip
    _check_tolerances(rtol, atol, t1, dt0, dtmax)
    _check_approach_limit(approach_limit)
    check_levels(step_levels, "step_levels")
    theta0 = _state_vector("theta0", theta0, p.n)
    thetadot0 = _state_vector("thetadot0", thetadot0, p.n, jnp.zeros(p.n))
    solver = Rodas5P() if solver is None else solver
    ss = stepsize_controller or _pid(rtol, atol, dtmax)
    _check_controller(p, controller, free=True)
    free = controller is None
    if free and save_steps:
        raise ValueError(
            "save_steps: saves |A| and V of the controller at every step; a free run "
            "(controller=None) has neither."
        )
    if not free:
        _check_V_start(controller, theta0, thetadot0)
    _check_reachable(controller, (thetadot0,), t1, max_steps, "thetadot0")
    ts, k = _save_times(t1, ts, dt_save)
    loop = NominalLoop(p, controller, mechanics=True)
    subs = [diffrax.SubSaveAt(ts=ts, fn=loop.observe)]
    if save_steps:
        subs.append(diffrax.SubSaveAt(steps=True, fn=loop.observe_manifold))
    sol, stats, wall = _timed_solve(
        loop, (theta0, thetadot0), t1, diffrax.SaveAt(subs=subs), solver, ss, dt0, max_steps,
        progress, approach_limit, step_levels,
    )  # fmt: skip
    if free:
        V_err, V_tol = jnp.zeros(()), jnp.asarray(jnp.inf)
    else:
        V_err, V_tol = _constraint_check(sol.ts[0], sol.ys[0]["V"], controller, ss, rtol, V_tol)
    t, ys = _cut(sol.ts[0], sol.ys[0], k)
    if throw:
        what = "The free (uncontrolled) solve" if free else "The nominal closed-loop solve"
        _raise_on_failure(sol.result, V_err, V_tol, what)
    t_steps = steps = None
    if save_steps:
        t_steps, steps = _saved_steps(sol, 1)
    return NominalResult(
        t=t, **ys, t_steps=t_steps,
        norm_A_steps=None if steps is None else steps["norm_A"],
        V_steps=None if steps is None else steps["V"], stats=stats, result=sol.result,
        wall_time_s=wall, V_error=V_err, V_tol=V_tol,
    )  # fmt: skip


class UncertainResult(_RunResult):
    """A coupled nominal + actual run (Sect. 4) sampled at `t`.

    Nominal `theta`, `thetadot`; actual `theta_a`, `thetadot_a`; tracking errors `e`, `edot`
    (Eq. 39), sliding variable `s` (Eq. 40), `Q_c` (applied to both), `Q_u` (Eq. 44), the
    nominal `V` and `norm_A`, the actual system's `V_a` (Remark 4), and `beta_required(t)`, the
    right side of Eq. (53) along the run. `stats`, `result`, `success`, `message`,
    `wall_time_s` as for `NominalResult`.
    """

    t: Float[Array, " T"]
    theta: Float[Array, "T n"]
    thetadot: Float[Array, "T n"]
    theta_a: Float[Array, "T n"]
    thetadot_a: Float[Array, "T n"]
    e: Float[Array, "T n"]
    edot: Float[Array, "T n"]
    s: Float[Array, "T n"]
    Q_c: Float[Array, "T n"]
    Q_u: Float[Array, "T n"]
    V: Float[Array, " T"]
    V_a: Float[Array, " T"]
    norm_A: Float[Array, " T"]
    beta_required: Float[Array, " T"]


def simulate_uncertain(
    p: Pendulum,
    p_actual: Pendulum,
    controller: LyapunovController,
    smc: SlidingModeController | None,
    theta0: Float[ArrayLike, " n"],
    thetadot0: Float[ArrayLike, " n"] | None = None,
    t1: float = 25.0,
    *,
    theta_a0: Float[ArrayLike, " n"] | None = None,
    thetadot_a0: Float[ArrayLike, " n"] | None = None,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = 1e-7,
    atol: float = 1e-10,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    ts: ArrayLike | None = None,
    dt_save: float = 0.01,
    dt0: float | None = 1e-6,
    max_steps: int = 400_000,
    throw: bool = True,
    progress: bool = False,
    V_tol: float | None = None,
) -> UncertainResult:
    """Simulate the nominal system and the actual (uncertain) one together, Eqs. (46)–(47).

    **Arguments:** as for `simulate`, plus `p_actual` (the actual pendulum), `smc` (the
    sliding-mode add-on, or None to apply $Q^C$ alone to the actual system and show what
    $Q^u$ does) and `theta_a0`, `thetadot_a0` (the actual start; default the nominal one,
    Remark 5). Defaults follow Sect. 4.2: rtol 1e-7, atol 1e-10, 25 s, `Rodas5P`. `V_error`
    and `success` are about the nominal V.

    **Returns:** an `UncertainResult`.
    """
    _refuse_traced("simulate_uncertain", p=p, p_actual=p_actual, controller=controller, smc=smc,
                   theta0=theta0, thetadot0=thetadot0, theta_a0=theta_a0,
                   thetadot_a0=thetadot_a0, t1=t1, rtol=rtol, atol=atol)  # fmt: skip
    _check_tolerances(rtol, atol, t1, dt0)
    if p_actual.n != p.n:
        raise ValueError(f"p_actual: has n = {p_actual.n} bodies, the nominal pendulum has {p.n}.")
    theta0 = _state_vector("theta0", theta0, p.n)
    thetadot0 = _state_vector("thetadot0", thetadot0, p.n, jnp.zeros(p.n))
    theta_a0 = _state_vector("theta_a0", theta_a0, p.n, theta0)
    thetadot_a0 = _state_vector("thetadot_a0", thetadot_a0, p.n, thetadot0)
    solver = Rodas5P() if solver is None else solver
    ss = stepsize_controller or _pid(rtol, atol)
    _check_controller(p, controller)
    _check_V_start(controller, theta0, thetadot0)
    _check_reachable(
        controller, (thetadot0, thetadot_a0), t1, max_steps, "thetadot0", "thetadot_a0"
    )
    ts, k = _save_times(t1, ts, dt_save)
    loop = CoupledLoop(p, p_actual, controller, smc)
    y0 = (theta0, thetadot0, theta_a0, thetadot_a0)
    saveat = diffrax.SaveAt(ts=ts, fn=loop.observe)
    sol, stats, wall = _timed_solve(loop, y0, t1, saveat, solver, ss, dt0, max_steps, progress)
    V_err, V_tol = _constraint_check(sol.ts, sol.ys["V"], controller, ss, rtol, V_tol)
    t, ys = _cut(sol.ts, sol.ys, k)
    if throw:
        _raise_on_failure(sol.result, V_err, V_tol, "The coupled nominal + actual solve")
    return UncertainResult(
        t=t, **ys, stats=stats, result=sol.result, wall_time_s=wall, V_error=V_err,
        V_tol=V_tol,
    )  # fmt: skip
