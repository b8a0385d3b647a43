r"""A solver wrapper that reduces diagnostics during the solve, in its solver state.

`diffrax.SubSaveAt(steps=True, fn=...)` keeps a `max_steps`-row buffer and
`SubSaveAt(ts=..., fn=...)` a while loop over the save times; under `vmap` (a batched
predicate) every iteration of a `while_loop` selects its whole carry, so both buffers are
copied at every step and save. For a sweep's 64-lane tracking-error solve (20,000 steps of
room, a 201-point grid) that took 3/4 of the time (measured: 2.0 s a chunk against 0.29 s
for the solve alone; `benchmarks/bench_sweep.py`). `Recording` keeps instead, in the solver
state that diffrax carries over accepted steps only:

- `fold(acc, t, y)`: a reduction over the accepted steps' ends (running maxima, say);
- the state on a fixed `grid` of times, read off each step's dense output (what
  `SubSaveAt(ts=grid)` saves; `inf` where the solve did not reach); a diagnostic of it is then
  computed after the solve, for all the grid at once.

Read them with `diffrax.SaveAt(..., solver_state=True)`: `sol.solver_state` is a
`RecordingState`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, PyTree

__all__ = ["Recording", "RecordingState"]


class RecordingState(eqx.Module):
    """The wrapped solver's state, the fold's accumulator `acc` and the state on the grid
    (`y`'s structure, each leaf with a leading axis of the grid's length)."""

    inner: Any
    acc: PyTree
    on_grid: PyTree


class Recording(diffrax.AbstractAdaptiveSolver):
    """`solver`, and along its accepted steps `fold` (from `acc0`) and the state on `grid`
    (module docstring). The steps, and so every number of the solve, are `solver`'s."""

    solver: diffrax.AbstractAdaptiveSolver
    fold: Callable
    acc0: PyTree
    grid: Array

    @property
    def term_structure(self):
        return self.solver.term_structure

    @property
    def interpolation_cls(self):  # pyright: ignore
        return self.solver.interpolation_cls

    def order(self, terms):
        return self.solver.order(terms)

    def error_order(self, terms):
        return self.solver.error_order(terms)

    def func(self, terms, t0, y0, args):
        return self.solver.func(terms, t0, y0, args)

    def init(self, terms, t0, t1, y0, args) -> RecordingState:
        size = self.grid.shape[0]
        on_grid = jax.tree.map(lambda x: jnp.full((size, *jnp.shape(x)), jnp.inf), y0)
        return RecordingState(self.solver.init(terms, t0, t1, y0, args), self.acc0, on_grid)

    def step(self, terms, t0, t1, y0, args, solver_state: RecordingState, made_jump):
        y1, y_error, dense_info, inner, result = self.solver.step(
            terms, t0, t1, y0, args, solver_state.inner, made_jump
        )
        acc = self.fold(solver_state.acc, t1, y1)
        interp = self.solver.interpolation_cls(t0=t0, t1=t1, **dense_info)
        # every grid time of this step, at once (a loop over them would, under `vmap`, run as
        # often as the lane with the most of them in its step, at every step); a time is
        # taken by the first step that reaches it, as diffrax saves it: t0 only when unwritten
        fresh = jnp.isinf(
            jax.tree.leaves(solver_state.on_grid)[0].reshape(self.grid.shape[0], -1)[:, 0]
        )
        inside = (self.grid <= t1) & ((self.grid > t0) | fresh)
        at_grid = jax.vmap(interp.evaluate)(jnp.clip(self.grid, t0, t1))
        where = lambda new, old: jnp.where(inside.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)
        on_grid = jax.tree.map(where, at_grid, solver_state.on_grid)
        return y1, y_error, dense_info, RecordingState(inner, acc, on_grid), result
