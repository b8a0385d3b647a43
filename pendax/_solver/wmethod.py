r"""Rosenbrock W-methods with Jacobian reuse across steps, on diffrax's solver API.

A W-method keeps its order with *any* matrix $A$ in place of the Jacobian in
$W = I/(h\gamma) - A$ (Hairer & Wanner, *Solving ODEs II*, Sect. IV.7, "W-methods";
Steihaug & Wolfbrandt 1979), so a Jacobian may serve many steps; only $W$ is refactorised
when $h$ changes. The Jacobian, $\partial f/\partial t$, $f(t_0, y_0)$ (first same as last) and
the reuse bookkeeping travel in diffrax's solver state (`WState`).

**How a step knows the previous one was rejected.** diffrax (0.7, `_integrate.py`) calls
`step` for an attempted step, then lets the step-size controller accept or reject it, and on
rejection *restores the previous solver state* (`jnp.where(keep_step, new, old)` on every leaf).
So a state can never record the attempt that failed: after a rejection `step` receives, from the
same `t0`, exactly the state it received before; comparing `t0` with a stored `t1`, or storing
the `h` tried, sees nothing (both are rolled back). What does differ is the new `h`: after an
accepted step diffrax's `PIDController` never proposes a smaller one (its factor is clipped to
≥ 1; only `dtmax`, a `step_ts`/`jump_ts` clip and the final step to `t1` can shorten it), while a
rejection shrinks the step by at least `safety` = 0.9. So a step shorter than the last accepted
one is a retry (or a clipped step), and the policy refreshes a stale Jacobian then. A retry that
is still at least as long as the last accepted step (the controller first grew the step, then
halved it back) is not detected; it reuses the Jacobian, which is still a correct W-method step.
"""

import dataclasses
from typing import Any, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.lax as lax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .rosenbrock import (
    AbstractRosenbrock,
    RosenbrockTableau,
    _ravel,
    _ravel_like,
    _step_setup,
    _time_local,
    _warn_precision,
)

__all__ = ["AbstractWMethod", "ROS34PW2", "WState"]


class WState(eqx.Module):
    """Solver state of a W-method (a pytree of arrays; batched under `vmap`).

    - `jac` (n, n), `f_t` (n,): ∂f/∂y and ∂f/∂t (of the ravelled real state, unit control) at
      the point of the last refresh.
    - `f0` (n,): f at the current point (first same as last).
    - `h_jac`: step size of the step that last refreshed the Jacobian (or of the first step).
    - `h_prev`: step size of the step that produced this state (the first step's, in `init`).
    - `age`: accepted steps made with `jac` since it was evaluated (0 right after `init`).
    - `num_jacobians`: Jacobian evaluations of the steps diffrax kept, plus the one in `init`.
    """

    jac: Array
    f_t: Array
    f0: Array
    h_jac: Array
    h_prev: Array
    age: Array
    num_jacobians: Array


