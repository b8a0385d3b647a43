"""The Rosenbrock stages written out one by one: the readable route that the `lax.scan` over
the tableau's rows in `pendax._solver.rosenbrock.AbstractRosenbrock._stages` must reproduce.

Each stage is its own traced call of the vector field (`s - 1` copies of it in the compiled
step) and a coefficient that is zero adds no term. The tests check that a step and a whole
solve agree with the scanned stages to round-off; `bench_compile` compiles and times both."""

from __future__ import annotations

import jax.numpy as jnp

from pendax._solver import Rodas5P


class UnrolledRodas5P(Rodas5P):
    """`Rodas5P` with the stage loop unrolled in Python."""

    def _stages(self, tab, solve, g, t0, h_t, h, x0, g0, g_t, prefetch=None):
        ks = []
        for i in range(tab.num_stages):
            if i == 0:
                gi = g0
            else:
                ui = x0
                for j in range(i):
                    if tab.a[i, j] != 0:
                        ui = ui + float(tab.a[i, j]) * ks[j]
                gi = g(t0 + float(tab.c[i]) * h_t, ui)
            rhs = gi
            if tab.d[i] != 0:
                rhs = rhs + (float(tab.d[i]) * h) * g_t
            for j in range(i):
                if tab.C[i, j] != 0:
                    rhs = rhs + float(tab.C[i, j]) * ks[j]
            ks.append(solve(rhs))
        K = jnp.stack(ks)  # (s, n)
        dtype = x0.dtype
        y1 = x0 + jnp.asarray(tab.b, dtype) @ K
        err = jnp.asarray(tab.b_error, dtype) @ K
        return K, y1, err
