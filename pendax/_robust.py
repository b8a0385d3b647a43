r"""The robustness certificate of Sect. 4 / Appendix: the $\beta$ that Eq. (53) requires."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._dynamics import forward_dynamics, mass_matrix
from ._linalg import max_eigenvalue_spd
from ._pendulum import Pendulum

__all__ = ["beta_required", "propose_beta"]


def beta_required(
    p: Pendulum,
    p_actual: Pendulum,
    k: Float[ArrayLike, ""],
    Q_c: Float[Array, " n"],
    theta: Float[Array, " n"],
    thetadot: Float[Array, " n"],
    theta_a: Float[Array, " n"],
    thetadot_a: Float[Array, " n"],
) -> Float[Array, ""]:
    r"""Right side of Eq. (53) at one instant: $(\|\delta\ddot q\| + k\|\dot e_a\|)/\lambda_{min}$,

    $\delta\ddot q = M_a^{-1}(Q_a + Q^C) - M^{-1}(Q + Q^C)$ (Eq. 54) and
    $\lambda_{min} = \lambda_{min}(M_a^{-1}) = 1/\lambda_{max}(M_a)$.
    """
    dq = forward_dynamics(p_actual, theta_a, thetadot_a, Q_c) - forward_dynamics(
        p, theta, thetadot, Q_c
    )
    lam_min = 1.0 / max_eigenvalue_spd(mass_matrix(p_actual, theta_a))
    return (jnp.linalg.norm(dq) + k * jnp.linalg.norm(thetadot_a - thetadot)) / lam_min


@eqx.filter_jit
def _worst_over(p, actuals, k, Q_c, theta, thetadot):
    # lax.map, not vmap: see pendax._simulate._diagnose (batched LAPACK can hang on CPU)
    def per_actual(pa):
        f = lambda a: beta_required(p, pa, k, a[0], a[1], a[2], a[1], a[2])
        return jnp.max(jax.lax.map(f, (Q_c, theta, thetadot)))

    return jax.lax.map(per_actual, actuals)


def propose_beta(
    p: Pendulum,
    result,
    k: float = 10.0,
    density_rel: float = 150.0 / 7850.0,
    samples: int = 64,
    seed: int = 0,
    safety: float = 10.0,
) -> dict:
    r"""Propose $\beta$ from a nominal run and a bound on the parameter uncertainty.

    The actual pendulum's per-body densities (so $m_i$ and $J_i$) are taken uncertain within
    $\pm$`density_rel` (Sect. 4.2: ±150 kg/m³ of 7850). Along the nominal run `result`
    (a `NominalResult`), the right side of Eq. (53) is evaluated with the actual state on the
    nominal one ($e_a \approx 0$, as the add-on keeps it, Eq. 45) for the all-high and all-low
    corners, the alternating corners and `samples` uniform draws of the uncertainty box; the
    worst value times `safety` is proposed.

    **Returns:** a dict with `beta` (proposed), `beta_worst_estimate`, `worst_scale` (the
    density factors of the worst draw), `samples`.
    """
    if not (density_rel > 0 and samples >= 0 and safety >= 1 and k > 0):
        raise ValueError("density_rel > 0, samples >= 0, safety >= 1 and k > 0 are required.")
    n = p.n
    rng = np.random.default_rng(seed)
    corners = [np.ones(n), -np.ones(n), (-1.0) ** np.arange(n), -((-1.0) ** np.arange(n))]
    draws = np.concatenate([np.stack(corners), rng.uniform(-1, 1, (samples, n))])
    scales = 1.0 + density_rel * draws
    actuals = jax.vmap(lambda s: eqx.tree_at(lambda q: (q.m, q.J), p, (p.m * s, p.J * s)))(
        jnp.asarray(scales)
    )
    worst = np.asarray(_worst_over(p, actuals, k, result.Q_c, result.theta, result.thetadot))
    j = int(np.argmax(worst))
    return {
        "beta": float(safety * worst[j]),
        "beta_worst_estimate": float(worst[j]),
        "worst_scale": scales[j].tolist(),
        "samples": int(len(scales)),
    }
