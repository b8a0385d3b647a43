"""Eq. (53)'s largest eigenvalue as pendax computed it before the O(n) route
(`pendax._chain.largest_mass_eigenvalue`), kept as the baseline of `bench_sweep`'s λ_max row:
of the formed mass matrix, LAPACK's tridiagonal reduction, then JAX's bisection on the Sturm
sequence for that one eigenvalue."""

from __future__ import annotations

import jax


def largest_eigenvalue_bisection(m):
    """The largest eigenvalue of the symmetric `m` by tridiagonal reduction and bisection."""
    n = m.shape[-1]
    _, d, e, _ = jax.lax.linalg.tridiagonal(m)
    return jax.scipy.linalg.eigh_tridiagonal(
        d, e, eigvals_only=True, select="i", select_range=(n - 1, n - 1)
    )[0]
