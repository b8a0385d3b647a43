r"""Uncertainty of the actual pendulum's parameters (Sect. 4.2): per-body distributions, the
model that draws actual pendulums from them, and the corners of its parameter box.

The one sampler of actual systems: the sweeps, `propose_beta` and robust tuning all draw through
`UncertaintyModel.sample` (sample $i$ from `fold_in(key, i)`, so a sample does not depend on
how many are drawn) and `UncertaintyModel.corners`.

**Specs** (`pendax sweep --uncertainty`): `parse_uncertainty(["l=uniform:±5%", ...], p)` builds
a model from `FIELD=DIST` strings; `UncertaintyModel.to_json`/`from_json` write and read a
model exactly (so a sweep's summary can rerun it).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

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
    "UncertaintySpec",
    "paper_uncertainty",
    "parse_uncertainty",
    "sample_actual_pendulums",
]

_STATE = ("theta0", "thetadot0")
"""The fields of the actual system's start (Remark 5), in rad and rad/s per body."""
_FIELDS = ("density", "m", "J", "l", "b", "psi", "c_hat", "d_hat", *_STATE)
_POSITIVE = ("density", "m", "J", "l", "b")
_NONNEGATIVE = ("c_hat", "d_hat")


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
    `"m"`, `"J"`, `"l"`, `"b"`, `"psi"`, `"c_hat"`, `"d_hat"` (absolute values), or the actual
    system's start `"theta0"`, `"thetadot0"` (absolute, rad and rad/s; Remark 5: sweeps start
    each actual system there, off the nominal start). Parameters not named keep their nominal
    values. Every draw must be a valid `Pendulum`, so the bounds are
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
            if k in _POSITIVE and lo is not None and np.any(lo <= 0):
                hint = " (give the Normal a positive `low=`)" if isinstance(d, Normal) else ""
                raise ValueError(
                    f"dists[{k!r}]: {k} is positive, so the lower bound must be positive, got "
                    f"{lo}{hint}."
                )
            if k in _NONNEGATIVE and lo is not None and np.any(lo < 0):
                raise ValueError(f"dists[{k!r}]: the lower bound must be non-negative, got {lo}.")

    def sample(self, key: Array, p: Pendulum, num: int) -> tuple[dict, Pendulum]:
        """`num` actual pendulums around `p`: `(values, batched_pendulum)`, `values[name]`
        of shape `(num, n)` (a drawn start is in `values` alone). Sample `i` depends only on
        `(key, i)`, not on `num`."""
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

    @property
    def draws_start(self) -> bool:
        """Whether the model draws the actual system's start (`theta0`, `thetadot0`)."""
        return any(k in self.dists for k in _STATE)

    def start(self, values: dict, theta0: ArrayLike, thetadot0: ArrayLike = 0.0):
        """The actual start `(theta_a0, thetadot_a0)` of one sample's `values`: the drawn
        fields, the nominal `theta0`, `thetadot0` (default at rest) for the others."""
        pick = lambda k, x: jnp.broadcast_to(jnp.asarray(values.get(k, x), jnp.float64),
                                             jnp.shape(theta0))  # fmt: skip
        return pick("theta0", theta0), pick("thetadot0", thetadot0)

    def actual(self, p: Pendulum, values: dict) -> Pendulum:
        """The actual pendulum with the parameter values `values` (per-body, by name, as
        `sample` returns them for one sample)."""
        return _actual(self, p, {k: jnp.asarray(v, jnp.float64) for k, v in values.items()})

    def to_json(self) -> dict:
        """The model as JSON-ready data (per-body bounds as lists, an infinite bound as None):
        `from_json` rebuilds it exactly, so it draws the same samples."""
        out = lambda x: _json_array(np.asarray(x))
        dists = {}
        for k in sorted(self.dists):
            d = self.dists[k]
            if isinstance(d, Uniform):
                dists[k] = {"distribution": "uniform", "low": out(d.low), "high": out(d.high)}
            else:
                dists[k] = {"distribution": "normal", "mean": out(d.mean), "std": out(d.std),
                            "low": out(d.low), "high": out(d.high)}  # fmt: skip
        return {"reference_density": self.reference_density, "dists": dists}

    @classmethod
    def from_json(cls, data: dict) -> UncertaintyModel:
        """The model `to_json` wrote."""
        dists = {}
        for k, d in data["dists"].items():
            if d["distribution"] == "uniform":
                dists[k] = Uniform(_from_json(d["low"], -1), _from_json(d["high"], 1))
            else:
                dists[k] = Normal(_from_json(d["mean"], 0), _from_json(d["std"], 0),
                                  _from_json(d["low"], -1), _from_json(d["high"], 1))  # fmt: skip
        return cls(dists, reference_density=float(data["reference_density"]))

    def corners(self, p: Pendulum) -> tuple[dict, Pendulum]:
        """Four corners of the parameter box around `p`: every body at its lower bounds, every
        body at its upper bounds, and the two alternating patterns (low-high-low..., and its
        mirror), as `(values, batched_pendulum)` like `sample`. Needs finite bounds."""
        self._check_bodies(p)
        if self.draws_start:
            raise ValueError(
                "dists: corners span the pendulum's parameters; a drawn start (theta0, "
                "thetadot0) is for sweeps and simulate_uncertain(theta_a0=...), not here."
            )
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
        if nm != "density" and nm not in _STATE:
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


