r"""Small dense linear algebra: plain-XLA loops for batched matrices, LAPACK for single ones.

jaxlib 0.10's CPU LAPACK kernels (`potrf`, `getrf`, `trsm`, `syevd`) split a *batch* of
matrices over XLA's intra-op thread pool and block until it is done; two such batched calls
running side by side (as the thunk executor schedules independent operations) can occupy every
pool thread and wait forever (seen here on 2 cores; fixed upstream only in jaxlib ≥ 0.11.2,
which needs Python ≥ 3.12). pendax's matrices are 10×10 to 40×40 and are batched by `vmap`
in sweeps and tuning, so a batched factorisation uses these loops instead: they vectorise
under `vmap`, differentiate, and never touch the thread pool. One matrix at a time (a single
solve, and its `jacfwd`) still goes to LAPACK through `spd_solve_dispatch`, ~1.8× faster
end to end on case (i).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

__all__ = [
    "cholesky",
    "cho_solve",
    "lu_factor",
    "lu_solve",
    "max_eigenvalue_spd",
    "spd_solve_dispatch",
]

UNROLL_MAX = 0


def _unroll(n: int) -> int:
    """Unroll the loops of small matrices (one fused XLA kernel, no loop overhead)."""
    return n if n <= UNROLL_MAX else 1


def cholesky(a: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Lower Cholesky factor $L$ of a symmetric positive definite `a` (column by column)."""
    a = jnp.asarray(a)
    n = a.shape[-1]
    idx = jnp.arange(n)

    def body(j, L):
        v = a[:, j] - L @ L[j, :]
        d = jnp.sqrt(v[j])
        return L.at[:, j].set(jnp.where(idx >= j, v / d, 0.0))

    return jax.lax.fori_loop(0, n, body, jnp.zeros_like(a), unroll=_unroll(n))


def _forward(L: Array, b: Array, unit: bool = False) -> Array:
    n = L.shape[-1]

    def body(i, x):
        xi = b[i] - L[i, :] @ x
        return x.at[i].set(xi if unit else xi / L[i, i])

    return jax.lax.fori_loop(0, n, body, jnp.zeros_like(b), unroll=_unroll(n))


def _backward(U: Array, b: Array, transpose: bool = False) -> Array:
    n = U.shape[-1]

    def body(k, x):
        i = n - 1 - k
        row = U[:, i] if transpose else U[i, :]
        return x.at[i].set((b[i] - row @ x) / U[i, i])

    return jax.lax.fori_loop(0, n, body, jnp.zeros_like(b), unroll=_unroll(n))


def cho_solve(L: Float[Array, "n n"], b: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """Solve $LL^Tx = b$ given the lower factor `L`."""
    L, b = jnp.asarray(L), jnp.asarray(b)
    return _backward(L, _forward(L, b), transpose=True)


def lu_factor(a: Float[Array, "n n"]) -> tuple[Float[Array, "n n"], Int[Array, " n"]]:
    """LU factorisation with partial pivoting, $Pa = LU$: returns the packed `LU` (unit lower
    part below the diagonal) and the row permutation `perm` (so `a[perm] = L @ U`)."""
    a = jnp.asarray(a)
    n = a.shape[-1]
    idx = jnp.arange(n)

    def body(k, carry):
        lu, perm = carry
        col = jnp.where(idx >= k, jnp.abs(lu[:, k]), -1.0)
        p = jnp.argmax(col)
        rk, rp = lu[k], lu[p]
        lu = lu.at[k].set(rp).at[p].set(rk)
        pk, pp = perm[k], perm[p]
        perm = perm.at[k].set(pp).at[p].set(pk)
        below = idx > k
        m = jnp.where(below, lu[:, k] / lu[k, k], 0.0)
        lu = lu - jnp.outer(m, jnp.where(idx > k, lu[k], 0.0))
        lu = lu.at[:, k].set(jnp.where(below, m, lu[:, k]))
        return lu, perm

    return jax.lax.fori_loop(0, n, body, (a, jnp.arange(n)), unroll=_unroll(n))


def lu_solve(lu_perm: tuple[Array, Array], b: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """Solve $ax = b$ from `lu_factor(a)`."""
    lu, perm = lu_perm
    b = jnp.asarray(b)
    return _backward(lu, _forward(lu, b[perm], unit=True))


def max_eigenvalue_spd(a: Float[Array, "n n"], iterations: int = 200) -> Float[Array, ""]:
    """Largest eigenvalue of a symmetric positive definite matrix (power iteration from the
    all-ones vector, then the Rayleigh quotient; exact to round-off for a well separated top
    eigenvalue, as for the pendulum's mass matrix)."""
    a = jnp.asarray(a)
    n = a.shape[-1]

    def body(_, v):
        w = a @ v
        return w / jnp.linalg.norm(w)

    v = jax.lax.fori_loop(0, iterations, body, jnp.ones(n) / jnp.sqrt(n))
    return v @ a @ v


@jax.custom_batching.custom_vmap
def spd_solve_dispatch(a: Float[Array, "n n"], b: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """Solve $ax = b$ for SPD `a`: LAPACK (`potrf`/`trsm`) while `a` is a single matrix, the
    plain-XLA loops above once `vmap` batches `a` (batched LAPACK can hang, module docstring).

    A batch of right-hand sides for one matrix (as `jacfwd` makes) stays one LAPACK call.
    Not differentiable itself: use it as the `solve` of `jax.lax.custom_linear_solve`.
    """
    return jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(a), True), b)


@spd_solve_dispatch.def_vmap
def _spd_solve_vmap(axis_size, in_batched, a, b):
    a_batched, b_batched = in_batched
    if a_batched:
        b = b if b_batched else jnp.broadcast_to(b, (axis_size, *b.shape))
        return jax.vmap(lambda ai, bi: cho_solve(cholesky(ai), bi))(a, b), True
    # One matrix, many right-hand sides: move the batch axis into the columns of b.
    cols = jnp.moveaxis(b, 0, -1)
    x = spd_solve_dispatch(a, cols.reshape(cols.shape[0], -1)).reshape(cols.shape)
    return jnp.moveaxis(x, -1, 0), True
