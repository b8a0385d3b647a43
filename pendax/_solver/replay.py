"""Replaying the accepted steps of an adaptive solve, for reverse-mode gradients."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class ReplaySteps(diffrax.AbstractStepSizeController):
    r"""Step to the accepted step ends `ts` of an earlier adaptive solve, and no others.

    `ts` is `(max_steps,)`: the accepted step ends in order, then the horizon `t1` repeated
    (`replay_steps` builds it from `sol.ts`). Every step is kept.

    Why: reverse mode through an adaptive solve (`RecursiveCheckpointAdjoint`) recomputes
    each step in the backward pass, in another compiled program, and the step's accept/reject
    decision with it. Where a step's error ratio lies within round-off of 1 the decision can
    come out the other way, and the cotangent then crosses an accepted step as if it had been
    rejected (or the reverse); on a stiff problem, whose steps are far from the identity, that
    is an O(1) error. Replaying the accepted steps leaves nothing to decide: the gradient is
    the derivative through the frozen steps, as in forward mode. Measured on pendax's stiff
    tracking-error solve (docs/tuning.md): 0.1-15 % off central differences through the
    adaptive solve, moving with round-off; 1e-5 through the replay, as forward mode.
    """

    ts: Float[Array, " steps"]

    def wrap(self, direction):
        del direction
        return self

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        del terms, t0, y0, dt0, args, func, error_order
        return jnp.minimum(self.ts[0], t1), jnp.asarray(1)

    def adapt_step_size(
        self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
    ):
        del t0, y0, y1_candidate, args, y_error, error_order
        nxt = self.ts[jnp.minimum(controller_state, self.ts.shape[0] - 1)]
        return True, t1, nxt, False, controller_state + 1, diffrax.RESULTS.successful


def replay_steps(sol: diffrax.Solution, t1) -> ReplaySteps:
    """`ReplaySteps` of the accepted steps of `sol` (saved with `SaveAt(steps=True)` alone),
    without tangents: the padding `inf` after the last one read as `t1`."""
    ts = jax.lax.stop_gradient(sol.ts)
    return ReplaySteps(jnp.where(jnp.isfinite(ts), ts, t1))


def stop_gradients(tree):
    """`tree` with `jax.lax.stop_gradient` on each array leaf."""
    return jax.tree.map(lambda x: jax.lax.stop_gradient(x) if eqx.is_array(x) else x, tree)
