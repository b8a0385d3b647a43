r"""Gradient-based tuning of the controller gains (the one module that imports optax).

The gains are those of the quadratic Lyapunov function (Eq. 35, corrected cross term),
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
  singular manifold $A = 0$ (NOTES.md: $a_2V = \frac12|A|^2 + \frac12c|e|^2$), and
  $\operatorname{softmin}_\kappa r = -\frac1\kappa\log\frac1N\sum_j e^{-\kappa r(t_j)}$
  (`kappa_singular`, default 50). The mean inside the log makes it also count *how long* the
  run stays near $A = 0$, which gives a useful gradient even while the run slides along it;
- uncertain system only (`uncertain=True`): `"track"` $\int_0^T\|e_a\|^2dt$ and
  `"Qu"` $\int_0^T\|Q^u\|^2dt$ (Eqs. 39, 44);
- any user function `extra(traj, gains) -> scalar` of the `Trajectory` and the gains dict
  (added to the weighted sum; it must be JAX-traceable).

The integrals are not quadratures: the state is augmented with the running integrals, so
they are exact to the solver's tolerance. The smooth max/min use the saved grid
(`n_save` points, default 301 over $[0, T]$).

**Gradients** go through the solver's internal numerics ("discretise then optimise"; the
step-size choice is not differentiated, as in diffrax). The default reverse mode uses
`diffrax.RecursiveCheckpointAdjoint`: for one system it keeps one checkpoint per step (up to
4,096, a few kB each; `checkpoints=`), so the backward pass recomputes each step once; for a
batch, a logarithmic number (diffrax's default), so memory stays small over many samples. It
works with any diffrax solver, the Rosenbrock ones included (`BacksolveAdjoint` would
integrate an adjoint ODE backwards through the stiff, nearly singular closed loop, which is
both inexact and unstable here). `mode="forward"` uses `diffrax.ForwardMode` and
`jax.jacfwd`: one tangent per tuned gain, cheaper for a handful of gains and no
checkpointing at all.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from ._control import LyapunovController, SlidingModeController
from ._dynamics import forward_dynamics
from ._lyapunov import QuadraticLyapunov
from ._paper import paper_case
from ._pendulum import PAPER_DENSITY, Pendulum, _concrete, paper_pendulum
from ._solver import Rodas5P

__all__ = [
    "GAIN_NAMES",
    "OBJECTIVE_TERMS",
    "GainMap",
    "TuningProblem",
    "Trajectory",
    "TuningError",
    "TuningResult",
    "PRESETS",
    "controllers",
    "make_problem",
    "sample_actual_pendulums",
    "trajectory",
    "objective_terms",
    "make_objective",
    "value_and_grad",
    "tune",
    "run_tuning_report",
]

GAIN_NAMES = ("a1", "a2", "a12", "alpha", "k", "eps", "beta")
"""Every gain a `GainMap` knows: Lyapunov (Eq. 35) and sliding-mode (Eqs. 40, 44)."""

OBJECTIVE_TERMS = ("effort", "peak", "settle", "terminal", "singular", "track", "Qu")
"""The built-in objective terms (module docstring)."""

_UNCERTAIN_TERMS = ("track", "Qu")


# ----------------------------------------------------------------------------------------
# Feasible parametrisation
# ----------------------------------------------------------------------------------------


def _softplus(z):
    return jnp.logaddexp(z, 0.0)


def _softplus_inv(x):
    x = jnp.asarray(x, jnp.float64)
    return x + jnp.log(-jnp.expm1(-x))


def _logit(u):
    u = jnp.asarray(u, jnp.float64)
    return jnp.log(u) - jnp.log1p(-u)


class GainMap(eqx.Module):
    r"""The map from unconstrained coordinates $z$ (a dict over `GAIN_NAMES`, one real scalar
    each) to gains that are always feasible, and its inverse `to_z`.

    - positive gains ($a_1, a_2, k, \varepsilon, \beta$): $g = g_{min} + \mathrm{softplus}(z)$
      with $g_{min}$ = `floor` (default 1e-8, so that $g > 0$ survives underflow), or, with
      user bounds `bounds[name] = (lo, hi)`, $g = lo + (hi - lo)\,\sigma(z)$ ($0 < lo < hi$);
    - $a_{12} = \rho\sqrt{a_1a_2}$ with $\rho = \rho_{lo} + (\rho_{hi} - \rho_{lo})\sigma(z)$,
      default $(\rho_{lo}, \rho_{hi}) = (10^{-6}, 1 - 10^{-6})$ (`bounds["rho"]` narrows it):
      $a_1a_2 > a_{12}^2$ always (V positive definite), and $a_{12} > 0$ so that the tied
      $\alpha = 2a_{12}/a_2 > 0$ (a $\tanh$ map would allow $a_{12} \le 0$, i.e. $\alpha \le 0$);
    - $\alpha$: tied, $\alpha = 2a_{12}/a_2$ (the consistent value, Sect. 3.2; its coordinate
      is ignored), unless `free_alpha=True`: then $\alpha = (2a_{12}/a_2)\,s$ with
      $s = s_{lo} + (1 - s_{lo})\sigma(z)$, default $s_{lo} = 10^{-3}$ (`bounds["alpha_ratio"]`).
      Below the consistent value the constraint $A\ddot\theta = b$ is inconsistent *on*
      $A = 0$ ($b = (2a_{12}/a_2 - \alpha)V > 0$ there), so such an $\alpha$ is only usable by
      a run that stays off the singular manifold — which is what the `"singular"` objective
      looks for. Both ends of the ratio range lie at $z = \pm\infty$, so `to_z` starts a
      ratio at an end (e.g. the tied $\alpha$) 0.1 % of the range inside it.

    Note: the nominal closed loop is invariant under $(a_1, a_2, a_{12}) \to s(a_1, a_2, a_{12})$
    (V scales, $Q^C$ does not; only the tiny guard $\mu = \delta V$ sees it), so only
    $a_1/a_2$ and $\rho$ matter: `tune` leaves $a_2$ fixed by default.
    """

    free_alpha: bool = eqx.field(static=True, default=False)
    bounds: tuple = eqx.field(static=True, default=())
    floor: float = eqx.field(static=True, default=1e-8)

    def __init__(
        self,
        free_alpha: bool = False,
        bounds: Mapping[str, tuple[float, float]] | None = None,
        floor: float = 1e-8,
    ):
        bounds = dict(bounds or {})
        for nm, b in bounds.items():
            if nm not in ("a1", "a2", "k", "eps", "beta", "rho", "alpha_ratio"):
                raise ValueError(
                    f"bounds: unknown key {nm!r} (bound a12 through 'rho' = a12/sqrt(a1*a2) "
                    "and a free alpha through 'alpha_ratio' = alpha/(2*a12/a2))."
                )
            lo, hi = (float(x) for x in b)
            unit = nm in ("rho", "alpha_ratio")
            if not (0 < lo < hi) or (unit and hi > 1):
                raise ValueError(
                    f"bounds[{nm!r}]: need 0 < lo < hi{' <= 1' if unit else ''}, got {b}."
                )
        if not floor > 0:
            raise ValueError(f"floor: must be positive, got {floor}.")
        self.free_alpha = bool(free_alpha)
        self.bounds = tuple(sorted((k, (float(v[0]), float(v[1]))) for k, v in bounds.items()))
        self.floor = float(floor)

    def _bound(self, name):
        return dict(self.bounds).get(name)

    def _pos(self, name, z):
        b = self._bound(name)
        if b is None:
            return self.floor + _softplus(z)
        return b[0] + (b[1] - b[0]) * jax.nn.sigmoid(z)

    def _pos_inv(self, name, g):
        b = self._bound(name)
        if b is None:
            return _softplus_inv(g - self.floor)
        return _logit((g - b[0]) / (b[1] - b[0]))

    def _unit(self, name, z, default):
        lo, hi = self._bound(name) or default
        return lo + (hi - lo) * jax.nn.sigmoid(z)

    def _unit_inv(self, name, u, default):
        lo, hi = self._bound(name) or default
        return _logit((u - lo) / (hi - lo))

    def to_gains(self, z: Mapping[str, Array]) -> dict[str, Array]:
        """All gains (dict over `GAIN_NAMES`) from the coordinates `z` (traceable)."""
        z = {k: jnp.asarray(z[k], jnp.float64) for k in GAIN_NAMES}
        g = {}
        for nm in ("a1", "a2", "k", "eps", "beta"):
            g[nm] = self._pos(nm, z[nm])
        rho = self._unit("rho", z["a12"], _RHO)
        g["a12"] = rho * jnp.sqrt(g["a1"] * g["a2"])
        alpha_c = 2 * g["a12"] / g["a2"]
        if self.free_alpha:
            g["alpha"] = alpha_c * self._unit("alpha_ratio", z["alpha"], _ALPHA_RATIO)
        else:
            g["alpha"] = alpha_c
        return {k: g[k] for k in GAIN_NAMES}

    def to_z(self, gains: Mapping[str, float]) -> dict[str, Array]:
        """The coordinates of feasible `gains` (missing ones: the paper's; `alpha` missing or
        None: tied). Raises `ValueError` for infeasible gains."""
        g = _complete_gains(gains)
        z = {}
        for nm in ("a1", "a2", "k", "eps", "beta"):
            z[nm] = self._pos_inv(nm, g[nm])
        z["a12"] = self._unit_inv("rho", g["a12"] / jnp.sqrt(g["a1"] * g["a2"]), _RHO)
        if self.free_alpha:
            lo, hi = self._bound("alpha_ratio") or _ALPHA_RATIO
            ratio = g["alpha"] / (2 * g["a12"] / g["a2"])
            # the top of the range (the consistent alpha, by default) is at z = +inf, where
            # the gradient vanishes: start a hair inside it instead
            ratio = jnp.clip(ratio, lo + 1e-3 * (hi - lo), hi - 1e-3 * (hi - lo))
            z["alpha"] = self._unit_inv("alpha_ratio", ratio, _ALPHA_RATIO)
        else:
            z["alpha"] = jnp.asarray(0.0)
        return {k: z[k] for k in GAIN_NAMES}


_RHO = (1e-6, 1 - 1e-6)
_ALPHA_RATIO = (1e-3, 1.0)


_DEFAULT_GAINS = dict(a1=1.0, a2=1.0, a12=0.5, k=10.0, eps=1e-4, beta=1e5)


def _complete_gains(g: Mapping[str, float]) -> dict:
    """Every gain, missing ones the paper's; checked for feasibility when concrete."""
    for k in g:
        if k not in GAIN_NAMES:
            raise ValueError(f"gains: unknown gain {k!r}; known: {GAIN_NAMES}.")
    out = {k: jnp.asarray(g.get(k, v), jnp.float64) for k, v in _DEFAULT_GAINS.items()}
    alpha = g.get("alpha")
    out["alpha"] = 2 * out["a12"] / out["a2"] if alpha is None else jnp.asarray(alpha, jnp.float64)
    c = {k: _concrete(v) for k, v in out.items()}
    if all(v is not None for v in c.values()):
        a1, a2, a12 = (float(c[k]) for k in ("a1", "a2", "a12"))
        if not (a1 > 0 and a2 > 0 and a12 > 0 and a1 * a2 > a12**2):
            raise ValueError(
                "gains: need a1 > 0, a2 > 0 and 0 < a12 < sqrt(a1*a2) (V positive definite, "
                f"alpha = 2*a12/a2 > 0), got a1={a1}, a2={a2}, a12={a12}."
            )
        for k in ("k", "eps", "beta"):
            if not (np.isfinite(float(c[k])) and float(c[k]) > 0):
                raise ValueError(f"gains: {k} must be positive and finite, got {float(c[k])}.")
        al = float(c["alpha"])
        if not (0 < al <= 2 * a12 / a2 * (1 + 1e-12)):
            raise ValueError(
                f"gains: alpha must lie in (0, 2*a12/a2] = (0, {2 * a12 / a2}], got {al}."
            )
    return out


