"""Step control that also limits the change of a monitored scalar over each step."""

from __future__ import annotations

from collections.abc import Callable

import diffrax
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .wrapped import AbstractWrappedController


class MonitoredSteps(AbstractWrappedController):
    r"""An adaptive `controller` (e.g. `diffrax.PIDController`) whose steps are also limited so
    that `monitor(t, y, args)`, a scalar, changes by at most `limit` over each step.

    A step that the error estimate accepts but over which the monitor changes by
    $d > $ `limit` is rejected and retried with $h \cdot \mathrm{clip}(0.9\,\mathrm{limit}/d,
    0.2, 1)$; an accepted step's successor is no longer than $h \cdot \max(0.9\,
    \mathrm{limit}/d, 0.2)$ either, and is the controller's own wherever that does not bind.
    Nothing here is differentiated (as diffrax's own step control).

    Why: the error estimate controls the state, not its derivatives with respect to
    parameters. Where the solution runs into a sharp feature (pendax: the closed loop's
    approach to A = 0, where the Jacobian grows like $1/|A|$; `NominalLoop.approach`), steps
    that resolve the state leave the derivative through them under-resolved, and their
    positions are set by the round-off of the error estimate (1e-4 of it at rtol 1e-10), so
    two compiled programs of the same gradient take different steps there and disagree at
    the level of that error. A monitor that resolves the feature in its own coordinate makes
    the steps there a function of the state: measured in docs/tuning.md.
    """

    controller: diffrax.AbstractAdaptiveStepSizeController
    monitor: Callable
    limit: Float[Array, ""]

    def adapt_step_size(
        self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
    ):
        keep, next_t0, next_t1, jump, state, result = self.controller.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
        )
        change = jnp.abs(self.monitor(t1, y1_candidate, args) - self.monitor(t0, y0, args))
        ratio = jax.lax.stop_gradient(change / self.limit)
        ratio = jnp.where(jnp.isfinite(ratio), ratio, 0.0)  # a failed step: the controller's
        within = ratio <= 1.0
        h = t1 - t0
        h_monitor = h * jnp.maximum(0.9 / jnp.maximum(ratio, 1e-300), 0.2)
        kept = keep & within
        refused = keep & ~within
        # the controller's own next step, bit for bit, wherever the monitor does not bind
        end = jnp.where(next_t1 - next_t0 <= h_monitor, next_t1, next_t0 + h_monitor)
        start = jnp.where(refused, t0, next_t0)
        end = jnp.where(refused, t0 + h_monitor, end)
        # a step the monitor rejects leaves the controller's state as it was
        state = jax.tree.map(
            lambda new, old: jnp.where(kept | ~keep, new, old), state, controller_state
        )
        return kept, start, end, jump & kept, state, result
