r"""Hinge damping of the chain (Sect. 2, Eqs. 24–27): linear $C\dot\theta$ and cubic
$D(\dot\theta)$ from the relative rates $\Delta\omega_i = \dot\theta_i - \dot\theta_{i-1}$ at the
hinges, and the power they dissipate.

Pure, jitted, one pendulum and one state; batch with `jax.vmap` (`dissipation_rate` also
takes a batch of rates `(..., n)` itself). Used by both routes of the
dynamics (`pendax._dynamics`, `pendax._chain`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._pendulum import Pendulum, over_states

__all__ = ["damping_matrix", "cubic_damping", "hinge_torques", "damping_forces", "dissipation_rate"]


@jax.jit
def damping_matrix(p: Pendulum) -> Float[Array, "n n"]:
    r"""Linear damping matrix $C$, Eq. (26): tridiagonal, $c_{ii} = \hat c_i + \hat c_{i+1}$,
    $c_{i,i+1} = c_{i+1,i} = -\hat c_{i+1}$, $\hat c_{n+1} = 0$."""
    c_next = jnp.concatenate([p.c_hat[1:], jnp.zeros(1)])
    off = -p.c_hat[1:]
    return jnp.diag(p.c_hat + c_next) + jnp.diag(off, 1) + jnp.diag(off, -1)


def _relative_rates(thetadot: Array) -> Array:
    return thetadot - jnp.concatenate([jnp.zeros(1), thetadot[:-1]])


def _hinge_to_generalized(t: Array) -> Array:
    """Virtual work of hinge torques $t_i$ (hinge $i$ between bodies $i-1$ and $i$): $t_i - t_{i+1}$."""
    return t - jnp.concatenate([t[1:], jnp.zeros(1)])


@jax.jit
def cubic_damping(p: Pendulum, thetadot: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    r"""Cubic damping vector $D(\dot\theta)$, Eq. (27):
    $d_i = \hat d_i(\dot\theta_i - \dot\theta_{i-1})^3 - \hat d_{i+1}(\dot\theta_{i+1} - \dot\theta_i)^3$."""
    w = _relative_rates(jnp.asarray(thetadot, dtype=jnp.float64))
    return _hinge_to_generalized(p.d_hat * w**3)


@jax.jit
def hinge_torques(p: Pendulum, thetadot: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    r"""Dissipative torque at each hinge, Eq. (24): $\hat c_i\Delta\omega_i + \hat d_i\Delta\omega_i^3$."""
    w = _relative_rates(jnp.asarray(thetadot, dtype=jnp.float64))
    return p.c_hat * w + p.d_hat * w**3


@jax.jit
def damping_forces(p: Pendulum, thetadot: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    r"""Generalised damping force $C\dot\theta + D(\dot\theta)$ (Eqs. 25–27)."""
    return _hinge_to_generalized(hinge_torques(p, thetadot))


@jax.jit
@over_states
def dissipation_rate(p: Pendulum, thetadot: Float[ArrayLike, " n"]) -> Float[Array, ""]:
    r"""Power dissipated in the hinges, $\sum_i(\hat c_i\Delta\omega_i^2 + \hat d_i\Delta\omega_i^4) \ge 0$
    (Eq. 24 times $\Delta\omega_i$); a batch of rates `(..., n)` gives `(...)`."""
    w = _relative_rates(jnp.asarray(thetadot, dtype=jnp.float64))
    return jnp.sum(p.c_hat * w**2 + p.d_hat * w**4)