# ----------------------------------------------------------------------------------------
# The differentiable solve
# ----------------------------------------------------------------------------------------


class TuningProblem(eqx.Module):
    """What is solved for each gain value: the nominal pendulum `p`, the actual one(s)
    `p_actual` (uncertain only; a batch of pendulums with a leading axis for robust tuning,
    see `sample_actual_pendulums`), the start `theta0` at rest, the target `theta_f`, the
    horizon `t1`, the save grid `ts`, the A = 0 guard `delta`, tolerances, `max_steps`,
    the first step `dt0`, the gradient `mode` ("reverse" or "forward") and, for reverse mode,
    the number of step-loop `checkpoints` (None: diffrax's logarithmic default)."""

    p: Pendulum
    p_actual: Pendulum | None
    theta0: Float[Array, " n"]
    theta_f: Float[Array, " n"]
    ts: Float[Array, " T"]
    delta: Float[Array, ""]
    t1: float = eqx.field(static=True)
    uncertain: bool = eqx.field(static=True)
    batched: bool = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    dt0: float = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    kappa_peak: float = eqx.field(static=True)
    kappa_singular: float = eqx.field(static=True)
    checkpoints: int | None = eqx.field(static=True, default=None)


def sample_actual_pendulums(
    n: int = 10,
    samples: int = 16,
    seed: int = 0,
    density: float = PAPER_DENSITY,
    spread: float = 150.0,
) -> Pendulum:
    """`samples` actual pendulums with per-body densities uniform in density ± spread
    (default 7850 ± 150 kg/m³, the range of Sect. 4.2), stacked on a leading axis (vmap)."""
    rng = np.random.default_rng(seed)
    rho = jnp.asarray(rng.uniform(density - spread, density + spread, (samples, n)))
    return jax.vmap(lambda r: paper_pendulum(n, densities=r))(rho)


