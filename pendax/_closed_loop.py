r"""The closed loops of Sects. 3–4 as diffrax vector fields, and the one solve that runs them.

Three loops, each one `eqx.Module` holding the systems and controllers (a pytree, so new
parameter values do not recompile), callable as a diffrax vector field `f(t, y, args)`, with
`observe(t, y, args)` — the diagnostics to save *during* the solve through
`diffrax.SubSaveAt(fn=loop.observe)`, never recomputed afterwards:

- `NominalLoop`: $M\ddot\theta = Q + Q^C$ (Eq. 29 with Eqs. 34/36), $y = (\theta, \dot\theta)$;
  with `controller=None` the free pendulum $M\ddot\theta = Q$ (`forward_dynamics`, $Q^C = 0$);
- `CoupledLoop`: nominal and actual systems together (Eqs. 46–47),
  $y = (\theta, \dot\theta, \theta_a, \dot\theta_a)$, $Q^C$ from the nominal state applied to both
  and $Q^u$ (Eq. 44) to the actual one. The state is the *actual* one, not the error: the error
  formulation loses the tracking error ($\approx 10^{-10}$) to cancellation in a coupled solve;
- `TrackingErrorLoop`: the tracking error $(e_a, \dot e_a)$ of one actual system against a
  nominal run solved beforehand with dense output (Eqs. 46–47, 60) — the form of the sweeps
  and of the uncertain tuner, which keeps the error's ~1e-10 digits because the nominal is
  fixed.

With `integrals=True` the nominal and tracking-error loops carry the running integrals of the
tuning objectives as extra states, $y = (y_{loop}, I)$: $\dot I = (\|Q^C\|^2, tV)$ for the
nominal loop, $(\|e_a\|^2, \|Q^u\|^2)$ for the tracking error — exact to the solver's
tolerance, not quadratures.

Both stiff loops (the nominal one as it converges, the Jacobian growing like $1/|A|$; the
coupled one from $t = 0$, $\beta/\varepsilon = 10^9$) are solved by `solve_loop`, the one
`diffrax.diffeqsolve` of pendax, with the linearly-implicit `Rodas5P` by default.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._control import ControlDiagnostics, LyapunovController, SlidingModeController
from ._damping import dissipation_rate
from ._dynamics import energy, forward_dynamics
from ._nominal_drive import NominalDrive, exact_drive
from ._pendulum import Pendulum
from ._robust import beta_required
from ._solver import (
    AbstractRosenbrock,
    MonitoredSteps,
    QuantizedSteps,
    Rodas5P,
    rosenbrock_stats,
)
from ._solver.replay import replay_steps, stop_gradients

__all__ = [
    "NominalLoop",
    "free_diagnostics",
    "CoupledLoop",
    "TrackingErrorLoop",
    "SimulationError",
    "FAILURE_HINTS",
    "solve_loop",
    "solver_stats",
    "raise_on_failure",
]


class NominalLoop(eqx.Module):
    r"""The nominal closed loop $\dot y = (\dot\theta, M^{-1}(Q + Q^C))$ (Eq. 29 with Eq. 34/36).

    **Fields:** `p` (the `Pendulum`), `controller` (a `LyapunovController`, or None for the
    free pendulum $M\ddot\theta = Q$: `forward_dynamics`, and every controller quantity
    zero, `free_diagnostics`), `integrals` (static; carry $I = \int(\|Q^C\|^2, tV)\,dt$ as a
    second state, module docstring), `mechanics` (static; `observe` also returns the
    mechanical `energy` $T + U$ and the hinges' `dissipation` rate, Eqs. 24-27).
    """

    p: Pendulum
    controller: LyapunovController | None
    integrals: bool = eqx.field(static=True, default=False)
    mechanics: bool = eqx.field(static=True, default=False)

    def _state(self, y):
        return y[0] if self.integrals else y

    def _diagnostics(self, theta, thetadot) -> ControlDiagnostics:
        if self.controller is None:
            return free_diagnostics(self.p, theta, thetadot)
        return self.controller.diagnostics(self.p, theta, thetadot)

    def __call__(self, t, y, args):
        theta, thetadot = self._state(y)
        d = self._diagnostics(theta, thetadot)
        rates = (thetadot, d.thetadd)
        if not self.integrals:
            return rates
        return rates, jnp.stack([d.Q_c @ d.Q_c, t * d.V])

    def observe(self, t, y, args) -> dict[str, Array]:
        """`theta`, `thetadot`, `Q_c`, `V`, `norm_A`, `lam`, `residual` ($A\\ddot\\theta - b$),
        `slide` (the sliding guard's weight $\\sigma$); with `mechanics` also `energy` and
        `dissipation`."""
        theta, thetadot = self._state(y)
        d = self._diagnostics(theta, thetadot)
        out = dict(
            theta=theta, thetadot=thetadot, Q_c=d.Q_c, V=d.V, norm_A=d.norm_A, lam=d.lam,
            residual=d.residual, slide=d.slide,
        )  # fmt: skip
        if self.mechanics:
            out.update(
                energy=energy(self.p, theta, thetadot),
                dissipation=dissipation_rate(self.p, thetadot),
            )
        return out

    def approach(self, t, y, args) -> Float[Array, ""]:
        r"""$\log(\rho^2 + w^2)$, the sliding guard's scale-free distance $\rho$ from $A = 0$
        (`AbstractLyapunov.sliding_motion`) against its band $w$ = `slide_width`: the
        coordinate in which `solve_loop(approach_limit=...)` resolves the approach to the
        manifold and the hand-over. 0 without a controller or with another guard."""
        c = self.controller
        if c is None or c.guard != "slide":
            return jnp.zeros(())
        theta, thetadot = self._state(y)
        _, rho2, _ = c.V.sliding_motion(theta, thetadot, 0.0)
        return jnp.log(rho2 + c.slide_width**2)

    def observe_manifold(self, t, y, args) -> dict[str, Array]:
        """`norm_A` and `V` alone (for saving at every step: the minimum of |A| is sharp)."""
        theta, thetadot = self._state(y)
        d = self._diagnostics(theta, thetadot)
        return dict(norm_A=d.norm_A, V=d.V)


def free_diagnostics(p: Pendulum, theta: Array, thetadot: Array) -> ControlDiagnostics:
    """`ControlDiagnostics` of the uncontrolled pendulum: `thetadd` = $M^{-1}Q$
    (`forward_dynamics`), no torque, and every controller quantity (`V`, `A`, `b`, `norm_A`,
    `lam`, `residual`, `slide`) zero — there is no V."""
    z = jnp.zeros((), jnp.float64)
    zn = jnp.zeros_like(thetadot)
    return ControlDiagnostics(z, zn, z, z, z, zn, forward_dynamics(p, theta, thetadot), z, z)


def _sliding_gain(smc: SlidingModeController | None):
    return 10.0 if smc is None else smc.k


class CoupledLoop(eqx.Module):
    r"""Nominal and actual systems together (Eqs. 46–47),
    $y = (\theta, \dot\theta, \theta_a, \dot\theta_a)$.

    **Fields:** `p`, `p_actual` (nominal and actual `Pendulum`), `controller` (nominal
    `LyapunovController`: $Q^C$ from the nominal state, applied to both), `smc` (the add-on
    $Q^u = -\beta s/\varepsilon$ on the actual system, or None), `certificate` (static;
    `observe` also evaluates the right side of Eq. 53).
    """

    p: Pendulum
    p_actual: Pendulum
    controller: LyapunovController
    smc: SlidingModeController | None
    certificate: bool = eqx.field(static=True, default=True)

    def _forces(self, y):
        theta, thetadot, theta_a, thetadot_a = y
        d = self.controller.diagnostics(self.p, theta, thetadot)
        e, edot = theta_a - theta, thetadot_a - thetadot
        q_u = jnp.zeros_like(e) if self.smc is None else self.smc(e, edot)
        return d, e, edot, q_u

    def __call__(self, t, y, args):
        theta, thetadot, theta_a, thetadot_a = y
        d, e, edot, q_u = self._forces(y)
        thetadd_a = forward_dynamics(self.p_actual, theta_a, thetadot_a, d.Q_c + q_u)
        return thetadot, d.thetadd, thetadot_a, thetadd_a

    def observe(self, t, y, args) -> dict[str, Array]:
        """Nominal `theta`, `thetadot`, actual `theta_a`, `thetadot_a`, errors `e`, `edot`
        (Eq. 39), `s` (Eq. 40), `Q_c`, `Q_u` (Eq. 44), `V`, `V_a` (V of the actual state,
        Remark 4), `norm_A` and, with `certificate`, `beta_required` (Eq. 53's right side)."""
        theta, thetadot, theta_a, thetadot_a = y
        d, e, edot, q_u = self._forces(y)
        out = dict(
            theta=theta, thetadot=thetadot, theta_a=theta_a, thetadot_a=thetadot_a, e=e,
            edot=edot, s=edot + _sliding_gain(self.smc) * e, Q_c=d.Q_c, Q_u=q_u, V=d.V,
            V_a=self.controller.V(theta_a, thetadot_a), norm_A=d.norm_A,
        )  # fmt: skip
        if self.certificate:
            out["beta_required"] = beta_required(
                self.p, self.p_actual, _sliding_gain(self.smc), d.Q_c, theta, thetadot, theta_a,
                thetadot_a,
            )  # fmt: skip
        return out


TRACKING_STATS = ("max_abs_e", "max_abs_edot", "max_norm_s", "peak_abs_Qu", "beta_required")
"""What `TrackingErrorLoop.observe` returns at each step, in this order."""


ERROR_DT0 = 1e-6
"""The first step of a tracking-error solve (`TrackingErrorLoop`): e starts at 0, and the
sliding-mode add-on's rate β/ε (1e9 /s with the paper's ε, β) sets how fast it moves."""


class _GivenNominal(eqx.Module):
    """A `TrackingErrorLoop` at one time, with the nominal run there given (`time_data`)."""

    loop: TrackingErrorLoop
    nominal_at_t: tuple

    def __call__(self, t, y, args):
        return self.loop.given_nominal(self.nominal_at_t, y)


class TrackingErrorLoop(eqx.Module):
    r"""Tracking-error dynamics of one actual system against a fixed nominal run,
    $y = (e_a, \dot e_a)$:
    $\ddot e_a = M_a^{-1}(Q_a + Q^C + Q^u) - M^{-1}(Q + Q^C)$ at $\theta_a = \theta(t) + e_a$,
    with the nominal state $\theta(t)$ from `nominal` (a `diffrax.Solution` of `NominalLoop`,
    with or without its integrals, saved with dense output). With `integrals` (static) the state
    is $(y, I)$, $\dot I = (\|e_a\|^2, \|Q^u\|^2)$ (the tuner's `track` and `Qu`).
    With a `drive` (`tabulate_drive(nominal, p, controller)`, as the sweeps pass) the nominal
    state, $Q^C$ and $M^{-1}(Q + Q^C)$ come from its series, not from the controller.
    """

    nominal: diffrax.Solution
    p: Pendulum
    p_actual: Pendulum
    controller: LyapunovController
    smc: SlidingModeController
    integrals: bool = eqx.field(static=True, default=False)
    drive: NominalDrive | None = None

    def time_data(self, t):
        """`(theta, thetadot, Q_c, thetadd)` of the nominal run at `t`: what the field reads at
        `t` alone (`at_data` takes it back). A Rosenbrock step reads it at its stage times
        before its stage scan (`pendax._solver.rosenbrock`)."""
        if self.drive is not None:
            return self.drive.evaluate(t)
        return exact_drive(self.nominal, self.p, self.controller, t)

    def _state(self, y):
        return y[0] if self.integrals else y

    def __call__(self, t, y, args):
        return self.given_nominal(self.time_data(t), y)

    def given_nominal(self, nominal_at_t, y):
        """The field at the nominal run's `(theta, thetadot, Q_c, thetadd)` of its time."""
        theta, thetadot, q_c, thetadd = nominal_at_t
        e, edot = self._state(y)
        q_u = self.smc(e, edot)
        eddot = forward_dynamics(self.p_actual, theta + e, thetadot + edot, q_c + q_u) - thetadd
        if not self.integrals:
            return edot, eddot
        return (edot, eddot), jnp.stack([e @ e, q_u @ q_u])

    def at_data(self, data) -> _GivenNominal:
        return _GivenNominal(self, data)

    def observe(self, t, y, args) -> Float[Array, " 5"]:
        """The `TRACKING_STATS` at `(t, y)`: max |e_a|, max |ė_a|, ‖s‖, max |Q^u| and the
        right side of Eq. (53)."""
        theta, thetadot, q_c, thetadd = self.time_data(t)
        e, edot = self._state(y)
        q_u = self.smc(e, edot)
        beta = beta_required(self.p, self.p_actual, self.smc.k, q_c, theta, thetadot, theta + e,
                             thetadot + edot, thetadd)  # fmt: skip
        return jnp.stack([
            jnp.max(jnp.abs(e)), jnp.max(jnp.abs(edot)),
            jnp.linalg.norm(self.smc.sliding_variable(e, edot)), jnp.max(jnp.abs(q_u)), beta,
        ])  # fmt: skip

    def observe_errors(self, t, y, args) -> dict[str, Array]:
        """`e` ($e_a$), `edot` and `Q_u` (Eq. 44) at `(t, y)`."""
        e, edot = self._state(y)
        return dict(e=e, edot=edot, Q_u=self.smc(e, edot))


def solve_loop(
    loop,
    y0,
    t1: float,
    *,
    saveat: diffrax.SaveAt,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = 1e-7,
    atol: float = 1e-9,
    dtmax: float | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    dt0: float | None = 1e-4,
    max_steps: int = 200_000,
    adjoint: diffrax.AbstractAdjoint | None = None,
    progress: bool = False,
    replay: bool = False,
    approach_limit: float | None = None,
    step_levels: int | None = None,
) -> diffrax.Solution:
    r"""Solve a closed loop over $[0, t_1]$: the one `diffrax.diffeqsolve` of pendax.

    Pure and traceable (jit, vmap, grad); never raises on a failed solve (`throw=False`:
    read `sol.result`, or call `raise_on_failure`).

    **Arguments:**

    - `loop`: a vector field `f(t, y, args)` (`NominalLoop`, `CoupledLoop`, `TrackingErrorLoop`).
    - `y0`: the initial state, a pytree like the loop's `y`.
    - `t1`: the horizon (s).
    - `saveat`: a `diffrax.SaveAt`; save the diagnostics during the solve with
      `diffrax.SubSaveAt(ts=..., fn=loop.observe)`.
    - `solver`: default `Rodas5P()` (stiff, exact Jacobian).
    - `rtol`, `atol`, `dtmax`: of the default `diffrax.PIDController`; or a whole
      `stepsize_controller`.
    - `dt0`, `max_steps`: the first step and the step budget.
    - `adjoint`: default `diffrax.RecursiveCheckpointAdjoint()`; `diffrax.ForwardMode()` for
      forward-mode gradients.
    - `progress`: diffrax's `TqdmProgressMeter` on the step loop.
    - `replay`: for reverse-mode gradients, solve twice: adaptively without tangents, then
      through the accepted steps of that solve (`ReplaySteps`), differentiated. The values are
      those of the adaptive solve to round-off and the gradient is the derivative through its
      frozen steps, as in forward mode; the returned `result` and `stats` are the adaptive
      solve's. The first solve cuts the tangents of `loop`'s array leaves and `y0`; a loop
      that closes over traced values instead (not an `eqx.Module`) gets the same gradient,
      but through a first solve that is differentiated too.
    - `approach_limit`: also limit each step so that `loop.approach` (`NominalLoop`: the
      log-distance from A = 0) changes by at most this much (`MonitoredSteps`): the approach
      to the manifold, where the Jacobian grows like $1/|A|$, is then resolved for gradients
      and not only for the state, and the steps there no longer depend on the round-off of
      the error estimate (docs/tuning.md). The tuner's nominal solve uses it.
    - `step_levels`: round every step down to one of this many sizes per octave
      (`QuantizedSteps`), so that two compiled programs of the solve (jit or not, forward or
      reverse mode) take the same steps bit for bit and a gradient through them is the same
      to round-off (docs/tuning.md). The tuner's solves use it (`TUNE_STEP_LEVELS`).

    **Returns:** the `diffrax.Solution`.
    """
    solver = Rodas5P() if solver is None else solver
    controller = stepsize_controller or diffrax.PIDController(rtol=rtol, atol=atol, dtmax=dtmax)
    if approach_limit is not None:
        controller = MonitoredSteps(controller, loop.approach, approach_limit)
    if step_levels is not None:
        controller = QuantizedSteps(controller, step_levels)
    meter = diffrax.TqdmProgressMeter() if progress else diffrax.NoProgressMeter()

    def solve(f, y0, dt0, saveat, controller, adjoint):
        return diffrax.diffeqsolve(
            diffrax.ODETerm(f), solver, 0.0, t1, dt0, y0, saveat=saveat,
            stepsize_controller=controller, adjoint=adjoint, max_steps=max_steps, throw=False,
            progress_meter=meter,
        )  # fmt: skip

    adjoint = adjoint or diffrax.RecursiveCheckpointAdjoint()
    if not replay:
        return solve(loop, y0, dt0, saveat, controller, adjoint)
    steps = diffrax.SaveAt(subs=diffrax.SubSaveAt(steps=True, fn=_no_value))
    first = solve(stop_gradients(loop), stop_gradients(y0), dt0, steps, controller, adjoint)
    sol = solve(loop, y0, None, saveat, replay_steps(first, t1), adjoint)
    return eqx.tree_at(lambda s: (s.result, s.stats), sol, (first.result, first.stats))


def _no_value(t, y, args):
    return jnp.zeros((), jnp.result_type(t))


def solver_stats(solver: diffrax.AbstractSolver, sol: diffrax.Solution) -> dict[str, Array]:
    """Work counters of a solve (arrays; batched under `vmap`): `steps`, `steps_accepted`,
    `steps_rejected` and, for a Rosenbrock solver, `rhs_evaluations`, `jacobian_evaluations`,
    `lu_factorisations` (`rosenbrock_stats`)."""
    if isinstance(solver, AbstractRosenbrock):
        return rosenbrock_stats(solver, sol)
    st = sol.stats
    return dict(
        steps=st["num_steps"],
        steps_accepted=st["num_accepted_steps"],
        steps_rejected=st["num_rejected_steps"],
    )


class SimulationError(RuntimeError):
    """A closed-loop solve failed; the message says why and what to try."""


FAILURE_HINTS = (
    (
        diffrax.RESULTS.max_steps_reached,
        "increase `max_steps`. With the default guard='slide' the paper's loops need under "
        "1,000 steps at any rtol from 1e-3 to 1e-10; a run that needs far more is either on "
        "guard='tikhonov'/'exact' (which crawl through the A = 0 layer: use 'slide') or is "
        "stiff for another reason (check the gains, the start state's size and rtol/atol)",
    ),
    (
        diffrax.RESULTS.dt_min_reached,
        "the step size collapsed: the closed loop may be singular here (A = 0); use the "
        "controller's default guard='slide', or increase its `delta`",
    ),
    (
        diffrax.RESULTS.singular,
        "a stage solve was non-finite; check the parameters and the initial state, or "
        "increase the controller's `delta`",
    ),
)
"""What to try for each way a closed-loop solve fails: (diffrax `RESULTS` member, hint)."""

_DEFAULT_HINT = "try a smaller rtol/atol, a larger max_steps, or another solver"


def raise_on_failure(result: diffrax.RESULTS, what: str) -> None:
    """Raise `SimulationError` naming `what`, diffrax's reason and a hint, unless `result` is
    `RESULTS.successful` (a concrete, unbatched result)."""
    if bool(result == diffrax.RESULTS.successful):
        return
    hint = next((h for r, h in FAILURE_HINTS if bool(result == r)), _DEFAULT_HINT)
    reason = str(diffrax.RESULTS[result]).strip() or "unsuccessful"
    raise SimulationError(f"{what} failed: {reason} Hint: {hint}.")
