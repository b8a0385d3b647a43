r"""The optax loop that tunes the gains (the one module that imports optax).

`tune` minimises an objective of `pendax._objectives` over the unconstrained coordinates of a
`GainMap` with an optax optimiser, checking every iteration: a failed solve, a non-finite
objective or a non-finite gradient raises `TuningError` and never reaches the optimiser.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array

from ._gains import GAIN_NAMES, GainMap
from ._objectives import (
    Trajectory,
    TuningProblem,
    check_weights,
    make_objective,
    start_gains,
    value_and_grad,
)

__all__ = ["TuningError", "TuningResult", "tune"]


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
    gains: those of the problem's `controller`, `start_gains`, else the paper's a1 = a2 = 1,
    a12 = 0.5, α tied, k = 10, ε = 1e-4, β = 1e5); the others stay fixed (an untuned `a12` keeps its ratio ρ = a12/√(a1a2)).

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
    zfull = gm.to_z({**start_gains(problem), **dict(init_gains or {})})
    check_weights(weights, problem)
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
    with jax.numpy_dtype_promotion("standard"):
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
        # optax mixes its int32 step count with floats (Adam's bias correction): give it JAX's
        # standard promotion even where the caller runs strict
        with jax.numpy_dtype_promotion("standard"):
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
