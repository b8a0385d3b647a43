r"""The controller gains and their feasible parametrisation: the quadratic Lyapunov function's
$a_1, a_2, a_{12}$ and decay rate $\alpha$ (Eq. 35, corrected cross term; $\alpha$ tied to
$2a_{12}/a_2$ by default) and the sliding-mode add-on's $k, \varepsilon, \beta$ (Eqs. 40, 44).
"""

from __future__ import annotations

from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._control import LyapunovController, SlidingModeController
from ._lyapunov import QuadraticLyapunov
from ._pendulum import _concrete

__all__ = ["GAIN_NAMES", "GainMap", "complete_gains", "controllers"]

GAIN_NAMES = ("a1", "a2", "a12", "alpha", "k", "eps", "beta")
"""Every gain a `GainMap` knows: Lyapunov (Eq. 35) and sliding-mode (Eqs. 40, 44)."""


def _softplus(z):
    return jnp.logaddexp(z, 0.0)


def _softplus_inv(x):
    x = jnp.asarray(x, jnp.float64)
    return x + jnp.log(-jnp.expm1(-x))


def _logit(u):
    u = jnp.asarray(u, jnp.float64)
    return jnp.log(u) - jnp.log1p(-u)


class GainMap(eqx.Module):
    r"""The map from unconstrained coordinates $z$ (a dict over `GAIN_NAMES`, one real scalar
    each) to gains that are always feasible, and its inverse `to_z`.

    - positive gains ($a_1, a_2, k, \varepsilon, \beta$): $g = g_{min} + \mathrm{softplus}(z)$
      with $g_{min}$ = `floor` (default 1e-8, so that $g > 0$ survives underflow), or, with
      user bounds `bounds[name] = (lo, hi)`, $g = lo + (hi - lo)\,\sigma(z)$ ($0 < lo < hi$);
    - $a_{12} = \rho\sqrt{a_1a_2}$ with $\rho = \rho_{lo} + (\rho_{hi} - \rho_{lo})\sigma(z)$,
      default $(\rho_{lo}, \rho_{hi}) = (10^{-6}, 1 - 10^{-6})$ (`bounds["rho"]` narrows it):
      $a_1a_2 > a_{12}^2$ always (V positive definite), and $a_{12} > 0$ so that the tied
      $\alpha = 2a_{12}/a_2 > 0$ (a $\tanh$ map would allow $a_{12} \le 0$, i.e. $\alpha \le 0$);
    - $\alpha$: tied, $\alpha = 2a_{12}/a_2$ (the consistent value, Sect. 3.2; its coordinate
      is ignored), unless `free_alpha=True`: then $\alpha = (2a_{12}/a_2)\,s$ with
      $s = s_{lo} + (1 - s_{lo})\sigma(z)$, default $s_{lo} = 10^{-3}$ (`bounds["alpha_ratio"]`).
      Below the consistent value the constraint $A\ddot\theta = b$ is inconsistent *on*
      $A = 0$ ($b = (2a_{12}/a_2 - \alpha)V > 0$ there), so such an $\alpha$ is only usable by
      a run that stays off the singular manifold — which is what the `"singular"` objective
      looks for. Both ends of the ratio range lie at $z = \pm\infty$, so `to_z` starts a
      ratio at an end (e.g. the tied $\alpha$) 0.1 % of the range inside it.

    Note: the nominal closed loop is invariant under $(a_1, a_2, a_{12}) \to s(a_1, a_2, a_{12})$
    (V scales, $Q^C$ does not; only the tiny guard $\mu = \delta V$ sees it), so only
    $a_1/a_2$ and $\rho$ matter: `tune` leaves $a_2$ fixed by default.
    """

    free_alpha: bool = eqx.field(static=True, default=False)
    bounds: tuple = eqx.field(static=True, default=())
    floor: float = eqx.field(static=True, default=1e-8)

    def __init__(
        self,
        free_alpha: bool = False,
        bounds: Mapping[str, tuple[float, float]] | None = None,
        floor: float = 1e-8,
    ):
        bounds = dict(bounds or {})
        for nm, b in bounds.items():
            if nm not in ("a1", "a2", "k", "eps", "beta", "rho", "alpha_ratio"):
                raise ValueError(
                    f"bounds: unknown key {nm!r} (bound a12 through 'rho' = a12/sqrt(a1*a2) "
                    "and a free alpha through 'alpha_ratio' = alpha/(2*a12/a2))."
                )
            lo, hi = (float(x) for x in b)
            unit = nm in ("rho", "alpha_ratio")
            if not (0 < lo < hi) or (unit and hi > 1):
                raise ValueError(
                    f"bounds[{nm!r}]: need 0 < lo < hi{' <= 1' if unit else ''}, got {b}."
                )
        if not floor > 0:
            raise ValueError(f"floor: must be positive, got {floor}.")
        self.free_alpha = bool(free_alpha)
        self.bounds = tuple(sorted((k, (float(v[0]), float(v[1]))) for k, v in bounds.items()))
        self.floor = float(floor)

    def _bound(self, name):
        return dict(self.bounds).get(name)

    def _pos(self, name, z):
        b = self._bound(name)
        if b is None:
            return self.floor + _softplus(z)
        return b[0] + (b[1] - b[0]) * jax.nn.sigmoid(z)

    def _pos_inv(self, name, g):
        b = self._bound(name)
        if b is None:
            return _softplus_inv(g - self.floor)
        return _logit((g - b[0]) / (b[1] - b[0]))

    def _unit(self, name, z, default):
        lo, hi = self._bound(name) or default
        return lo + (hi - lo) * jax.nn.sigmoid(z)

    def _unit_inv(self, name, u, default):
        lo, hi = self._bound(name) or default
        return _logit((u - lo) / (hi - lo))

    def to_gains(self, z: Mapping[str, Array]) -> dict[str, Array]:
        """All gains (dict over `GAIN_NAMES`) from the coordinates `z` (traceable)."""
        z = {k: jnp.asarray(z[k], jnp.float64) for k in GAIN_NAMES}
        g = {}
        for nm in ("a1", "a2", "k", "eps", "beta"):
            g[nm] = self._pos(nm, z[nm])
        rho = self._unit("rho", z["a12"], _RHO)
        g["a12"] = rho * jnp.sqrt(g["a1"] * g["a2"])
        alpha_c = 2 * g["a12"] / g["a2"]
        if self.free_alpha:
            g["alpha"] = alpha_c * self._unit("alpha_ratio", z["alpha"], _ALPHA_RATIO)
        else:
            g["alpha"] = alpha_c
        return {k: g[k] for k in GAIN_NAMES}

    def to_z(self, gains: Mapping[str, float]) -> dict[str, Array]:
        """The coordinates of feasible `gains` (missing ones: the paper's; `alpha` missing or
        None: tied). Raises `ValueError` for infeasible gains."""
        g = complete_gains(gains)
        z = {}
        for nm in ("a1", "a2", "k", "eps", "beta"):
            z[nm] = self._pos_inv(nm, g[nm])
        z["a12"] = self._unit_inv("rho", g["a12"] / jnp.sqrt(g["a1"] * g["a2"]), _RHO)
        if self.free_alpha:
            lo, hi = self._bound("alpha_ratio") or _ALPHA_RATIO
            ratio = g["alpha"] / (2 * g["a12"] / g["a2"])
            # the top of the range (the consistent alpha, by default) is at z = +inf, where
            # the gradient vanishes: start a hair inside it instead
            ratio = jnp.clip(ratio, lo + 1e-3 * (hi - lo), hi - 1e-3 * (hi - lo))
            z["alpha"] = self._unit_inv("alpha_ratio", ratio, _ALPHA_RATIO)
        else:
            z["alpha"] = jnp.asarray(0.0)
        return {k: z[k] for k in GAIN_NAMES}