def make_problem(
    case: str = "i",
    n: int = 10,
    t1: float = 2.0,
    *,
    uncertain: bool = False,
    p_actual: Pendulum | None = None,
    samples: int = 0,
    seed: int = 0,
    n_save: int = 301,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 20_000,
    dt0: float | None = None,
    delta: float | None = None,
    mode: str = "reverse",
    kappa_peak: float = 1.0,
    kappa_singular: float = 50.0,
    checkpoints: int | None | str = "auto",
) -> TuningProblem:
    """A `TuningProblem` for the paper's case `case` with `n` bodies over [0, `t1`].

    `uncertain=True` solves the coupled nominal + actual system (Eqs. 46–47) with the paper's
    actual densities, or `p_actual`, or (`samples > 0`) a batch of `samples` random ones
    (`sample_actual_pendulums`, robust tuning: the objective is the batch mean). Defaults:
    the paper's tolerances (rtol 1e-7; atol 1e-9 nominal, 1e-10 uncertain). `checkpoints`
    (reverse mode): `"auto"` (one per step up to 4,096 for a single system, diffrax's
    logarithmic default for a batch), an integer, or None (diffrax's default).
    """
    if mode not in ("reverse", "forward"):
        raise ValueError(f"mode: must be 'reverse' or 'forward', got {mode!r}.")
    if not (np.isfinite(t1) and t1 > 0):
        raise ValueError(f"t1: must be positive, got {t1}.")
    pc = paper_case(case, n=n)
    batched = False
    if uncertain:
        if samples > 0:
            p_actual = sample_actual_pendulums(n, samples, seed)
            batched = True
        elif p_actual is None:
            p_actual = pc.p_actual
    else:
        p_actual = None
    return TuningProblem(
        p=pc.p,
        p_actual=p_actual,
        theta0=pc.theta0,
        theta_f=jnp.full((n,), pc.theta_final),
        ts=jnp.linspace(0.0, t1, n_save),
        delta=jnp.asarray(pc.controller.delta if delta is None else delta, jnp.float64),
        t1=float(t1),
        uncertain=bool(uncertain),
        batched=batched,
        rtol=float(rtol if rtol is not None else pc.rtol),
        atol=float(atol if atol is not None else (pc.atol_uncertain if uncertain else pc.atol)),
        max_steps=int(max_steps),
        dt0=float(dt0 if dt0 is not None else (1e-6 if uncertain else 1e-4)),
        mode=mode,
        kappa_peak=float(kappa_peak),
        kappa_singular=float(kappa_singular),
        checkpoints=_checkpoints(checkpoints, batched, max_steps),
    )


