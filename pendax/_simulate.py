r"""Closed-loop simulation with diffrax: the nominal system (Sect. 3, Eq. 29) and the coupled
nominal + actual system (Sect. 4, Eqs. 46–47).

Both closed loops are stiff — the nominal one as it converges (the Jacobian grows like
$1/|A|$), the coupled one from $t = 0$ ($\beta/\varepsilon = 10^9$) — so the default solver is
the linearly-implicit Rosenbrock method `Rodas5P` with an exact Jacobian (see the benchmarks).
The coupled system integrates the *actual* state $(\theta_a, \dot\theta_a)$, not the error
$e_a$: the error formulation loses the tracking error ($\approx 10^{-10}$) to cancellation.
"""

from __future__ import annotations

import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._control import LyapunovController, SlidingModeController
from ._dynamics import forward_dynamics
from ._pendulum import Pendulum
from ._robust import beta_required
from ._solver import AbstractRosenbrock, Rodas5P, rosenbrock_stats

__all__ = [
    "SimulationError",
    "NominalResult",
    "UncertainResult",
    "NominalVectorField",
    "CoupledVectorField",
    "simulate",
    "simulate_uncertain",
]


class SimulationError(RuntimeError):
    """A closed-loop solve failed; the message says why and what to try."""


_HINTS = {
    "max_steps": "increase `max_steps`, or loosen rtol/atol",
    "dt_min": "the step size collapsed: the closed loop may be singular here (A = 0); "
    "increase the controller's `delta`, or loosen rtol/atol",
    "singular": "a linear solve failed (non-finite stage); check the parameters and the "
    "initial state, or increase the controller's `delta`",
    "nonfinite": "the state became non-finite; check the parameters and the initial state",
}


def _raise_on_failure(sol: diffrax.Solution, what: str) -> None:
    if bool(sol.result == diffrax.RESULTS.successful):
        return
    msg = sol.result.value if hasattr(sol.result, "value") else str(sol.result)
    msg = str(diffrax.RESULTS[sol.result]) if not isinstance(msg, str) else msg
    low = msg.lower()
    hint = next((h for k, h in _HINTS.items() if k.replace("_", " ") in low or k in low), None)
    if hint is None:
        hint = "try a smaller rtol/atol, a larger max_steps, or another solver"
    raise SimulationError(f"{what} failed: {msg} Hint: {hint}.")


class NominalVectorField(eqx.Module):
    r"""The nominal closed loop $\dot y = (\dot\theta, M^{-1}(Q + Q^C))$ (Eq. 29 with Eq. 34/36),
    $y = (\theta, \dot\theta)$; a pytree, so new parameter values do not recompile."""

    p: Pendulum
    controller: LyapunovController

    def __call__(self, t, y, args):
        theta, thetadot = y
        return thetadot, self.controller.diagnostics(self.p, theta, thetadot).thetadd


class CoupledVectorField(eqx.Module):
    r"""Nominal and actual systems together (Eqs. 46–47), $y = (\theta, \dot\theta, \theta_a, \dot\theta_a)$:
    $Q^C$ from the nominal state is applied to both; the actual one also gets
    $Q^u = -\beta s/\varepsilon$ (none if `smc is None`)."""

    p: Pendulum
    p_actual: Pendulum
    controller: LyapunovController
    smc: SlidingModeController | None

    def __call__(self, t, y, args):
        theta, thetadot, theta_a, thetadot_a = y
        d = self.controller.diagnostics(self.p, theta, thetadot)
        tau = d.Q_c
        if self.smc is not None:
            tau = tau + self.smc(theta_a - theta, thetadot_a - thetadot)
        thetadd_a = forward_dynamics(self.p_actual, theta_a, thetadot_a, tau)
        return thetadot, d.thetadd, thetadot_a, thetadd_a


def _state_vector(name: str, v, n: int, default=None) -> Array:
    """`v` as a float64 `(n,)` array (`default` when `v is None`), or a `ValueError` naming it."""
    v = default if v is None else jnp.asarray(v, dtype=jnp.float64)
    if v.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {v.shape}.")
    return v