class AbstractWMethod(AbstractRosenbrock):
    r"""Linearly-implicit Rosenbrock W-method reusing its Jacobian across steps.

    The stage systems are those of `AbstractRosenbrock`, with $W = I/\gamma - hA$ where $A$ is
    the Jacobian stored in the solver state; every step refactorises $W$ (one LU per attempted
    step, as $h$ changes). A step refreshes $A$ (one `jax.jacfwd` and one JVP in $t$ at
    $(t_0, y_0)$) when

    - it has served `max_jacobian_age` accepted steps,
    - $|h|$ differs from the step size of the last refresh by more than a factor
      `step_ratio`, or
    - (`refresh_on_rejection`) the step is a retry of a rejected one with a stale $A$: diffrax
      rolls the solver state back on rejection, so a retry is recognised by a step shorter than
      the last accepted one (module docstring);
    - or after a jump (`made_jump`).

    Dense output: from the stages, order 2 for any $A$ and stiff-aware (`_stiff_dense_output`).
    $f_1 = f(t_1, y_1)$ is the next step's $f_0$ (first same as last). Per attempted step: `s`
    RHS evaluations (stages 2..s and $f_1$), one LU, `s` triangular solves, and a Jacobian only
    on refresh. Counters: `work_stats` / `rosenbrock_stats`.

    Under `vmap` the refresh is a `lax.cond` with a batched predicate, which JAX turns into a
    `select` that evaluates both branches: a vmapped solve pays the Jacobian at every step
    (results are still per-sample and identical to unbatched solves), so reuse saves time only
    in unbatched (or `lax.map`ped) solves.

    **Arguments:**

    - `linear_solver`: as for `AbstractRosenbrock` (default `lineax.LU()`).
    - `max_jacobian_age`: accepted steps a Jacobian may serve (1: a fresh one every step).
    - `step_ratio`: refresh when $|h|/|h_J|$ leaves $[1/r, r]$ (`inf`: never for this reason).
    - `refresh_on_rejection`: refresh a stale Jacobian on a detected retry.
    """

    max_jacobian_age: int = eqx.field(static=True, default=20)
    step_ratio: float = eqx.field(static=True, default=3.0)
    refresh_on_rejection: bool = eqx.field(static=True, default=True)

    def order(self, terms):
        del terms
        return self.tableau.w_order

    def error_order(self, terms):
        del terms
        return self.tableau.w_embedded_order + 1

    def _unit_vf(self, terms, args, unravel, dtype, is_complex, control):
        """f(t, x) as a ravelled real vector: `vf_prod` with a unit control (so `h f` is the
        step's `g`, and a Jacobian of f can serve any h)."""
        one = jnp.ones_like(control)

        def f(t, x):
            out = terms.vf_prod(t, unravel(x), args, one)
            return _ravel_like(out, dtype, is_complex)

        return f

    @staticmethod
    def _derivatives(f, t0, x0):
        """(∂f/∂y, ∂f/∂t) at (t0, x0): one jacfwd at fixed t and one JVP in t."""
        f_t = jax.jvp(lambda t: f(t, x0), (t0,), (jnp.ones_like(t0),))[1]
        return jax.jacfwd(lambda x: f(t0, x))(x0), f_t

    def init(self, terms, t0, t1, y0, args):
        _warn_precision(y0, type(self).__name__)
        control = terms.contr(t0, t1)
        if jnp.shape(control) != ():
            raise ValueError(f"{type(self).__name__} supports ODE terms (a scalar control) only.")
        x0, unravel, is_complex = _ravel(y0)
        with jax.numpy_dtype_promotion("standard"):
            tdtype = jnp.result_type(t0, t1)
        t0 = jnp.asarray(t0, tdtype)
        h_t = jnp.asarray(t1, tdtype) - t0
        f = self._unit_vf(terms, args, unravel, x0.dtype, is_complex, control)
        jac, f_t = self._derivatives(f, t0, x0)
        return WState(
            jac=jac, f_t=f_t, f0=f(t0, x0), h_jac=h_t, h_prev=h_t, age=jnp.array(0),
            num_jacobians=jnp.array(1),
        )  # fmt: skip

    def step(self, terms, t0, t1, y0, args, solver_state: WState, made_jump):
        tab = self.tableau
        state = solver_state
        control, x0, unravel, is_complex, t0, t1, h_t = _step_setup(terms, t0, t1, y0)
        dtype = x0.dtype
        n = x0.shape[0]
        h = h_t.astype(dtype)
        hc = jnp.asarray(control).astype(dtype)  # g = hc * f (hc = h unless time is reversed)
        f = self._unit_vf(terms, args, unravel, dtype, is_complex, control)

        # The reuse policy (see the class docstring): all scalar, so it is cheap and traceable.
        ah, ah_jac, ah_prev = jnp.abs(h_t), jnp.abs(state.h_jac), jnp.abs(state.h_prev)
        refresh = state.age >= self.max_jacobian_age
        if self.step_ratio != float("inf"):
            r = self.step_ratio
            refresh = refresh | (ah > r * ah_jac) | (r * ah < ah_jac)
        if self.refresh_on_rejection:
            # 1e-6: (t0 + h) - t0 rounds h; a retry is at least 10 % shorter (PID safety 0.9).
            refresh = refresh | ((state.age > 0) & (ah < (1 - 1e-6) * ah_prev))
        f0 = state.f0
        if made_jump is not False:
            refresh = refresh | made_jump
            f0 = lax.cond(made_jump, lambda: f(t0, x0), lambda: f0)

        jac, f_t = lax.cond(
            refresh, lambda: self._derivatives(f, t0, x0), lambda: (state.jac, state.f_t)
        )
        w = jnp.eye(n, dtype=dtype) / tab.gamma - hc * jac
        solve = self._solver_for(w, x0)

        prefetch, local = _time_local(terms)

        def g(t, x, data=None):
            if data is None:
                return hc * f(t, x)
            return hc * self._unit_vf(local(data), args, unravel, dtype, is_complex, control)(t, x)

        K, y1_flat, err_flat = self._stages(
            tab, solve, g, t0, h_t, h, x0, hc * f0, hc * f_t, prefetch
        )
        f1 = f(t1, y1_flat)  # the next step's f0
        k_dense = jnp.asarray(tab.H, dtype) @ K

        finite = jnp.all(jnp.isfinite(K)) & jnp.all(jnp.isfinite(f1))
        err_flat = jnp.where(finite, err_flat, jnp.inf)
        result = diffrax.RESULTS.where(finite, diffrax.RESULTS.successful, diffrax.RESULTS.singular)
        new_state = WState(
            jac=jac,
            f_t=f_t,
            f0=f1,
            h_jac=jnp.where(refresh, h_t, state.h_jac),
            h_prev=h_t,
            age=jnp.where(refresh, 1, state.age + 1),
            num_jacobians=state.num_jacobians + refresh.astype(state.num_jacobians.dtype),
        )
        y1 = unravel(y1_flat)
        dense_info = dict(y0=y0, y1=y1, k=jax.vmap(unravel)(k_dense))
        return y1, unravel(err_flat), dense_info, new_state, result

    def work_stats(self, sol: diffrax.Solution) -> dict[str, Any]:
        """Work counters (see `rosenbrock_stats`).

        `lu_factorisations` = `steps` (each attempted step refactorises W);
        `jacobian_evaluations` = the count in the final solver state: the one in `init` plus
        the refreshes of the steps diffrax kept. A rejected step may have refreshed too, but
        diffrax discards its solver state, so that evaluation is not seen:
        `jacobian_evaluations_max` adds `steps_rejected` as the upper bound.
        `rhs_evaluations` = `s` per attempted step + 1 (f0 in `init`) + one per Jacobian (the
        primal of the JVP in t, which `f0` cannot replace; jacfwd's primal is the same point
        and is merged with it), with `rhs_evaluations_max` likewise. All four are `None` unless
        the solve saved its solver state (`diffrax.SaveAt(..., solver_state=True)`).
        """
        stats = sol.stats
        steps = stats["num_steps"]
        rejected = stats["num_rejected_steps"]
        state = sol.solver_state
        jac = None if state is None else state.num_jacobians
        jac_max = None if jac is None else jac + rejected
        rhs = self.tableau.num_stages * steps + 1
        return dict(
            steps=steps,
            steps_accepted=stats["num_accepted_steps"],
            steps_rejected=rejected,
            rhs_evaluations=None if jac is None else rhs + jac,
            rhs_evaluations_max=None if jac is None else rhs + jac_max,
            jacobian_evaluations=jac,
            jacobian_evaluations_max=jac_max,
            lu_factorisations=steps,
        )


