"""The largest eigenvalue as `pendax._robust.largest_eigenvalue` computed it before Laguerre's
iteration (kept as the baseline of `bench_sweep`'s λ_max row): LAPACK's tridiagonal reduction,
then JAX's bisection on the Sturm sequence for that one eigenvalue."""

from __future__ import annotations

import jax


def largest_eigenvalue_bisection(m):
    """The largest eigenvalue of the symmetric `m` by tridiagonal reduction and bisection."""
    n = m.shape[-1]
    _, d, e, _ = jax.lax.linalg.tridiagonal(m)
    return jax.scipy.linalg.eigh_tridiagonal(
        d, e, eigvals_only=True, select="i", select_range=(n - 1, n - 1)
    )[0]
