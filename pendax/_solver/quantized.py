"""Step control whose steps take one of a fixed set of sizes, so that round-off does not move
them."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .wrapped import AbstractWrappedController


def quantize_step(h, levels: int):
    r"""The largest $m\,2^e \le h$ with $m$ one of the `levels` mantissas $2^{j/\mathrm{levels}}/2$,
    $j = 0 \dots \mathrm{levels} - 1$: exact (`frexp`, a comparison with exact constants,
    `ldexp`), so equal inputs give equal bits in any compiled program. Non-finite or
    non-positive `h` is returned as it is."""
    table = jnp.asarray(np.exp2(np.arange(levels) / levels) / 2, jnp.result_type(h))
    m, e = jnp.frexp(h)
    j = jnp.sum(m >= table) - 1
    q = jnp.ldexp(table[jnp.maximum(j, 0)], e)
    return jnp.where(jnp.isfinite(h) & (h > 0), q, h)


def check_levels(levels, name: str = "levels") -> None:
    """`ValueError` naming `name` unless `levels` is None or a positive integer."""
    if levels is not None and not (isinstance(levels, int) and levels >= 1):
        raise ValueError(f"{name}: must be a positive integer or None, got {levels!r}.")


class QuantizedSteps(AbstractWrappedController):
    r"""An adaptive `controller` (e.g. `diffrax.PIDController`, `MonitoredSteps`) whose every
    proposed step $h$ is rounded down to one of `levels` sizes per octave
    ($2^{j/\mathrm{levels}} 2^e$, `quantize_step`); accept/reject decisions are the
    controller's. Nothing here is differentiated (as diffrax's own step control).

    Why: two compiled programs of the same solve (under `jit` or not, forward or reverse
    mode, another batch size) round differently, so their error estimates differ in the last
    digits, and an adaptive controller turns that into step sizes that differ in the last
    digits, then into different step sequences. A gradient through the steps moves with them
    by as much as the discretisation leaves the derivative unresolved (1e-6 relative, measured
    on the closed loop through A = 0). Rounded to a level, two proposals that differ by
    round-off give the same step, bit for bit, unless one lies within round-off of a level
    boundary; the solves then take the same steps and their gradients agree to round-off
    (docs/tuning.md). Each step is at most the controller's, so the error per step stays
    within the tolerance; the cost is about $1/(2\,\mathrm{levels} \ln 2)$ more steps (4 % at
    8 levels, measured 3 %).
    """

    controller: diffrax.AbstractAdaptiveStepSizeController
    levels: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        if self.levels is None:
            raise ValueError("levels: must be a positive integer, got None.")
        check_levels(self.levels)
        if any(getattr(self.controller, k, None) is not None for k in ("step_ts", "jump_ts")):
            raise ValueError(
                "controller: its step_ts/jump_ts would be missed once its steps are rounded to "
                "levels; give QuantizedSteps a controller without them."
            )

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        t1, state = super().init(terms, t0, t1, y0, dt0, args, func, error_order)
        return t0 + self._level(t1 - t0), state

    def _level(self, h):
        return quantize_step(jax.lax.stop_gradient(h), self.levels)

    def adapt_step_size(
        self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
    ):
        keep, next_t0, next_t1, jump, state, result = self.controller.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
        )
        return keep, next_t0, next_t0 + self._level(next_t1 - next_t0), jump, state, result