def _stiff_dense_output(alpha, Gamma, b) -> np.ndarray:
    r"""Dense-output matrix `H` (1, s) of a W-method from its own stages (no extra RHS).

    With classical stages $k$, the interpolant $y(\theta) = y_0 + \sum_i \beta_i(\theta) k_i$,
    $\beta(\theta) = \theta u + \theta^2 v$, $u + v = b$, is of order 2 for *any* $A$ (the
    W-conditions $\sum\beta_i = \theta$, $\sum\beta_i\alpha_i = \theta^2/2$,
    $\sum\beta_i\gamma_i = 0$, i.e. $Mv = (0, 1/2, 0)$), and the one remaining degree of
    freedom makes it stiff-aware: on $y' = \lambda y$, $A = \lambda$, $h\lambda \to -\infty$ it
    gives $y(\theta)/y_0 \to (1 - \theta)^2$ (monotone decay, as $R(\infty) = 0$ at
    $\theta = 1$). In the Rosenbrock form of `RosenbrockInterpolation` this is `q = 1`,
    $k_0 = -v\Gamma^{-1}U$. (Cubic Hermite from $f_0, f_1$ is an order better on non-stiff
    problems but not stiff-aware: on pendax's closed loop its samples between steps were 20x
    less accurate.)
    """
    alpha, Gamma, b = (np.asarray(x, np.float64) for x in (alpha, Gamma, b))
    s = len(b)
    gamma = Gamma[0, 0]
    M = np.stack([np.ones(s), alpha.sum(1), Gamma.sum(1)])
    # Stage limits k_i/y0 on y' = λy, A = λ, hλ → -∞: -γ k_i = y0 + Σ_{j<i} (α_ij + γ_ij) k_j.
    beta = alpha + np.tril(Gamma, -1)
    kinf = np.zeros(s)
    for i in range(s):
        kinf[i] = -(1 + beta[i, :i] @ kinf[:i]) / gamma
    # v with M v = (0, 1/2, 0) and v·kinf = 1 (then u·kinf = -2: R_θ(∞) = 1 - 2θ + θ²).
    v = np.linalg.lstsq(np.vstack([M, kinf]), np.array([0, 0.5, 0, 1]), rcond=None)[0]
    return (-v @ np.linalg.inv(Gamma))[None]


