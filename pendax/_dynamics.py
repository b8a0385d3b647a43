r"""Equations of motion of the damped n-body planar pendulum (Sect. 2, Eqs. 3–8, 24–29).

$$M(\theta)\ddot\theta + S(\theta)[\dot\theta]^2 + C\dot\theta + D(\dot\theta) + F(\theta)
= \tau, \qquad Q := -\{S[\dot\theta]^2 + C\dot\theta + D + F\}.$$

All functions are pure, take one pendulum and one state, are vectorised over the bodies (no
Python loop) and jitted; batch them with `jax.vmap`. The per-state measures — `kinetic_energy`,
`potential_energy`, `energy`, `hinge_positions`, `cm_positions` — also take a batch of states
`(..., n)` (a trajectory `(T, n)`: `energy(p, res.theta, res.thetadot)`) and map over its
leading axes (`pendax._pendulum.over_states`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from . import _chain
from ._damping import damping_forces
from ._pendulum import Pendulum, _mbar, over_states

__all__ = [
    "mass_matrix",
    "coriolis_matrix",
    "gravity_forces",
    "generalized_forces",
    "forward_dynamics",
    "spd_solve",
    "kinetic_energy",
    "potential_energy",
    "energy",
    "CHAIN_MIN_N",
    "METHODS",
    "hinge_positions",
    "cm_positions",
]


METHODS = ("auto", "dense", "chain")

# Smallest n at which `method="auto"` takes the O(n) route (`pendax._chain`) in
# `forward_dynamics` and the Eq. (36) controller; the dense Eqs. (4)-(8) below it. Measured
# on jaxlib 0.12.0.1 (2-core CPU, `benchmarks/bench_scaling.py` and `bench_kernel.py`): the
# O(n) route is faster at every n from 1 on, single and batched; the closed-loop RHS Jacobian
# (what a Rodas5P step is bound by) at n = 10 costs 11 us against 69 us dense, and the paper's
# nominal case (i) runs in 55 ms against 130 ms. The dense route stays the readable
# reference (`method="dense"`). Read at trace time: changing it does not re-trace compiled
# functions.
CHAIN_MIN_N = 1


def use_chain(n: int, method: str = "auto") -> bool:
    """Whether `method` ("auto", "dense" or "chain") takes the O(n) route at `n` bodies
    (`n` is a static shape: a Python decision, fine under `jit`)."""
    if method not in METHODS:
        raise ValueError(f"method: must be one of {METHODS}, got {method!r}.")
    return method == "chain" or (method == "auto" and n >= CHAIN_MIN_N)


def _pair_terms(p: Pendulum, theta: Array, kind: str) -> Array:
    r"""$K_{ij} = l_i l_j [m_j b_j\,\mathrm{trig}(\theta_{ij} - \psi_j) + \bar m_j\,\mathrm{trig}\,\theta_{ij}]$,
    trig = cos (`kind="cos"`) or sin.

    By the angle-difference identities from $\cos\theta_i, \sin\theta_i$ alone: $2n$
    transcendentals instead of $4n^2$ (they were ~80 % of a forward-dynamics evaluation).
    """
    c, s = jnp.cos(theta), jnp.sin(theta)
    cos_ij = jnp.outer(c, c) + jnp.outer(s, s)
    sin_ij = jnp.outer(s, c) - jnp.outer(c, s)
    mb = p.m * p.b
    u = (mb * jnp.cos(p.psi) + _mbar(p.m))[None, :]
    w = (mb * jnp.sin(p.psi))[None, :]
    trig = cos_ij * u + sin_ij * w if kind == "cos" else sin_ij * u - cos_ij * w
    return jnp.outer(p.l, p.l) * trig


@jax.jit
def mass_matrix(p: Pendulum, theta: Float[ArrayLike, " n"]) -> Float[Array, "n n"]:
    r"""Mass matrix $M(\theta)$, Eqs. (4)–(5): symmetric positive definite.

    $m_{ii} = J_i + l_i^2(m_i b_i^2 + \bar m_i)$,
    $m_{ij} = l_i l_j[m_j b_j\cos(\theta_{ij} - \psi_j) + \bar m_j\cos\theta_{ij}]$ for $i<j$.
    """
    theta = jnp.asarray(theta, dtype=jnp.float64)
    k = _pair_terms(p, theta, "cos")
    upper = jnp.triu(k, 1)
    diag = p.J + p.l**2 * (p.m * p.b**2 + _mbar(p.m))
    return upper + upper.T + jnp.diag(diag)


@jax.jit
def coriolis_matrix(p: Pendulum, theta: Float[ArrayLike, " n"]) -> Float[Array, "n n"]:
    r"""The skew-symmetric matrix $S(\theta)$ of Eq. (7), multiplying $[\dot\theta]^2$.

    $s_{ij} = l_i l_j[m_j b_j\sin(\theta_{ij} - \psi_j) + \bar m_j\sin\theta_{ij}]$ for $i<j$,
    $s_{ji} = -s_{ij}$.
    """
    theta = jnp.asarray(theta, dtype=jnp.float64)
    upper = jnp.triu(_pair_terms(p, theta, "sin"), 1)
    return upper - upper.T


@jax.jit
def gravity_forces(p: Pendulum, theta: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    r"""Gravity vector $F(\theta)$, Eq. (8): $f_i = g l_i\{m_i b_i\sin(\theta_i + \psi_i) + \bar m_i\sin\theta_i\}$."""
    theta = jnp.asarray(theta, dtype=jnp.float64)
    return p.g * p.l * (p.m * p.b * jnp.sin(theta + p.psi) + _mbar(p.m) * jnp.sin(theta))


@jax.jit
def generalized_forces(
    p: Pendulum, theta: Float[ArrayLike, " n"], thetadot: Float[ArrayLike, " n"]
) -> Float[Array, " n"]:
    r"""$Q(\theta, \dot\theta) = -\{S[\dot\theta]^2 + C\dot\theta + D + F\}$, Eq. (29)."""
    theta = jnp.asarray(theta, dtype=jnp.float64)
    thetadot = jnp.asarray(thetadot, dtype=jnp.float64)
    s = coriolis_matrix(p, theta)
    return -(s @ thetadot**2 + damping_forces(p, thetadot) + gravity_forces(p, theta))


def spd_solve(a: Float[Array, "n n"], rhs: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    r"""Solve $a x = \mathrm{rhs}$ for symmetric positive definite $a$ by Cholesky (LAPACK).

    A `jax.lax.custom_linear_solve`: its derivatives, $\dot x = a^{-1}(\dot{\mathrm{rhs}} - \dot a x)$
    and the transpose, are solves with the same $a$, never derivatives of the factorisation
    (differentiating through `cholesky` costs ~50× more under `jacfwd`). Batched by `vmap` into
    one batched LAPACK call.
    """
    rhs = jnp.asarray(rhs)
    vec = rhs.ndim == 1
    r = rhs[:, None] if vec else rhs
    x = jax.lax.custom_linear_solve(
        lambda v: a @ v,
        r,
        solve=lambda _, v: jax.scipy.linalg.cho_solve(
            jax.scipy.linalg.cho_factor(a, lower=True), v
        ),
        symmetric=True,
    )
    return x[:, 0] if vec else x


@functools.partial(jax.jit, static_argnames="method")
def forward_dynamics(
    p: Pendulum,
    theta: Float[ArrayLike, " n"],
    thetadot: Float[ArrayLike, " n"],
    tau: Float[ArrayLike, " n"] | None = None,
    method: str = "auto",
) -> Float[Array, " n"]:
    r"""Angular accelerations $\ddot\theta = M^{-1}(Q + \tau)$ (Eq. 29).

    `tau` is the generalised control torque ($Q^C$, or $Q^C + Q^u$), zero if omitted.
    `method="dense"`: $M$ and $Q$ of Eqs. (4)-(8) and Cholesky, $O(n^3)$; `"chain"`: the
    O(n) route of `pendax._chain` (same values to rounding); `"auto"` (default): the chain
    from `CHAIN_MIN_N` (= 1: measured faster at every n) bodies on.
    """
    theta = jnp.asarray(theta, dtype=jnp.float64)
    if use_chain(theta.shape[-1], method):
        return _chain.forward_dynamics(p, theta, thetadot, tau)
    q = generalized_forces(p, theta, thetadot)
    if tau is not None:
        q = q + jnp.asarray(tau, dtype=jnp.float64)
    return spd_solve(mass_matrix(p, theta), q)


@jax.jit
@over_states
def kinetic_energy(
    p: Pendulum, theta: Float[ArrayLike, " n"], thetadot: Float[ArrayLike, " n"]
) -> Float[Array, ""]:
    r"""$T = \tfrac12\dot\theta^T M(\theta)\dot\theta$; a batch of states `(..., n)` gives `(...)`."""
    thetadot = jnp.asarray(thetadot, dtype=jnp.float64)
    return 0.5 * thetadot @ mass_matrix(p, theta) @ thetadot


@jax.jit
@over_states
def potential_energy(p: Pendulum, theta: Float[ArrayLike, " n"]) -> Float[Array, ""]:
    r"""Gravitational potential $U = \sum_i m_i g y_i$ of the CMs (Eq. 12), zero at the pivot
    height; a batch of states `(..., n)` gives `(...)`."""
    return p.g * jnp.sum(p.m * cm_positions(p, theta)[:, 1])


@jax.jit
@over_states
def energy(
    p: Pendulum, theta: Float[ArrayLike, " n"], thetadot: Float[ArrayLike, " n"]
) -> Float[Array, ""]:
    """Total mechanical energy $T + U$; conserved when undamped and uncontrolled. A batch of
    states `(..., n)` (e.g. a run's `theta`, `thetadot`, `(T, n)`) gives `(...)`."""
    return kinetic_energy(p, theta, thetadot) + potential_energy(p, theta)


@jax.jit
@over_states
def hinge_positions(p: Pendulum, theta: Float[ArrayLike, " n"]) -> Float[Array, "n+1 2"]:
    r"""Positions of the pivot O, the hinges $O_1 \dots O_{n-1}$ and the tip $O_n$ (Fig. 1),
    `(n+1, 2)`; `(..., n+1, 2)` for a batch of states `(..., n)`."""
    theta = jnp.asarray(theta, dtype=jnp.float64)
    seg = p.l[:, None] * jnp.stack([jnp.sin(theta), -jnp.cos(theta)], axis=-1)
    return jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(seg, axis=0)])


@jax.jit
@over_states
def cm_positions(p: Pendulum, theta: Float[ArrayLike, " n"]) -> Float[Array, "n 2"]:
    r"""Centre-of-mass positions $(x_i, y_i)$, Eq. (12): upper hinge + $b_i l_i$ at angle
    $\theta_i + \psi_i$, `(n, 2)`; `(..., n, 2)` for a batch of states `(..., n)`."""
    theta = jnp.asarray(theta, dtype=jnp.float64)
    phi = theta + p.psi
    off = (p.b * p.l)[:, None] * jnp.stack([jnp.sin(phi), -jnp.cos(phi)], axis=-1)
    return hinge_positions(p, theta)[:-1] + off
