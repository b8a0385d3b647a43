r"""O(n) dynamics of the n-body chain: $M(\theta)v$, $M(\theta)^{-1}v$, $Q$, $\ddot\theta$ and $\lambda_{max}(M)$.

The dense route (`pendax._dynamics`) builds the $n\times n$ matrices of Eqs. (4)–(7) and
factors $M$ by Cholesky, $O(n^2)$ memory and $O(n^3)$ time. Here the same quantities come
from the structure of Eqs. (5) and (7). With the hinge-to-hinge vectors and the "loaded" CM
vectors

$$u_i = l_i(\cos\theta_i, \sin\theta_i),\qquad
  r_j = l_j\{m_j b_j(\cos(\theta_j + \psi_j), \sin(\theta_j + \psi_j))
        + \bar m_j(\cos\theta_j, \sin\theta_j)\},$$

the off-diagonal entries are, for $i < j$, $m_{ij} = u_i\cdot r_j$ (Eq. 5) and
$s_{ij} = u_i^\perp\cdot r_j$ with $u_i^\perp = l_i(\sin\theta_i, -\cos\theta_i)$ (Eq. 7):
$M$ and $S$ are semiseparable of rank 2, so products with them are prefix sums.

$M^{-1}$ is an $LDL^T$ factorisation eliminated from the tip (body $n$) to the pivot, the
planar articulated-body recursion in absolute angles: after eliminating bodies $k+1..n$ the
Schur complement is $M_{ij} - u_i^T X_k u_j$ ($i, j \le k$), with $X_k$ the $2\times2$
articulated translational inertia the sub-chain $k+1..n$ presents at hinge $k+1$:

$$\tilde r_k = r_k - X_k u_k,\quad \tilde d_k = m_{kk} - u_k\cdot X_k u_k,\quad
  X_{k-1} = X_k + \tilde r_k\tilde r_k^T/\tilde d_k,$$

$M = U\tilde D U^T$ with $U_{ik} = u_i\cdot\tilde r_k/\tilde d_k$ ($i<k$). One backward
`lax.scan` factors and substitutes, one forward scan back-substitutes. The pivots
$\tilde d_k$ are those of a symmetric positive definite matrix without pivoting (always
positive), and $X_k$ stays bounded by the sub-chain's mass: no growing generators, unlike an
explicit semiseparable inverse. Cost: two transcendentals per body, ~45 flops per body for
$M^{-1}v$ (per right-hand side), ~30 for $Mv$ and $Q$; memory $O(n)$.

All functions are pure, take one pendulum and one state, and are batched with `jax.vmap`;
$n$ is a scan length, so $n = 1000$ compiles like $n = 10$. Derivatives (`jvp`, `jacfwd`,
`grad`) of the solve go through `lax.custom_linear_solve`: $\dot x = M^{-1}(\dot v - \dot M x)$,
an O(n) product and a second O(n) solve, never derivatives of the factorisation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._damping import damping_forces
from ._pendulum import Pendulum, _mbar

__all__ = [
    "mass_matrix_solve",
    "mass_matrix_product",
    "generalized_forces",
    "forward_dynamics",
    "largest_mass_eigenvalue",
]


def _generators(p: Pendulum, theta: Array) -> tuple[Array, ...]:
    r"""$(\cos\theta, \sin\theta)$ and the per-body constants $(l, a_x, a_y, m_{ii})$ with
    $r = (a_x\cos\theta - a_y\sin\theta,\ a_x\sin\theta + a_y\cos\theta)$:
    $a_x + \mathrm{i}a_y = l(m b\,e^{\mathrm{i}\psi} + \bar m)$ (addition theorem, Eq. 5).

    Two transcendentals per body and state; $a_x, a_y, m_{ii}$ depend on the pendulum only (once
    per batch when `vmap` shares it). The barrier keeps XLA from re-evaluating cos/sin in every
    consumer fusion (it did: ~2x the cost under `vmap`).
    """
    c, s = jax.lax.optimization_barrier((jnp.cos(theta), jnp.sin(theta)))
    mbar = _mbar(p.m)
    mbl = p.m * p.b * p.l
    ax = mbl * jnp.cos(p.psi) + mbar * p.l
    ay = mbl * jnp.sin(p.psi)
    diag = p.J + p.l**2 * (p.m * p.b**2 + mbar)
    return c, s, p.l, ax, ay, diag


def _vectors(gen: tuple[Array, ...]) -> tuple[Array, ...]:
    """$(u_x, u_y, r_x, r_y, m_{ii})$, each `(n,)`."""
    c, s, l, ax, ay, diag = gen
    return l * c, l * s, ax * c - ay * s, ax * s + ay * c, diag


def _suffix(x: Array) -> Array:
    r"""$\sum_{j>i} x_j$ along axis 0 (exclusive; a shifted cumsum, no total-minus-prefix)."""
    incl = jnp.cumsum(x[::-1], axis=0)[::-1]
    return jnp.concatenate([incl[1:], jnp.zeros_like(incl[:1])], axis=0)


def _prefix(x: Array) -> Array:
    r"""$\sum_{j<i} x_j$ along axis 0 (exclusive)."""
    incl = jnp.cumsum(x, axis=0)
    return jnp.concatenate([jnp.zeros_like(incl[:1]), incl[:-1]], axis=0)


def _product(gen: tuple[Array, ...], v: Array) -> Array:
    """$M v$ for `v` of shape `(n, k)`: prefix sums of 2-vectors."""
    ux, uy, rx, ry, diag = (g[:, None] for g in _vectors(gen))
    ax, ay = _suffix(rx * v), _suffix(ry * v)  # sum_{j>i} r_j v_j
    bx, by = _prefix(ux * v), _prefix(uy * v)  # sum_{j<i} u_j v_j
    return diag * v + ux * ax + uy * ay + rx * bx + ry * by


def _eliminate(X, c, s, l, ax, ay, d):
    r"""One step of the tip recursion at body $k$ (module docstring), $d = m_{kk}$: from
    $X_k$ = `(a, b, e)` ($[[a, b], [b, e]]$), $u_k$, $\tilde r_k = r_k - X_k u_k$, the pivot
    $\tilde d_k = d - u_k\cdot X_k u_k$, its inverse, $g = \tilde r_k/\tilde d_k$ and
    $X_{k-1} = X_k + \tilde r_k g^T$. Returns `(X_{k-1}, (ux, uy, rtx, rty, d~, 1/d~, gx, gy))`."""
    a, b, e = X
    ux, uy = l * c, l * s
    rx, ry = ax * c - ay * s, ax * s + ay * c
    xux, xuy = a * ux + b * uy, b * ux + e * uy
    rtx, rty = rx - xux, ry - xuy
    dk = d - (ux * xux + uy * xuy)
    inv = 1.0 / dk
    gx, gy = rtx * inv, rty * inv
    return (a + rtx * gx, b + rtx * gy, e + rty * gy), (ux, uy, rtx, rty, dk, inv, gx, gy)


def _solve(gen: tuple[Array, ...], v: Array) -> Array:
    r"""$M^{-1} v$ for `v` of shape `(n, k)`: the tip-to-pivot $U\tilde D U^T$ recursion.

    The scans read $\cos\theta, \sin\theta$ and the per-body constants and form $u, r$ in
    the body: under `vmap` only the state-dependent inputs get a batch axis to transpose.
    """
    c, s, l, ax, ay, diag = gen
    k = v.shape[1]
    zero = jnp.zeros((), v.dtype)

    def backward(carry, x):
        a, b, e, sx, sy = carry  # s_k = sum_{j>k} r~_j y_j
        c, s, l, ax, ay, d, vk = x
        X, (ux, uy, rtx, rty, _, inv, gx, gy) = _eliminate((a, b, e), c, s, l, ax, ay, d)
        y = (vk - (ux * sx + uy * sy)) * inv  # (U^{-1} v)_k / d~_k
        return (*X, sx + rtx * y, sy + rty * y), (gx, gy, y)

    init = (zero, zero, zero, jnp.zeros(k, v.dtype), jnp.zeros(k, v.dtype))
    _, (gx, gy, y) = jax.lax.scan(backward, init, (c, s, l, ax, ay, diag, v), reverse=True)

    def forward(carry, x):
        tx, ty = carry  # t_k = sum_{i<k} x_i u_i
        c, s, l, gx, gy, yk = x
        xk = yk - (tx * gx + ty * gy)
        return (tx + xk * (l * c), ty + xk * (l * s)), xk

    init = (jnp.zeros(k, v.dtype), jnp.zeros(k, v.dtype))
    _, x = jax.lax.scan(forward, init, (c, s, l, gx, gy, y))
    return x


def _solve_with(gen: tuple[Array, ...], v: Array) -> Array:
    r"""$M^{-1}v$ as a `custom_linear_solve` (like `pendax.spd_solve`): derivatives are
    $\dot x = M^{-1}(\dot v - \dot M x)$ through `_product`, and $M$ is symmetric (transpose)."""
    vec = v.ndim == 1
    r = v[:, None] if vec else v
    x = jax.lax.custom_linear_solve(
        lambda w: _product(gen, w), r, solve=lambda _, w: _solve(gen, w), symmetric=True
    )
    return x[:, 0] if vec else x


@jax.jit
def mass_matrix_product(
    p: Pendulum, theta: Float[ArrayLike, " n"], v: Float[ArrayLike, " n *k"]
) -> Float[Array, " n *k"]:
    r"""$M(\theta)v$ (Eqs. 4–5) in $O(nk)$ without forming $M$, `v` of shape `(n,)` or `(n, k)`.

    $(Mv)_i = m_{ii}v_i + u_i\cdot\sum_{j>i} r_j v_j + r_i\cdot\sum_{j<i} u_j v_j$
    (module docstring), the $\cos\theta_{ij}$ of Eq. (5) by the addition theorem.
    """
    theta = jnp.asarray(theta, dtype=jnp.float64)
    v = jnp.asarray(v, dtype=jnp.float64)
    out = _product(_generators(p, theta), v[:, None] if v.ndim == 1 else v)
    return out[:, 0] if v.ndim == 1 else out


@jax.jit
def mass_matrix_solve(
    p: Pendulum, theta: Float[ArrayLike, " n"], v: Float[ArrayLike, " n *k"]
) -> Float[Array, " n *k"]:
    r"""$M(\theta)^{-1}v$ (Eqs. 4–5) in $O(nk)$, `v` of shape `(n,)` or `(n, k)`.

    $M = U\tilde D U^T$ eliminated from the tip (the articulated-body recursion, module
    docstring): one backward and one forward `lax.scan` of $2\times2$ updates. Differentiated
    as a `custom_linear_solve` (the derivative is another O(n) solve).
    """
    theta = jnp.asarray(theta, dtype=jnp.float64)
    return _solve_with(_generators(p, theta), jnp.asarray(v, dtype=jnp.float64))


def _forces(p: Pendulum, thetadot: Array, gen: tuple[Array, ...]) -> Array:
    ux, uy, rx, ry, _ = _vectors(gen)
    w = thetadot**2
    # (S w)_i = u_i^perp . sum_{j>i} r_j w_j - r_i . sum_{j<i} u_j^perp w_j, u^perp = (uy, -ux)
    ax, ay = _suffix(rx * w), _suffix(ry * w)
    bx, by = _prefix(uy * w), _prefix(-ux * w)
    sw = uy * ax - ux * ay - (rx * bx + ry * by)
    # F = g r_y is Eq. (8) exactly; `gravity_forces` would recompute sin(theta + psi) and
    # sin(theta) (+35-50 % on the batched forward dynamics).
    return -(sw + damping_forces(p, thetadot) + p.g * ry)


@jax.jit
def generalized_forces(
    p: Pendulum, theta: Float[ArrayLike, " n"], thetadot: Float[ArrayLike, " n"]
) -> Float[Array, " n"]:
    r"""$Q = -\{S[\dot\theta]^2 + C\dot\theta + D + F\}$ (Eqs. 7, 8, 26–29) in $O(n)$.

    $S[\dot\theta]^2$ by prefix sums ($s_{ij} = u_i^\perp\cdot r_j$, $i<j$, skew); damping
    $C\dot\theta + D$ is `pendax._damping.damping_forces`; gravity is $F = g\,r_y$, Eq. (8)
    read off the generators (equal to `gravity_forces`, without its extra transcendentals).
    """
    theta = jnp.asarray(theta, dtype=jnp.float64)
    thetadot = jnp.asarray(thetadot, dtype=jnp.float64)
    return _forces(p, thetadot, _generators(p, theta))


@jax.jit
def forward_dynamics(
    p: Pendulum,
    theta: Float[ArrayLike, " n"],
    thetadot: Float[ArrayLike, " n"],
    tau: Float[ArrayLike, " n"] | None = None,
) -> Float[Array, " n"]:
    r"""$\ddot\theta = M^{-1}(Q + \tau)$ (Eq. 29) in $O(n)$: `generalized_forces` and
    `mass_matrix_solve` sharing one evaluation of the generators.

    Same values as `pendax.forward_dynamics` (to rounding); `tau` is the generalised control
    torque, zero if omitted.
    """
    theta = jnp.asarray(theta, dtype=jnp.float64)
    thetadot = jnp.asarray(thetadot, dtype=jnp.float64)
    gen = _generators(p, theta)
    q = _forces(p, thetadot, gen)
    if tau is not None:
        q = q + jnp.asarray(tau, dtype=jnp.float64)
    return _solve_with(gen, q)


def _shifted_pivots(gen: tuple[Array, ...], lam: Array) -> Array:
    r"""The pivots $\tilde d_k$ of $M - \lambda I$ (the tip recursion of `_solve` with the
    diagonal shifted), bodies $1..n$: $\det(M - \lambda I) = \prod_k \tilde d_k$."""
    c, s, l, ax, ay, diag = gen

    def backward(X, x):
        c, s, l, ax, ay, d = x
        X, (_, _, _, _, dk, _, _, _) = _eliminate(X, c, s, l, ax, ay, d - lam)
        return X, dk

    zero = jnp.zeros((), lam.dtype)
    return jax.lax.scan(backward, (zero, zero, zero), (c, s, l, ax, ay, diag), reverse=True)[1]


@jax.jit
def largest_mass_eigenvalue(p: Pendulum, theta: Float[ArrayLike, " n"]) -> Float[Array, ""]:
    r"""$\lambda_{max}(M(\theta))$ in $O(n)$, to round-off (as `eigvalsh(mass_matrix)[-1]`).

    Laguerre's iteration on $p(\lambda) = \det(M - \lambda I) = \prod_k \tilde d_k(\lambda)$
    from $\operatorname{tr} M$ (above every eigenvalue): for a polynomial with real roots it
    falls monotonically onto the largest one, cubically near it (at most 8 iterations on the
    pendulums of n = 1 ... 1000 tested, 4.5 on average over a sweep's grid states).
    $p'/p = \sum_k \tilde d_k'/\tilde d_k$ and $p''/p$ come from the pivots of the tip
    recursion (`_shifted_pivots`, the LDLᵀ of the negative definite $M - \lambda I$, stable
    without pivoting) and their forward derivatives in $\lambda$: no matrix is formed, and
    nothing overflows. Eq. (53)'s $\lambda_{min}(M_a^{-1})$, which a sweep takes at every step
    and grid time of every sample.
    """
    theta = jnp.asarray(theta, dtype=jnp.float64)
    gen = _generators(p, theta)
    n = theta.shape[-1]
    one = jnp.ones((), theta.dtype)
    eps = jnp.finfo(theta.dtype).eps
    top = jnp.sum(gen[-1]) * (1 + 4 * eps)  # tr M >= every eigenvalue of the SPD M

    def laguerre(state):
        lam, _, k = state
        pivots = lambda x: _shifted_pivots(gen, x)
        (d, d1), (_, d2) = jax.jvp(lambda x: jax.jvp(pivots, (x,), (one,)), (lam,), (one,))
        g = jnp.sum(d1 / d)  # p'/p = sum 1/(lam - lam_i) > 0 right of every root
        h = jnp.sum((d1 / d) ** 2) - jnp.sum(d2 / d)  # sum 1/(lam - lam_i)^2
        new = lam - n / (g + jnp.sqrt(jnp.maximum((n - 1) * (n * h - g * g), 0.0)))
        ok = (g > 0) & (new < lam) & jnp.isfinite(new)  # not at or past the largest root
        return jnp.where(ok, new, lam), ok & (lam - new > 2 * eps * lam), k + 1

    state = (top, jnp.asarray(True), 0)
    return jax.lax.while_loop(lambda st: st[1] & (st[2] < 100), laguerre, state)[0]
