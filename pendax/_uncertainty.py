r"""Uncertainty of the actual pendulum's parameters (Sect. 4.2): per-body distributions, the
model that draws actual pendulums from them, and the corners of its parameter box.

The one sampler of actual systems: the sweeps, `propose_beta` and robust tuning all draw through
`UncertaintyModel.sample` (sample $i$ from `fold_in(key, i)`, so a sample does not depend on
how many are drawn) and `UncertaintyModel.corners`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._pendulum import PAPER_DENSITY, Pendulum, _concrete, paper_pendulum

__all__ = [
    "Uniform",
    "Normal",
    "UncertaintyModel",
    "paper_uncertainty",
    "sample_actual_pendulums",
]

_FIELDS = ("density", "m", "J", "l", "b", "psi", "c_hat", "d_hat")


class Uniform(eqx.Module):
    """Per-body uniform distribution on `[low, high]` (scalars broadcast over the bodies)."""

    low: Float[Array, "..."]
    high: Float[Array, "..."]

    def __init__(self, low: ArrayLike, high: ArrayLike):
        self.low = jnp.asarray(low, dtype=jnp.float64)
        self.high = jnp.asarray(high, dtype=jnp.float64)
        lo, hi = _concrete(self.low), _concrete(self.high)
        if lo is not None and hi is not None:
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
                raise ValueError(f"Uniform: need finite low < high, got low={lo}, high={hi}.")

    def sample(self, key, shape):
        return jax.random.uniform(key, shape, minval=self.low, maxval=self.high)


class Normal(eqx.Module):
    """Per-body normal distribution `N(mean, std²)` truncated to `[low, high]`."""

    mean: Float[Array, "..."]
    std: Float[Array, "..."]
    low: Float[Array, "..."]
    high: Float[Array, "..."]

    def __init__(
        self, mean: ArrayLike, std: ArrayLike, low: ArrayLike = -np.inf, high: ArrayLike = np.inf
    ):
        self.mean, self.std, self.low, self.high = (
            jnp.asarray(x, dtype=jnp.float64) for x in (mean, std, low, high)
        )
        c = [_concrete(x) for x in (self.mean, self.std, self.low, self.high)]
        if all(x is not None for x in c):
            mean, std, lo, hi = c
            if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
                raise ValueError(f"Normal: need a finite mean and std > 0, got {mean}, {std}.")
            if not np.all(hi > lo) or not np.all((mean >= lo) & (mean <= hi)):
                raise ValueError(f"Normal: need low < mean < high, got low={lo}, high={hi}.")

    def sample(self, key, shape):
        lo = (self.low - self.mean) / self.std
        hi = (self.high - self.mean) / self.std
        return self.mean + self.std * jax.random.truncated_normal(key, lo, hi, shape)


class UncertaintyModel(eqx.Module):
    """Distributions of the actual pendulum's parameters.

    `dists` maps a parameter name to a `Uniform` or `Normal` drawn per body: `"density"`
    (scales `m` and `J` from `reference_density`, as in Sect. 4.2), or any `Pendulum` field
    `"m"`, `"J"`, `"l"`, `"b"`, `"psi"`, `"c_hat"`, `"d_hat"` (absolute values). Parameters not
    named keep their nominal values. Every draw must be a valid `Pendulum`, so the bounds are
    checked at construction, never clipped: a positive parameter (density, m, J, l, b) needs a
    positive lower bound — a `Normal` for one needs `low=` (its default is -inf) — and
    damping a non-negative one.
    """

    dists: dict
    reference_density: float = eqx.field(static=True, default=PAPER_DENSITY)

    def __check_init__(self):
        if not self.dists:
            raise ValueError("dists: name at least one uncertain parameter.")
        for k, d in self.dists.items():
            if k not in _FIELDS:
                raise ValueError(f"dists: unknown parameter {k!r}; choose from {_FIELDS}.")
            if not isinstance(d, Uniform | Normal):
                raise ValueError(f"dists[{k!r}]: must be Uniform or Normal.")
            lo = _concrete(d.low)
            if k in ("density", "m", "J", "l", "b") and lo is not None and np.any(lo <= 0):
                hint = " (give the Normal a positive `low=`)" if isinstance(d, Normal) else ""
                raise ValueError(
                    f"dists[{k!r}]: {k} is positive, so the lower bound must be positive, got "
                    f"{lo}{hint}."
                )
            if k in ("c_hat", "d_hat") and lo is not None and np.any(lo < 0):
                raise ValueError(f"dists[{k!r}]: the lower bound must be non-negative, got {lo}.")

    def sample(self, key: Array, p: Pendulum, num: int) -> tuple[dict, Pendulum]:
        """`num` actual pendulums around `p`: `(values, batched_pendulum)`, `values[name]`
        of shape `(num, n)`. Sample `i` depends only on `(key, i)`, not on `num`."""
        if not (isinstance(num, int | np.integer) and num > 0):
            raise ValueError(f"samples: must be a positive integer, got {num!r}.")
        return self.sample_at(key, p, np.arange(num))

    def sample_at(self, key: Array, p: Pendulum, indices: ArrayLike) -> tuple[dict, Pendulum]:
        """The samples `indices` (sample $i$ from `fold_in(key, i)`), as for `sample`."""
        self._check_bodies(p)
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(indices))
        return _sample_keys(self, p, keys)

    def _check_bodies(self, p: Pendulum) -> None:
        for nm, d in self.dists.items():
            for field in ("low", "high"):
                shape = jnp.shape(getattr(d, field))
                if shape not in ((), (p.n,)):
                    raise ValueError(
                        f"dists[{nm!r}]: its {field} has shape {shape}; the pendulum has "
                        f"n = {p.n} bodies (use a scalar or shape ({p.n},))."
                    )

    def corners(self, p: Pendulum) -> tuple[dict, Pendulum]:
        """Four corners of the parameter box around `p`: every body at its lower bounds, every
        body at its upper bounds, and the two alternating patterns (low-high-low..., and its
        mirror), as `(values, batched_pendulum)` like `sample`. Needs finite bounds."""
        self._check_bodies(p)
        signs = np.stack([np.ones(p.n), -np.ones(p.n), (-1.0) ** np.arange(p.n),
                          -((-1.0) ** np.arange(p.n))])  # fmt: skip
        vals = {}
        for nm, d in self.dists.items():
            lo = jnp.broadcast_to(d.low, (p.n,))
            hi = jnp.broadcast_to(d.high, (p.n,))
            c_lo, c_hi = _concrete(lo), _concrete(hi)
            if c_lo is not None and not (np.all(np.isfinite(c_lo)) and np.all(np.isfinite(c_hi))):
                raise ValueError(f"dists[{nm!r}]: corners need finite low and high bounds.")
            vals[nm] = jnp.where(jnp.asarray(signs) > 0, hi, lo)
        return vals, jax.vmap(lambda v: _actual(self, p, v))(vals)


def _actual(model: UncertaintyModel, p: Pendulum, vals: dict) -> Pendulum:
    """The actual pendulum with the parameter values `vals` (per-body arrays by name)."""
    q = p
    if "density" in vals:
        q = q.with_densities(vals["density"], model.reference_density)
    for nm in sorted(vals):
        if nm != "density":
            q = eqx.tree_at(lambda r, nm=nm: getattr(r, nm), q, vals[nm])
    return q


@eqx.filter_jit
def _sample_keys(model: UncertaintyModel, p: Pendulum, keys: Array):
    names = sorted(model.dists)

    def one(k):
        sub = jax.random.split(k, len(names))
        vals = {nm: model.dists[nm].sample(s, (p.n,)) for nm, s in zip(names, sub, strict=True)}
        return vals, _actual(model, p, vals)

    return jax.vmap(one)(keys)


def paper_uncertainty(n: int = 10, halfwidth: float = 150.0) -> UncertaintyModel:
    """Per-body density uniform in 7850 ± `halfwidth` kg/m³ (Sect. 4.2)."""
    return UncertaintyModel({"density": Uniform(jnp.full(n, PAPER_DENSITY - halfwidth),
                                                jnp.full(n, PAPER_DENSITY + halfwidth))})  # fmt: skip


def sample_actual_pendulums(
    n: int = 10, samples: int = 16, seed: int = 0, halfwidth: float = 150.0
) -> Pendulum:
    """`samples` actual pendulums of the paper (`paper_pendulum(n)`) with per-body densities
    drawn from `paper_uncertainty(n, halfwidth)` (default 7850 ± 150 kg/m³, Sect. 4.2) with
    `PRNGKey(seed)`, stacked on a leading axis (for vmap)."""
    return paper_uncertainty(n, halfwidth).sample(
        jax.random.PRNGKey(seed), paper_pendulum(n), samples
    )[1]