def _checkpoints(checkpoints, batched: bool, max_steps: int) -> int | None:
    """ "auto": one checkpoint per step up to 4,096 for a single system (a few kB each: the
    backward pass then recomputes every step once instead of O(log n) times), diffrax's
    logarithmic default for a batch (memory × samples)."""
    if checkpoints == "auto":
        return None if batched else min(int(max_steps), 4096)
    ok = checkpoints is None or (
        isinstance(checkpoints, (int, np.integer)) and not isinstance(checkpoints, bool)
        and checkpoints >= 1
    )  # fmt: skip
    if not ok:
        raise ValueError(
            f"checkpoints: must be a positive integer, None or 'auto', got {checkpoints!r}."
        )
    return None if checkpoints is None else int(checkpoints)


def controllers(gains: Mapping[str, Array], problem: TuningProblem):
    """The `LyapunovController` and `SlidingModeController` for `gains` (traceable)."""
    V = QuadraticLyapunov(problem.theta_f, gains["a1"], gains["a2"], gains["a12"], gains["alpha"])
    ctrl = LyapunovController(V, delta=problem.delta)
    smc = SlidingModeController(gains["k"], gains["eps"], gains["beta"])
    return ctrl, smc


class _AugNominal(eqx.Module):
    p: Pendulum
    controller: LyapunovController

    def __call__(self, t, y, args):
        th, thd, _ = y
        d = self.controller.diagnostics(self.p, th, thd)
        return thd, d.thetadd, jnp.stack([d.Q_c @ d.Q_c, t * d.V])


class _AugCoupled(eqx.Module):
    p: Pendulum
    p_actual: Pendulum
    controller: LyapunovController
    smc: SlidingModeController

    def __call__(self, t, y, args):
        th, thd, tha, thda, _ = y
        d = self.controller.diagnostics(self.p, th, thd)
        e, edot = tha - th, thda - thd
        qu = self.smc(e, edot)
        thdd_a = forward_dynamics(self.p_actual, tha, thda, d.Q_c + qu)
        dI = jnp.stack([d.Q_c @ d.Q_c, t * d.V, e @ e, qu @ qu])
        return thd, d.thetadd, thda, thdd_a, dI


class Trajectory(eqx.Module):
    """A differentiable run: `ts`; nominal `theta`, `thetadot` `(T, n)`, `Q_c`, `V`, `r`
    ($|A|^2/(2a_2V)$); uncertain runs also `e` ($\\theta_a - \\theta$), `edot`, `Q_u`; `integrals`
    (dict: `effort`, `settle`[, `track`, `Qu`] over [0, T]); `theta_T` (θ at T); `num_steps`;
    `ok` (the solve succeeded)."""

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