def _json_array(x: np.ndarray):
    """A float array as JSON: nested lists (a scalar as a float), +-inf as None."""
    return np.where(np.isinf(x), None, x.astype(object)).tolist()


def _from_json(x, inf_sign: int) -> np.ndarray:
    """The array `_json_array` wrote, None read as `inf_sign` * inf."""
    x = np.asarray(x, dtype=object)
    return np.where(x == None, inf_sign * np.inf, x).astype(np.float64)  # noqa: E711


_DISTS = "uniform:±W, uniform:±P%, uniform:LOW,HIGH or normal:MEAN,STD"


@dataclasses.dataclass(frozen=True)
class UncertaintySpec:
    """One `FIELD=DIST` string, parsed and checked (`UncertaintySpec.parse`, pure Python): `kind`
    `"about"` (uniform in nominal ± `a`, or ± `a` % if `percent`), `"uniform"` (on [`a`, `b`])
    or `"normal"` (mean `a`, std `b`; truncated at 0 for a positive or non-negative field).
    `distribution` resolves it against a nominal pendulum."""

    token: str
    field: str
    kind: str
    a: float
    b: float = math.nan
    percent: bool = False

    @classmethod
    def parse(cls, token: str) -> UncertaintySpec:
        """Parse `token`; a `ValueError` names the bad part, in one line."""
        field, eq, dist = token.partition("=")
        field, dist = field.strip(), dist.strip()
        if not eq or not field or not dist:
            raise ValueError(f"{token!r}: expected FIELD=DIST, e.g. l=uniform:±5%.")
        if field not in _FIELDS:
            raise ValueError(
                f"{token!r}: unknown field {field!r}; choose from {', '.join(_FIELDS)}."
            )
        name, colon, rest = dist.partition(":")
        if not colon:  # a bare ±W or ±P%
            name, rest = "uniform", dist
        name, rest = name.strip(), rest.strip()
        if name not in ("uniform", "normal"):
            raise ValueError(f"{token!r}: unknown distribution {name!r}; use {_DISTS}.")
        w = rest[1:] if rest.startswith("±") else rest[2:] if rest.startswith("+-") else None
        if w is not None:
            if name != "uniform":
                raise ValueError(f"{token!r}: normal takes MEAN,STD, not a width.")
            w = w.strip()
            percent = w.endswith("%")
            a = _number(token, w.removesuffix("%"), "the width")
            if not a > 0:
                raise ValueError(f"{token!r}: the width must be positive, got {w}.")
            if percent and not a < 100:
                raise ValueError(
                    f"{token!r}: a relative width must be below 100 % (the range would reach 0 "
                    f"or cross it), got {w}."
                )
            return cls(token, field, "about", a, percent=percent)
        parts = rest.split(",")
        what = ("LOW", "HIGH") if name == "uniform" else ("MEAN", "STD")
        if len(parts) != 2:
            raise ValueError(
                f"{token!r}: {name} takes {','.join(what)}"
                + (" (or ±W, ±P%)" if name == "uniform" else "")
                + f", got {rest!r}."
            )
        a, b = (_number(token, x, w) for x, w in zip(parts, what, strict=True))
        spec = cls(token, field, name, a, b)
        if name == "uniform" and not a < b:
            raise ValueError(f"{token!r}: needs LOW < HIGH, got {a:g} >= {b:g}.")
        if name == "normal" and not b > 0:
            raise ValueError(f"{token!r}: the std must be positive, got {parts[1].strip()}.")
        spec._check_physical(np.asarray(a), "LOW" if name == "uniform" else "the mean")
        return spec

    def _check_physical(self, low: np.ndarray, what: str) -> None:
        """Refuse a lower end (or a normal's mean) where `field` is not physical."""
        pos = self.field in _POSITIVE
        if (pos and np.any(low <= 0)) or (self.field in _NONNEGATIVE and np.any(low < 0)):
            bad = float(np.min(low))
            body = "" if low.ndim == 0 else f" (body {int(np.argmin(low)) + 1})"
            sign = "positive (> 0)" if pos else "non-negative"
            raise ValueError(
                f"{self.token!r}: {self.field} is {sign}, but {what} is {bad:g}{body}."
            )

    def distribution(
        self, p: Pendulum, reference_density: float = PAPER_DENSITY, start: dict | None = None
    ):
        """The `Uniform` or `Normal` of this spec for pendulum `p` (nominal values: `p`'s
        fields, `reference_density` for the density, `start["theta0"]`, `start["thetadot0"]`
        for the start)."""
        if self.kind == "uniform":
            return Uniform(self.a, self.b)
        if self.kind == "normal":
            low = (np.finfo(np.float64).tiny if self.field in _POSITIVE
                   else 0.0 if self.field in _NONNEGATIVE else -np.inf)  # fmt: skip
            return Normal(self.a, self.b, low)
        if self.field in _STATE:
            if start is None or start.get(self.field) is None:
                raise ValueError(
                    f"{self.token!r}: a width about the nominal {self.field} needs the nominal "
                    "start; give LOW,HIGH or MEAN,STD, or pass it."
                )
            nominal = np.broadcast_to(np.asarray(start[self.field], np.float64), (p.n,))
        elif self.field == "density":
            nominal = np.full(p.n, float(reference_density))
        else:
            nominal = np.asarray(getattr(p, self.field), np.float64)
        if self.percent and np.any(nominal == 0):
            raise ValueError(
                f"{self.token!r}: a relative width of a nominal {self.field} of 0 (body "
                f"{int(np.argmin(np.abs(nominal))) + 1}); give an absolute width or range."
            )
        w = np.abs(nominal) * self.a / 100 if self.percent else np.full(p.n, self.a)
        self._check_physical(nominal - w, "nominal - width")
        return Uniform(nominal - w, nominal + w)