def _check_tolerances(rtol, atol, t1):
    for name, v in (("rtol", rtol), ("atol", atol)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be positive, got {v}.")
    if not (np.isfinite(t1) and t1 > 0):
        raise ValueError(f"t1: must be positive, got {t1}.")


def _default_ts(t1: float, dt_save: float) -> np.ndarray:
    k = int(np.floor(t1 / dt_save + 1e-9))
    ts = np.arange(k + 1) * dt_save
    return ts if ts[-1] == t1 else np.append(ts, t1)


def _solver_stats(solver, sol) -> dict:
    if isinstance(solver, AbstractRosenbrock):
        st = rosenbrock_stats(solver, sol)
    else:
        st = dict(
            steps=sol.stats["num_steps"],
            steps_accepted=sol.stats["num_accepted_steps"],
            steps_rejected=sol.stats["num_rejected_steps"],
        )
    return {k: int(v) for k, v in st.items()}


@eqx.filter_jit
def _solve(vf, solver, controller_ss, y0, t1, ts, dt0, max_steps, save_steps, progress):
    subs = [diffrax.SubSaveAt(ts=ts)]
    if save_steps:
        subs.append(diffrax.SubSaveAt(steps=True))
    return diffrax.diffeqsolve(
        diffrax.ODETerm(vf),
        solver,
        0.0,
        t1,
        dt0,
        y0,
        saveat=diffrax.SaveAt(subs=subs),
        stepsize_controller=controller_ss,
        max_steps=max_steps,
        throw=False,
        progress_meter=diffrax.TqdmProgressMeter() if progress else diffrax.NoProgressMeter(),
    )


def _timed_solve(args):
    """The jitted solve and its wall time (compilation included on a first call)."""
    t0 = time.perf_counter()
    sol = _solve(*args)
    jax.block_until_ready(sol.ys)
    return sol, time.perf_counter() - t0


class NominalResult(eqx.Module):
    """A nominal closed-loop run sampled at `t` (every 0.01 s by default).

    `theta`, `thetadot` `(T, n)`; `Q_c` `(T, n)`; `V`, `norm_A` (|A|), `lam` (λ of Eq. 36),
    `residual` ($A\\ddot\\theta - b$) `(T,)`. With `save_steps=True` also `t_steps`,
    `norm_A_steps`, `V_steps` at every accepted solver step (the minimum of |A| is sharp).
    `stats`: steps accepted/rejected, RHS/Jacobian evaluations, LU factorisations;
    `wall_time_s` includes compilation on a first call.
    """

    t: Float[Array, " T"]
    theta: Float[Array, "T n"]
    thetadot: Float[Array, "T n"]
    Q_c: Float[Array, "T n"]
    V: Float[Array, " T"]
    norm_A: Float[Array, " T"]
    lam: Float[Array, " T"]
    residual: Float[Array, " T"]
    t_steps: Float[Array, " S"] | None
    norm_A_steps: Float[Array, " S"] | None
    V_steps: Float[Array, " S"] | None
    stats: dict = eqx.field(static=True)
    success: bool = eqx.field(static=True)
    message: str = eqx.field(static=True)
    wall_time_s: float = eqx.field(static=True)


def _diagnose(controller, p, theta, thetadot):
    # lax.map, not vmap: batched LAPACK kernels (Cholesky, eigh) running side by side can starve
    # XLA's CPU thread pool and hang the process (jaxlib's ParallelBatchMap waits on the pool it
    # runs on; seen here on 2 cores). One matrix at a time runs inline.
    return jax.lax.map(lambda a: controller.diagnostics(p, *a), (theta, thetadot))


_diagnose_jit = eqx.filter_jit(_diagnose)


def _steps_part(sol, k, controller, p):
    t = sol.ts[k]
    keep = np.isfinite(np.asarray(t))
    t = t[keep]
    theta, thetadot = (y[keep] for y in sol.ys[k][:2])
    d = _diagnose_jit(controller, p, theta, thetadot)
    return t, d.norm_A, d.V


def simulate(
    p: Pendulum,
    controller: LyapunovController,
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
) -> NominalResult:
    """Simulate the nominal closed loop $M\\ddot\\theta = Q + Q^C$ from $(\\theta_0, \\dot\\theta_0)$.

    Defaults follow Sect. 3.2: rtol 1e-7, atol 1e-9, 25 s, a stiff solver (`Rodas5P` with a
    PID controller; any diffrax solver and step-size controller may be given). Saved at `ts`
    (default every `dt_save` = 0.01 s). A failed solve raises `SimulationError` with diffrax's
    reason and a hint (`throw=False` returns the result with `success=False`).

    `dtmax` (default 0.2 s; None: unbounded) caps the step of the default step-size controller:
    while the loop slides along A = 0 the error estimate allows steps of 0.7 s, and one of them
    can jump over the exit from the guarded layer (case iii: V off by 1.7e-2 after one such
    step at t ≈ 17.6 s; with the cap 8e-6, at +30 % steps on case i, fewer on case iii).
    """
    _check_tolerances(rtol, atol, t1)
    theta0 = _state_vector("theta0", theta0, p.n)
    thetadot0 = _state_vector("thetadot0", thetadot0, p.n, jnp.zeros(p.n))
    solver = Rodas5P() if solver is None else solver
    if dtmax is not None and not (np.isfinite(dtmax) and dtmax > 0):
        raise ValueError(f"dtmax: must be positive (or None), got {dtmax}.")
    ss = stepsize_controller or diffrax.PIDController(rtol=rtol, atol=atol, dtmax=dtmax)
    ts = jnp.asarray(_default_ts(t1, dt_save) if ts is None else ts, dtype=jnp.float64)
    sol, wall = _timed_solve(
        (NominalVectorField(p, controller), solver, ss, (theta0, thetadot0), t1, ts, dt0,
         max_steps, save_steps, progress),
    )  # fmt: skip
    success = bool(sol.result == diffrax.RESULTS.successful)
    if throw:
        _raise_on_failure(sol, "The nominal closed-loop solve")
    theta, thetadot = sol.ys[0]
    d = _diagnose_jit(controller, p, theta, thetadot)
    steps = _steps_part(sol, 1, controller, p) if save_steps else (None, None, None)
    return NominalResult(
        t=sol.ts[0], theta=theta, thetadot=thetadot, Q_c=d.Q_c, V=d.V, norm_A=d.norm_A,
        lam=d.lam, residual=d.residual, t_steps=steps[0], norm_A_steps=steps[1],
        V_steps=steps[2], stats=_solver_stats(solver, sol), success=success,
        message=str(sol.result), wall_time_s=wall,
    )  # fmt: skip


class UncertainResult(eqx.Module):
    """A coupled nominal + actual run (Sect. 4) sampled at `t`.

    Nominal `theta`, `thetadot`; actual `theta_a`, `thetadot_a`; tracking errors `e`, `edot`
    (Eq. 39), sliding variable `s` (Eq. 40), `Q_c` (applied to both), `Q_u` (Eq. 44), the
    nominal `V` and the actual system's `V_a` (Remark 4), and `beta_required(t)`, the right side
    of Eq. (53) along the run. `stats`, `success`, `message`, `wall_time_s` as for `NominalResult`.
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
    beta_required: Float[Array, " T"]
    stats: dict = eqx.field(static=True)
    success: bool = eqx.field(static=True)
    message: str = eqx.field(static=True)
    wall_time_s: float = eqx.field(static=True)


@eqx.filter_jit
def _uncertain_diagnostics(p, p_actual, controller, smc, ys):
    theta, thetadot, theta_a, thetadot_a = ys

    def one(th, thd, tha, thda):
        d = controller.diagnostics(p, th, thd)
        e, edot = tha - th, thda - thd
        qu = jnp.zeros_like(e) if smc is None else smc(e, edot)
        k = 10.0 if smc is None else smc.k
        s = edot + k * e
        br = beta_required(p, p_actual, k, d.Q_c, th, thd, tha, thda)
        return e, edot, s, d.Q_c, qu, d.V, controller.V(tha, thda), br

    return jax.lax.map(lambda a: one(*a), (theta, thetadot, theta_a, thetadot_a))  # see _diagnose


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
) -> UncertainResult:
    """Simulate the nominal system and the actual (uncertain) one together, Eqs. (46)–(47).

    The actual system starts at the nominal initial state unless `theta_a0`/`thetadot_a0` are
    given (Remark 5). `smc=None` applies $Q^C$ alone to the actual system (to show what $Q^u$
    does). Defaults follow Sect. 4.2: rtol 1e-7, atol 1e-10, 25 s, `Rodas5P`.
    """
    _check_tolerances(rtol, atol, t1)
    if p_actual.n != p.n:
        raise ValueError(f"p_actual: has n = {p_actual.n} bodies, the nominal pendulum has {p.n}.")
    theta0 = _state_vector("theta0", theta0, p.n)
    thetadot0 = _state_vector("thetadot0", thetadot0, p.n, jnp.zeros(p.n))
    theta_a0 = _state_vector("theta_a0", theta_a0, p.n, theta0)
    thetadot_a0 = _state_vector("thetadot_a0", thetadot_a0, p.n, thetadot0)
    solver = Rodas5P() if solver is None else solver
    ss = stepsize_controller or diffrax.PIDController(rtol=rtol, atol=atol)
    ts = jnp.asarray(_default_ts(t1, dt_save) if ts is None else ts, dtype=jnp.float64)
    vf = CoupledVectorField(p, p_actual, controller, smc)
    y0 = (theta0, thetadot0, theta_a0, thetadot_a0)
    sol, wall = _timed_solve((vf, solver, ss, y0, t1, ts, dt0, max_steps, False, progress))
    success = bool(sol.result == diffrax.RESULTS.successful)
    if throw:
        _raise_on_failure(sol, "The coupled nominal + actual solve")
    ys = sol.ys[0]
    e, edot, s, qc, qu, V, V_a, br = _uncertain_diagnostics(p, p_actual, controller, smc, ys)
    return UncertainResult(
        t=sol.ts[0], theta=ys[0], thetadot=ys[1], theta_a=ys[2], thetadot_a=ys[3], e=e,
        edot=edot, s=s, Q_c=qc, Q_u=qu, V=V, V_a=V_a, beta_required=br,
        stats=_solver_stats(solver, sol), success=success, message=str(sol.result),
        wall_time_s=wall,
    )  # fmt: skip