# Rang & Angermann (2005), BIT Numer. Math. 45:761-787, method ROS34PW2; the same digits as
# OrdinaryDiffEq.jl `ROS34PW2Tableau` (lib/OrdinaryDiffEqRosenbrock/src/generic_rosenbrock.jl).
_G = 4.3586652150845900e-1
_ROS34PW2_CLASSICAL = dict(
    alpha=[
        [0, 0, 0, 0],
        [8.7173304301691801e-1, 0, 0, 0],
        [8.4457060015369423e-1, -1.1299064236484185e-1, 0, 0],
        [0, 0, 1, 0],
    ],
    Gamma=[
        [_G, 0, 0, 0],
        [-8.7173304301691801e-1, _G, 0, 0],
        [-9.0338057013044082e-1, 5.4180672388095326e-2, _G, 0],
        [2.4212380706095346e-1, -1.2232505839045147, 5.4526025533510214e-1, _G],
    ],
    b=[2.4212380706095346e-1, -1.2232505839045147, 1.5452602553351020, _G],
    b_hat=[3.7810903145819369e-1, -9.6042292212423178e-2, 0.5, 2.1793326075422950e-1],
)
_ROS34PW2 = dataclasses.replace(
    RosenbrockTableau.from_alpha_gamma(
        **_ROS34PW2_CLASSICAL, order=3, embedded_order=2, w_order=3, w_embedded_order=2
    ),
    H=_stiff_dense_output(
        _ROS34PW2_CLASSICAL["alpha"], _ROS34PW2_CLASSICAL["Gamma"], _ROS34PW2_CLASSICAL["b"]
    ),
)


class ROS34PW2(AbstractWMethod):
    r"""ROS34PW2: 4-stage, order 3(2), stiffly accurate, L-stable Rosenbrock **W-method**:
    order 3 with any matrix in place of the Jacobian (embedded order 2; the embedded method is
    strongly A-stable with $R(\infty) \approx 0.48$), so Jacobians are reused across steps.

    J. Rang and L. Angermann, "New Rosenbrock W-methods of order 3 for partial differential
    algebraic equations of index 1", *BIT Numer. Math.* 45, 761–787 (2005), method ROS34PW2
    (γ = 0.4358665215084590), transformed to the W form of Hairer & Wanner IV.7 Eq. 7.25 by
    `RosenbrockTableau.from_alpha_gamma`.

    Cost per attempted step: 4 RHS evaluations, one LU factorisation, 4 triangular solves,
    plus a Jacobian when the reuse policy refreshes it (`AbstractWMethod`).
    """

    tableau: ClassVar[RosenbrockTableau] = _ROS34PW2