def _solve_one(gains, problem: TuningProblem, p_actual) -> Trajectory:
    ctrl, smc = controllers(gains, problem)
    n = problem.p.n
    z = jnp.zeros(n)
    if problem.uncertain:
        vf = _AugCoupled(problem.p, p_actual, ctrl, smc)
        y0 = (problem.theta0, z, problem.theta0, z, jnp.zeros(4))
    else:
        vf = _AugNominal(problem.p, ctrl)
        y0 = (problem.theta0, z, jnp.zeros(2))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vf),
        Rodas5P(linear_solver="xla" if problem.batched else "lapack"),  # see AbstractRosenbrock
        0.0,
        problem.t1,
        problem.dt0,
        y0,
        saveat=diffrax.SaveAt(ts=problem.ts),
        stepsize_controller=diffrax.PIDController(rtol=problem.rtol, atol=problem.atol),
        adjoint=_adjoint(problem),
        max_steps=problem.max_steps,
        throw=False,
    )
    ys = sol.ys
    th, thd = ys[0], ys[1]
    d = jax.vmap(lambda a, b: ctrl.diagnostics(problem.p, a, b))(th, thd)
    r = jnp.sum(d.A**2, axis=-1) / (2 * gains["a2"] * d.V)
    I = ys[-1][-1]
    integrals = {"effort": I[0], "settle": I[1]}
    e = edot = qu = None
    if problem.uncertain:
        e, edot = ys[2] - th, ys[3] - thd
        qu = jax.vmap(smc)(e, edot)
        integrals.update(track=I[2], Qu=I[3])
    ok = sol.result == diffrax.RESULTS.successful
    return Trajectory(
        problem.ts, th, thd, d.Q_c, d.V, r, e, edot, qu, integrals, th[-1],
        sol.stats["num_steps"], ok,
    )  # fmt: skip


def trajectory(gains: Mapping[str, Array], problem: TuningProblem) -> Trajectory:
    """The (differentiable) run for `gains` (dict over `GAIN_NAMES`). For a batched
    `problem.p_actual` every leaf has a leading batch axis (vmap over the actual systems)."""
    if problem.batched:
        return jax.vmap(lambda pa: _solve_one(gains, problem, pa))(problem.p_actual)
    return _solve_one(gains, problem, problem.p_actual)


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


def _check_weights(weights, problem):
    if not weights:
        raise ValueError("weights: give at least one objective term.")
    for k, v in weights.items():
        if k not in OBJECTIVE_TERMS:
            raise ValueError(f"weights: unknown term {k!r}; known: {OBJECTIVE_TERMS}.")
        if k in _UNCERTAIN_TERMS and not problem.uncertain:
            raise ValueError(f"weights: term {k!r} needs an uncertain problem (uncertain=True).")
        if not np.isfinite(float(v)):
            raise ValueError(f"weights: {k!r} must be finite, got {v}.")


def _term_names(problem):
    return OBJECTIVE_TERMS if problem.uncertain else OBJECTIVE_TERMS[:5]


def _objective(z, problem, gain_map, weights, scales, extra):
    """J(z) for `weights`/`scales` given as dicts over every term of the problem (arrays, so
    one compilation serves every weighting)."""

    def one(traj):
        terms = objective_terms(traj, problem)
        val = sum(weights[k] * terms[k] / scales[k] for k in weights)
        if extra is not None:
            val = val + jnp.asarray(extra(traj, gains), jnp.float64).reshape(())
        return val, terms

    gains = gain_map.to_gains(z)
    traj = trajectory(gains, problem)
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


_value_jit = eqx.filter_jit(_objective)
_vg_reverse_jit = eqx.filter_jit(jax.value_and_grad(_objective, has_aux=True))


@eqx.filter_jit
def _vg_forward_jit(zt, zfix, problem, gain_map, weights, scales, extra):
    def f(zt_):
        v, aux = _objective({**zfix, **zt_}, problem, gain_map, weights, scales, extra)
        return v, (v, aux)

    g, (v, aux) = jax.jacfwd(f, has_aux=True)(zt)
    return (v, aux), g


