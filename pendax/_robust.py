r"""The robustness certificate of Sect. 4 / Appendix: the $\beta$ that Eq. (53) requires."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._chain import largest_mass_eigenvalue
from ._dynamics import forward_dynamics
from ._pendulum import Pendulum
from ._uncertainty import UncertaintyModel, paper_uncertainty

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
    thetadd: Float[Array, " n"] | None = None,
) -> Float[Array, ""]:
    r"""Right side of Eq. (53) at one instant: $(\|\delta\ddot q\| + k\|\dot e_a\|)/\lambda_{min}$,

    $\delta\ddot q = M_a^{-1}(Q_a + Q^C) - M^{-1}(Q + Q^C)$ (Eq. 54) and
    $\lambda_{min} = \lambda_{min}(M_a^{-1}) = 1/\lambda_{max}(M_a)$; `thetadd`, where known, is
    the nominal $M^{-1}(Q + Q^C)$.
    """
    if thetadd is None:
        thetadd = forward_dynamics(p, theta, thetadot, Q_c)
    dq = forward_dynamics(p_actual, theta_a, thetadot_a, Q_c) - thetadd
    lam_max = largest_mass_eigenvalue(p_actual, theta_a)
    return (jnp.linalg.norm(dq) + k * jnp.linalg.norm(thetadot_a - thetadot)) * lam_max


@eqx.filter_jit
def _worst_over(p, actuals, k, Q_c, theta, thetadot):
    def per_actual(pa):
        f = lambda q, th, thd: beta_required(p, pa, k, q, th, thd, th, thd)
        return jnp.max(jax.vmap(f)(Q_c, theta, thetadot))

    return jax.vmap(per_actual)(actuals)


def propose_beta(
    p: Pendulum,
    result,
    k: float = 10.0,
    model: UncertaintyModel | None = None,
    samples: int = 64,
    seed: int = 0,
    safety: float = 10.0,
) -> dict:
    r"""Propose $\beta$ from a nominal run and a model of the parameter uncertainty.

    Along the nominal run `result` (a `NominalResult`), the right side of Eq. (53) is evaluated
    with the actual state on the nominal one ($e_a \approx 0$, as the add-on keeps it, Eq. 45)
    for the four corners of `model`'s parameter box (`UncertaintyModel.corners`) and `samples`
    draws from it (`UncertaintyModel.sample`, seeded by `seed`); the worst value times `safety`
    is proposed. `model` defaults to `paper_uncertainty(p.n)` (densities 7850 ± 150 kg/m³,
    Sect. 4.2).

    **Returns:** a dict with `beta` (proposed), `beta_worst_estimate`, `worst_params` (the
    parameter values of the worst draw, by name), `samples` (draws evaluated, corners
    included).
    """
    if not (samples >= 0 and safety >= 1 and k > 0):
        raise ValueError("samples >= 0, safety >= 1 and k > 0 are required.")
    model = paper_uncertainty(p.n) if model is None else model
    values, actuals = model.corners(p)
    if samples > 0:
        drawn, more = model.sample(jax.random.PRNGKey(seed), p, int(samples))
        values = {nm: jnp.concatenate([values[nm], drawn[nm]]) for nm in values}
        actuals = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), actuals, more)
    worst = np.asarray(_worst_over(p, actuals, k, result.Q_c, result.theta, result.thetadot))
    j = int(np.argmax(worst))
    return {
        "beta": float(safety * worst[j]),
        "beta_worst_estimate": float(worst[j]),
        "worst_params": {nm: np.asarray(v[j]).tolist() for nm, v in values.items()},
        "samples": int(len(worst)),
    }