def _number(token: str, text: str, what: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not math.isfinite(x):
        raise ValueError(f"{token!r}: {what} {text.strip()!r} is not a finite number.")
    return x


def check_distinct(specs: Sequence[UncertaintySpec]) -> None:
    """A `ValueError` naming the second spec of a field given twice (one spec a field)."""
    seen = {}
    for s in specs:
        if s.field in seen:
            raise ValueError(f"{s.token!r}: {s.field} is given twice (also {seen[s.field]!r}).")
        seen[s.field] = s.token


def parse_uncertainty(
    specs: Sequence[str | UncertaintySpec],
    p: Pendulum,
    reference_density: float = PAPER_DENSITY,
    theta0: ArrayLike | None = None,
    thetadot0: ArrayLike | None = 0.0,
) -> UncertaintyModel:
    """The model of `FIELD=DIST` strings (one a field) about the nominal pendulum `p`:

    - `uniform:±W` (or `+-W`, or bare `±W`): per body uniform in nominal ± W;
    - `uniform:±P%`: nominal ± P % (P < 100);
    - `uniform:LOW,HIGH`: uniform on [LOW, HIGH] for every body;
    - `normal:MEAN,STD`: N(MEAN, STD²) for every body, truncated at 0 for a positive field
      (density, m, J, l, b) and for the damping (c_hat, d_hat), so no draw is non-physical.

    The nominal density is `reference_density` (m and J scale with density / it); the nominal
    start, about which `theta0=±W` and `thetadot0=±W` draw the actual one, is `theta0`
    (needed for those) and `thetadot0` (default at rest). A bad spec
    raises a one-line `ValueError` naming it: unknown field or distribution, a non-number,
    a width <= 0, P >= 100, LOW >= HIGH, STD <= 0, a range or mean where the field is not
    physical (l <= 0, density <= 0, damping < 0, ...), a field given twice.
    """
    parsed = [s if isinstance(s, UncertaintySpec) else UncertaintySpec.parse(s) for s in specs]
    check_distinct(parsed)
    start = {"theta0": theta0, "thetadot0": thetadot0}
    dists = {s.field: s.distribution(p, reference_density, start) for s in parsed}
    return UncertaintyModel(dists, reference_density=float(reference_density))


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