_RHO = (1e-6, 1 - 1e-6)
_ALPHA_RATIO = (1e-3, 1.0)


_DEFAULT_GAINS = dict(a1=1.0, a2=1.0, a12=0.5, k=10.0, eps=1e-4, beta=1e5)


def complete_gains(g: Mapping[str, float]) -> dict:
    """Every gain, missing ones the paper's; checked for feasibility when concrete."""
    for k in g:
        if k not in GAIN_NAMES:
            raise ValueError(f"gains: unknown gain {k!r}; known: {GAIN_NAMES}.")
    out = {k: jnp.asarray(g.get(k, v), jnp.float64) for k, v in _DEFAULT_GAINS.items()}
    alpha = g.get("alpha")
    out["alpha"] = 2 * out["a12"] / out["a2"] if alpha is None else jnp.asarray(alpha, jnp.float64)
    c = {k: _concrete(v) for k, v in out.items()}
    if all(v is not None for v in c.values()):
        a1, a2, a12 = (float(c[k]) for k in ("a1", "a2", "a12"))
        if not (a1 > 0 and a2 > 0 and a12 > 0 and a1 * a2 > a12**2):
            raise ValueError(
                "gains: need a1 > 0, a2 > 0 and 0 < a12 < sqrt(a1*a2) (V positive definite, "
                f"alpha = 2*a12/a2 > 0), got a1={a1}, a2={a2}, a12={a12}."
            )
        for k in ("k", "eps", "beta"):
            if not (np.isfinite(float(c[k])) and float(c[k]) > 0):
                raise ValueError(f"gains: {k} must be positive and finite, got {float(c[k])}.")
        al = float(c["alpha"])
        if not (0 < al <= 2 * a12 / a2 * (1 + 1e-12)):
            raise ValueError(
                f"gains: alpha must lie in (0, 2*a12/a2] = (0, {2 * a12 / a2}], got {al}."
            )
    return out


def controllers(
    gains: Mapping[str, Array], theta_f: Float[Array, " n"], delta: Float[Array, ""]
) -> tuple[LyapunovController, SlidingModeController]:
    """The `LyapunovController` (guard `delta`, target `theta_f`) and `SlidingModeController`
    for `gains` (a dict over `GAIN_NAMES`; traceable)."""
    V = QuadraticLyapunov(theta_f, gains["a1"], gains["a2"], gains["a12"], gains["alpha"])
    ctrl = LyapunovController(V, delta=delta)
    smc = SlidingModeController(gains["k"], gains["eps"], gains["beta"])
    return ctrl, smc
