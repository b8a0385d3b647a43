r"""Static equilibria of the pendulum: $F(\theta) = 0$ (Eq. 8), and their stability."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._dynamics import gravity_forces
from ._pendulum import Pendulum, _mbar

__all__ = ["static_equilibrium", "equilibrium_stiffness"]


@jax.jit
def static_equilibrium(p: Pendulum) -> Float[Array, " n"]:
    r"""The stable static equilibrium ("hanging at rest") of the pendulum.

    $f_i$ of Eq. (8) depends on $\theta_i$ alone:
    $f_i = g l_i\,\mathrm{Im}\{(m_ib_ie^{i\psi_i} + \bar m_i)e^{i\theta_i}\}$, so $F = 0$
    decouples body by body and is solved in closed form, $\theta_i = -\arg(m_ib_ie^{i\psi_i} + \bar m_i)$,
    the root where $\partial f_i/\partial\theta_i = g l_i|m_ib_ie^{i\psi_i} + \bar m_i| > 0$,
    i.e. the potential energy's minimum. For the paper's L-bodies
    $\theta_1 \approx -0.026$ rad, ..., $\theta_{10} = -\psi$ (docs/paper-notes.md, 'The start state'), not $\theta = 0$.
    Check with `gravity_forces(p, theta) == 0` and `equilibrium_stiffness(p, theta) > 0`.
    """
    re = p.m * p.b * jnp.cos(p.psi) + _mbar(p.m)
    im = p.m * p.b * jnp.sin(p.psi)
    return -jnp.arctan2(im, re)


@jax.jit
def equilibrium_stiffness(p: Pendulum, theta: Float[Array, " n"]) -> Float[Array, "n n"]:
    r"""$\partial F/\partial\theta$, the stiffness of gravity about a static state (diagonal here);
    positive definite at a stable equilibrium."""
    return jax.jacfwd(gravity_forces, argnums=1)(p, jnp.asarray(theta, dtype=jnp.float64))