def _full_weights(problem, weights, scales):
    _check_weights(weights, problem)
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
    tangent per name in `names` (default: all); `grad` has only those."""
    gain_map = gain_map or GainMap()
    w, sc = _full_weights(problem, weights, scales)
    if problem.mode == "reverse":
        return lambda z: _vg_reverse_jit(z, problem, gain_map, w, sc, extra)
    names = tuple(names or GAIN_NAMES)

    def vg(z):
        zt = {k: z[k] for k in names}
        zfix = {k: v for k, v in z.items() if k not in names}
        return _vg_forward_jit(zt, zfix, problem, gain_map, w, sc, extra)

    return vg


# ----------------------------------------------------------------------------------------
# The tuner
# ----------------------------------------------------------------------------------------


class TuningError(RuntimeError):
    """A tuning iteration was rejected (non-finite objective/gradient or a failed solve).
    `history` holds the iterations accepted before it, `gains` the offending gains."""

    def __init__(self, msg, history=None, gains=None):
        super().__init__(msg)
        self.history = history or []
        self.gains = gains


class TuningResult(eqx.Module):
    """`gains` (best found), `initial_gains`, `objective` / `initial_objective` (weighted,
    normalised value), `terms` / `initial_terms` (raw terms), `history` (one dict per
    iteration: `objective`, `gains`, `grad_norm`, `terms`, `steps`, `time_s`, `checks`:
    `V_decay_error` = max |V/(V0 e^{-αt}) − 1| on the grid and, uncertain, `eq45_e` =
    max|e_a|·k/ε, `eq45_edot` = max|ė_a|/(2ε), ≤ 1 where Eq. (45) holds), `iterations`,
    `stop_reason` ("steps", "ftol" or "gtol"), `scales` (the normalisation), `names`."""

    gains: dict = eqx.field(static=True)
    initial_gains: dict = eqx.field(static=True)
    objective: float = eqx.field(static=True)
    initial_objective: float = eqx.field(static=True)
    terms: dict = eqx.field(static=True)
    initial_terms: dict = eqx.field(static=True)
    history: list = eqx.field(static=True)
    iterations: int = eqx.field(static=True)
    stop_reason: str = eqx.field(static=True)
    scales: dict = eqx.field(static=True)
    names: tuple = eqx.field(static=True)


def _floats(d):
    return {k: float(v) for k, v in d.items()}


def _check_iteration(it, val, aux, grad, gains, history):
    g = _floats(gains)
    if not bool(aux["ok"]):
        raise TuningError(
            f"iteration {it}: the closed-loop solve failed (not successful: max_steps reached "
            f"or the step size collapsed) at gains {g}; rejected. Try a shorter horizon, a "
            "larger max_steps, bounds on the gains, or a smaller learning rate.",
            history,
            g,
        )
    if not np.isfinite(float(val)):
        raise TuningError(
            f"iteration {it}: the objective is non-finite ({float(val)}) at gains {g}; rejected "
            f"(terms: {_floats(aux['terms'])}).",
            history,
            g,
        )
    if grad is not None:
        bad = [k for k, v in grad.items() if not bool(jnp.all(jnp.isfinite(v)))]
        if bad:
            raise TuningError(
                f"iteration {it}: the gradient is non-finite w.r.t. {bad} at gains {g} "
                f"(objective {float(val)}); rejected.",
                history,
                g,
            )


def tune(
    problem: TuningProblem,
    weights: Mapping[str, float],
    *,
    init_gains: Mapping[str, float] | None = None,
    names: Sequence[str] = ("a1", "a12"),
    free_alpha: bool = False,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    steps: int = 50,
    optimizer: str | optax.GradientTransformation = "adam",
    lr: float = 0.05,
    normalize: bool = True,
    extra: Callable[[Trajectory, dict], Array] | None = None,
    ftol: float = 1e-6,
    gtol: float = 1e-10,
    patience: int = 3,
    progress: bool = True,
) -> TuningResult:
    r"""Minimise the weighted objective over the gains `names` from `init_gains` (missing
    gains: the paper's a1 = a2 = 1, a12 = 0.5, α tied, k = 10, ε = 1e-4, β = 1e5); the
    others stay fixed (an untuned `a12` keeps its ratio ρ = a12/√(a1a2)).

    `optimizer`: "adam" (default, `optax.adam(lr)` on the coordinates z of `GainMap`),
    "lbfgs" (`optax.lbfgs()` with its zoom line search; `lr` unused) or any optax
    transformation. `normalize=True` divides each term by its absolute value at the initial
    gains (the weights are then relative). Stops after `steps` updates, or when the best
    objective improved by less than `ftol` (relative) for `patience` iterations, or when the
    gradient norm is below `gtol`; returns the best iterate. Every iteration is checked: a
    failed solve, a non-finite objective or a non-finite gradient raises `TuningError` (a
    `RuntimeError`) naming the gains — never passed to the optimiser. Prints progress when
    `progress`.
    """
    names = tuple(names)
    for nm in names:
        if nm not in GAIN_NAMES:
            raise ValueError(f"names: unknown gain {nm!r}; known: {GAIN_NAMES}.")
    if "alpha" in names and not free_alpha:
        raise ValueError("names: 'alpha' can be tuned only with free_alpha=True.")
    if not names:
        raise ValueError("names: tune at least one gain.")
    gm = GainMap(free_alpha, bounds)
    zfull = gm.to_z(dict(init_gains or {}))
    _check_weights(weights, problem)
    scales = None
    if normalize:
        vg0 = value_and_grad(problem, weights, gm, extra=extra, names=names)
        (_, aux0), _ = vg0(zfull)
        _check_iteration(0, 0.0, aux0, None, gm.to_gains(zfull), [])
        scales = {k: max(abs(float(aux0["terms"][k])), 1e-300) for k in weights}
    vg = value_and_grad(problem, weights, gm, scales=scales, extra=extra, names=names)
    J = make_objective(problem, weights, gm, scales=scales, extra=extra)
    if isinstance(optimizer, str):
        if optimizer == "adam":
            opt = optax.adam(lr)
        elif optimizer == "lbfgs":
            opt = optax.lbfgs()
        else:
            raise ValueError(
                f"optimizer: 'adam', 'lbfgs' or an optax transformation, got {optimizer!r}."
            )
    else:
        opt = optimizer
    is_lbfgs = isinstance(optimizer, str) and optimizer == "lbfgs"

    def full(zt):
        return {**zfull, **zt}

    def value_fn(zt):  # for the L-BFGS line search: a failed solve is +inf (backtrack)
        v, aux = J.raw(full(zt))
        return jnp.where(aux["ok"] & jnp.isfinite(v), v, jnp.inf)

    @eqx.filter_jit
    def lbfgs_update(grad, state, zt, val):  # jitted once: the line search is a while loop
        return opt.update(grad, state, zt, value=val, grad=grad, value_fn=value_fn)

    zt = {k: zfull[k] for k in names}
    state = opt.init(zt)
    history: list[dict] = []
    best = None
    stall = 0
    stop = "steps"
    for it in range(steps + 1):
        t0 = time.perf_counter()
        (val, aux), grad = vg(full(zt))
        jax.block_until_ready(val)
        dt = time.perf_counter() - t0
        grad = {k: grad[k] for k in names}
        gains = gm.to_gains(full(zt))
        _check_iteration(it, val, aux, grad, gains, history)
        gnorm = float(jnp.sqrt(sum(jnp.sum(g**2) for g in grad.values())))
        rec = dict(
            iteration=it, objective=float(val), gains=_floats(gains), grad_norm=gnorm,
            terms=_floats(aux["terms"]), steps=float(aux["steps"]), time_s=dt,
            checks={k: float(v) for k, v in aux.items() if k not in ("terms", "ok", "steps")},
        )  # fmt: skip
        history.append(rec)
        if progress:
            print(
                f"[tune] it {it:3d}  J = {float(val):.6g}  |grad| = {gnorm:.3g}  steps = "
                f"{float(aux['steps']):.0f}  ({dt:.2f} s)  "
                + " ".join(f"{k}={rec['gains'][k]:.5g}" for k in names),
                flush=True,
            )
        if best is None or rec["objective"] < best["objective"]:
            rel = (
                np.inf
                if best is None
                else (best["objective"] - rec["objective"]) / max(abs(best["objective"]), 1e-300)
            )
            best = rec
            stall = stall + 1 if rel < ftol else 0
        else:
            stall += 1
        if gnorm < gtol:
            stop = "gtol"
            break
        if stall >= patience:
            stop = "ftol"
            break
        if it == steps:
            break
        if is_lbfgs:
            updates, state = lbfgs_update(grad, state, zt, val)
        else:
            updates, state = opt.update(grad, state, zt)
        zt = optax.apply_updates(zt, updates)
    return TuningResult(
        gains=best["gains"], initial_gains=history[0]["gains"], objective=best["objective"],
        initial_objective=history[0]["objective"], terms=best["terms"],
        initial_terms=history[0]["terms"], history=history, iterations=len(history) - 1,
        stop_reason=stop, scales=scales or {k: 1.0 for k in weights}, names=names,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------
# Report (for `pendax tune`)
# ----------------------------------------------------------------------------------------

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


def _parse_objective(objective: str):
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
    unc = any(k in _UNCERTAIN_TERMS for k in weights)
    return weights, (("k",) if unc else ("a1", "a12")), unc


def _evaluate(case, n, t1, gains, uncertain):
    """Full-accuracy run (pendax.simulate*) for the summary: time, steps, peaks, min r."""
    from ._simulate import simulate, simulate_uncertain

    pc = paper_case(case, n=n)
    prob = make_problem(case, n, t1)
    ctrl, smc = controllers({k: jnp.asarray(v) for k, v in gains.items()}, prob)
    if uncertain:
        run = lambda: simulate_uncertain(
            pc.p, pc.p_actual, ctrl, smc, pc.theta0, t1=t1, throw=False
        )
    else:
        run = lambda: simulate(pc.p, ctrl, pc.theta0, t1=t1, save_steps=True, throw=False)
    run()  # compile
    res = run()
    out = dict(
        success=bool(res.success),
        solve_time_s=float(res.wall_time_s),
        steps=int(res.stats["steps"]),
        peak_torque=float(jnp.max(jnp.abs(res.Q_c))),
        V_final_over_V0=float(res.V[-1] / res.V[0]),
        terminal_error=float(jnp.linalg.norm(res.theta[-1] - pc.theta_final)),
    )
    if uncertain:
        out["peak_Qu"] = float(jnp.max(jnp.abs(res.Q_u)))
        out["max_tracking_error"] = float(jnp.max(jnp.abs(res.e)))
        d = jax.vmap(lambda a, b: ctrl.diagnostics(pc.p, a, b))(res.theta, res.thetadot)
        r = jnp.sum(d.A**2, -1) / (2 * gains["a2"] * d.V)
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
    **tune_kwargs,
) -> dict:
    """Tune for `objective` over [0, `t1`] and write `history.json`, `summary.json` and
    `before_after.png` (V, torques and errors with the paper's vs the tuned gains) to `out_dir`.

    `objective`: a preset in `PRESETS` ("effort", "peak", "settle", "terminal", "singular",
    "robust") or "term=weight,..." over `OBJECTIVE_TERMS` (normalised by the initial values).
    Uncertain objectives ("robust", "track", "Qu") tune `k` on the coupled system, over a batch
    of `samples` random actual systems when `samples > 0`. The before/after comparison is run
    with `pendax.simulate` / `simulate_uncertain` over `eval_t1` (default `t1`). `lr` defaults
    to the preset's (0.05; 0.3 for "singular" and "robust"); `rtol`/`atol` (tuning solves,
    default the paper's) and `**tune_kwargs` (e.g. `bounds`, `extra`, `ftol`) go to
    `make_problem` / `tune`. Returns the summary dict.
    """
    weights, default_names, uncertain = _parse_objective(objective)
    if lr is None:
        lr = _PRESET_LR.get(objective, 0.05)
    names = tuple(names) if names is not None else default_names
    if free_alpha and "alpha" not in names:
        names = names + ("alpha",)
    prob = make_problem(case, n, t1, uncertain=uncertain, samples=samples, rtol=rtol, atol=atol)
    res = tune(
        prob, weights, names=names, free_alpha=free_alpha, steps=steps, optimizer=optimizer,
        lr=lr, progress=progress, **tune_kwargs,
    )  # fmt: skip
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "history.json"), "w") as f:
        json.dump(res.history, f, indent=1)
    T = float(eval_t1 or t1)
    before, rb = _evaluate(case, n, T, res.initial_gains, uncertain)
    after, ra = _evaluate(case, n, T, res.gains, uncertain)
    summary = dict(
        objective=objective, weights=weights, tuned=list(names), case=case, n=n, t1=t1,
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
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    _before_after_figure(
        rb, ra, res, uncertain, os.path.join(out_dir, "before_after.png"),
        paper_case(case, n=n).theta_final,
    )  # fmt: skip
    return summary


def _before_after_figure(rb, ra, res, uncertain, path, theta_f):
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg") and not os.environ.get(
        "DISPLAY"
    ):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for r, lab, c in ((rb, "paper gains", "C0"), (ra, "tuned gains", "C3")):
        t = np.asarray(r.t)
        ax[0].semilogy(t, np.asarray(r.V), c, label=lab)
        q = np.asarray(r.Q_c)
        ax[1].plot(t, q, c, lw=0.7, alpha=0.8)
        ax[1].plot([], [], c, label=lab)
        if uncertain:
            err = np.max(np.abs(np.asarray(r.e)), axis=1)
            ax[2].semilogy(t, np.maximum(err, 1e-300), c, label=lab)
        else:
            err = np.linalg.norm(np.asarray(r.theta) - theta_f, axis=1)
            ax[2].semilogy(t, np.maximum(err, 1e-300), c, label=lab)
    ax[0].set_ylabel("V")
    ax[1].set_ylabel("$Q^C$ (N m)")
    ax[2].set_ylabel(r"$\max_i|e_{a,i}|$ (rad)" if uncertain else r"$\|\theta-\theta_f\|$ (rad)")
    ax[2].set_xlabel("t (s)")
    g0, g1 = res.initial_gains, res.gains
    ax[0].set_title(
        "before: " + ", ".join(f"{k}={g0[k]:.3g}" for k in res.names)
        + "\nafter: " + ", ".join(f"{k}={g1[k]:.3g}" for k in res.names),
        fontsize=9,
    )  # fmt: skip
    for a in ax:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
