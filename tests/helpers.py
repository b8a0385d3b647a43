"""Helpers shared by the tests (import as `from helpers import ...`)."""

import numpy as np
import pytest

import pendax


def slow_after(keep, values, ids=None):
    """`values` for `pytest.mark.parametrize` with those after the first `keep` marked `slow`:
    `make test-fast` runs the first `keep` (the small sizes, the default solver), `make test`
    every one. A tuple is one case of several arguments."""
    ids = [None] * len(values) if ids is None else ids
    return [
        pytest.param(*(v if isinstance(v, tuple) else (v,)), id=i,
                     marks=() if k < keep else pytest.mark.slow)
        for k, (v, i) in enumerate(zip(values, ids, strict=True))
    ]  # fmt: skip


def rel_err(a, b) -> float:
    """max |a - b| / max |b| (0/0 counted against 1e-300): the relative error used throughout."""
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def random_pendulum(rng, n, damped=False):
    """A pendulum with random, physically valid parameters (never the paper's)."""
    return pendax.Pendulum(
        m=rng.uniform(0.5, 5.0, n),
        J=rng.uniform(0.01, 0.5, n),
        l=rng.uniform(0.2, 1.5, n),
        b=rng.uniform(0.1, 1.2, n),
        psi=rng.uniform(-np.pi, np.pi, n),
        c_hat=rng.uniform(0.0, 0.5, n) if damped else 0.0,
        d_hat=rng.uniform(0.0, 0.1, n) if damped else 0.0,
        g=rng.uniform(1.0, 20.0),
    )


def polygon_pendulum(c_hat=0.0, d_hat=0.0) -> pendax.Pendulum:
    """A 4-body pendulum of mixed polygons, never the paper's: a steel rectangle, a steel
    triangle hinged at two corners, an aluminium L-body hinged at its other arm and mirrored,
    and an irregular aluminium quadrilateral (every body its own m, J, l, b, psi)."""
    bodies = [
        pendax.polygon_body(
            [[0, -0.025], [0.6, -0.025], [0.6, 0.025], [0, 0.025]], [0, 0], [0.6, 0], 0.02, 7850
        ),
        pendax.polygon_body([[0, 0], [0.5, -0.1], [0.4, 0.2]], [0, 0], [0.5, -0.1], 0.01, 7850),
        pendax.l_body(upper_hinge="b", mirror=True, density=2700.0),
        pendax.polygon_body(
            [[0, -0.05], [0.4, -0.12], [0.45, 0.1], [0.1, 0.08]], [0, 0], [0.42, 0], 0.01, 2700
        ),
    ]
    return pendax.Pendulum.from_bodies(bodies, c_hat=c_hat, d_hat=d_hat)


def counting_vector_field(f):
    """`(counted, counts)`: the vector field `f(t, y, args)` with every evaluation that really
    runs counted on the host (a `jax.debug.callback` in a `custom_jvp` identity on `(t, y)`),
    independently of any solver's own bookkeeping.

    `counts["f"]`: plain evaluations; `counts["dt"]`: JVP passes with a tangent in `t` only (a
    ∂f/∂t); `counts["dy"]`: passes with a tangent in `y` (a `jax.jacfwd` is one pass: its `n`
    tangents are one `vmap`ped JVP, and its primal is that pass's own evaluation); `counts["dtdy"]`:
    tangents in both. The tangents' zeros are symbolic (`symbolic_zeros=True`), so the kind is
    decided when tracing. The callbacks take no operands, so a `vmap`ped call counts once, not
    once per batch element. Read the counts after `jax.effects_barrier()`."""
    import jax
    import jax.numpy as jnp
    from jax.custom_derivatives import SymbolicZero

    counts = {"f": 0, "dt": 0, "dy": 0, "dtdy": 0}

    def bump(kind):
        def cb():
            counts[kind] += 1

        return cb

    @jax.custom_jvp
    def tick(t, y):
        jax.debug.callback(bump("f"))
        return t, y

    def tick_jvp(primals, tangents):
        t, y = primals
        dt, dy = tangents
        t_zero = isinstance(dt, SymbolicZero)
        y_zero = all(
            isinstance(x, SymbolicZero)
            for x in jax.tree.leaves(dy, is_leaf=lambda x: isinstance(x, SymbolicZero))
        )
        kind = "dy" if t_zero else ("dt" if y_zero else "dtdy")
        jax.debug.callback(bump(kind))

        def inst(x, p):
            return jnp.zeros_like(p) if isinstance(x, SymbolicZero) else x

        dt = inst(dt, t)
        dy = jax.tree.map(inst, dy, y, is_leaf=lambda x: isinstance(x, SymbolicZero))
        return (t, y), (dt, dy)

    tick.defjvp(tick_jvp, symbolic_zeros=True)

    def counted(t, y, args):
        t, y = tick(t, y)
        return f(t, y, args)

    return counted, counts


def counting_lu(counts):
    """`lineax.LU()` that adds 1 to `counts["lu"]` (host side) at every factorisation it
    really makes (`init`; the stage solves are `compute`). A new class per call, so each
    counter traces its own program."""
    import jax
    import lineax as lx

    counts.setdefault("lu", 0)

    def bump():
        counts["lu"] += 1

    class CountingLU(lx.LU):
        def init(self, operator, options):
            jax.debug.callback(bump)
            return super().init(operator, options)

    return CountingLU()
