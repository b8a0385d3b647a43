"""The n-body planar pendulum as a pytree of physical parameters (Fig. 1, Remark 3)."""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._bodies import Body, l_body

__all__ = ["Pendulum", "paper_pendulum", "PAPER_DENSITY", "PAPER_ACTUAL_DENSITIES"]

PAPER_DENSITY = 7850.0
"""Nominal density of the paper's L-bodies (kg/m³), Sect. 3.2."""

PAPER_ACTUAL_DENSITIES = (
    7863.02, 7783.51, 7827.35, 7953.44, 7701.41, 7736.47, 7901.23, 7947.76, 7741.01, 7872.53,
)  # fmt: skip
"""The ten densities (kg/m³) of the actual system of Sect. 4.2, body 1 first."""


def _concrete(x) -> np.ndarray | None:
    """The value of `x` as NumPy, or None while it is being traced (jit/vmap/grad)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


class Pendulum(eqx.Module):
    r"""An n-body planar pendulum with linear + cubic hinge damping.

    Every field is a float64 JAX array, so `jit`, `vmap` and `grad` reach every parameter;
    `n` is the length of the arrays.

    **Fields:**

    - `m`, `J`: masses (kg) and moments of inertia about the CMs (kg m²), shape `(n,)`;
    - `l`, `b`, `psi`: hinge distances (m), CM ratios and CM angles (rad) of Fig. 1;
    - `c_hat`, `d_hat`: hinge damping, torque at hinge $i$ =
      $\hat c_i \Delta\omega_i + \hat d_i \Delta\omega_i^3$ with
      $\Delta\omega_i = \dot\theta_i - \dot\theta_{i-1}$ (Eq. 24); non-negative;
    - `g`: gravitational acceleration (m/s², positive, default 9.81; docs/paper-notes.md, 'Gravity');
    - `outline`: optional polygons `(n, k, 2)` in each body's hinge frame, for drawing only.

    Construction validates the values (when they are concrete): a `ValueError` names the
    parameter for non-positive `m`, `J`, `l`, `b`, negative damping, non-finite values,
    mismatched lengths or `n = 0`.
    """

    m: Float[Array, " n"]
    J: Float[Array, " n"]
    l: Float[Array, " n"]
    b: Float[Array, " n"]
    psi: Float[Array, " n"]
    c_hat: Float[Array, " n"]
    d_hat: Float[Array, " n"]
    g: Float[Array, ""]
    outline: Float[Array, "n k 2"] | None

    def __init__(
        self,
        m: ArrayLike,
        J: ArrayLike,
        l: ArrayLike,
        b: ArrayLike,
        psi: ArrayLike,
        c_hat: ArrayLike = 0.0,
        d_hat: ArrayLike = 0.0,
        g: ArrayLike = 9.81,
        outline: ArrayLike | None = None,
    ):
        fields = {"m": m, "J": J, "l": l, "b": b, "psi": psi}
        arrs = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in fields.items()}
        for k, v in arrs.items():
            if v.ndim != 1:
                raise ValueError(f"{k}: expected a 1-d array of per-body values, got {v.shape}.")
        n = arrs["m"].shape[0]
        if n == 0:
            raise ValueError("m: the pendulum needs at least one body (n = 0).")
        for k, v in arrs.items():
            if v.shape != (n,):
                raise ValueError(f"{k}: expected shape ({n},) like m, got {v.shape}.")
        for k, v in (("c_hat", c_hat), ("d_hat", d_hat)):
            v = jnp.asarray(v, dtype=jnp.float64)
            if v.ndim == 0:
                v = jnp.full((n,), v)
            if v.shape != (n,):
                raise ValueError(f"{k}: expected a scalar or shape ({n},), got {v.shape}.")
            arrs[k] = v
        g = jnp.asarray(g, dtype=jnp.float64)
        if g.shape != ():
            raise ValueError(f"g: expected a scalar, got shape {g.shape}.")
        for k, v in {**arrs, "g": g}.items():
            c = _concrete(v)
            if c is None:
                continue
            if not np.all(np.isfinite(c)):
                raise ValueError(f"{k}: must be finite, got {c}.")
            if k in ("m", "J", "l", "b") and not np.all(c > 0):
                raise ValueError(f"{k}: must be positive for every body, got {c}.")
            if k == "g" and not c > 0:
                raise ValueError(
                    f"g: gravity must be positive (m/s², pointing down the pendulum), got {c}."
                )
            if k in ("c_hat", "d_hat") and not np.all(c >= 0):
                raise ValueError(f"{k}: hinge damping must be non-negative, got {c}.")
        self.m, self.J, self.l, self.b, self.psi = (arrs[k] for k in ("m", "J", "l", "b", "psi"))
        self.c_hat, self.d_hat, self.g = arrs["c_hat"], arrs["d_hat"], g
        if outline is not None:
            outline = jnp.asarray(outline, dtype=jnp.float64)
            if outline.ndim != 3 or outline.shape[0] != n or outline.shape[2] != 2:
                raise ValueError(f"outline: expected shape ({n}, k, 2), got {outline.shape}.")
        self.outline = outline

    @property
    def n(self) -> int:
        """Number of bodies."""
        return self.m.shape[-1]

    @classmethod
    def from_bodies(
        cls,
        bodies: Sequence[Body],
        c_hat: ArrayLike = 0.0,
        d_hat: ArrayLike = 0.0,
        g: ArrayLike = 9.81,
    ) -> Pendulum:
        """A pendulum of `bodies` (body 1, hanging from the pivot O, first)."""
        if len(bodies) == 0:
            raise ValueError("bodies: the pendulum needs at least one body (n = 0).")
        k = max(len(bd.outline) for bd in bodies)
        # Pad outlines to a common vertex count by repeating the last vertex (drawing only).
        outline = np.stack(
            [np.concatenate([bd.outline, np.repeat(bd.outline[-1:], k - len(bd.outline), 0)])
             for bd in bodies]
        )  # fmt: skip
        return cls(
            m=[bd.m for bd in bodies],
            J=[bd.J for bd in bodies],
            l=[bd.l for bd in bodies],
            b=[bd.b for bd in bodies],
            psi=[bd.psi for bd in bodies],
            c_hat=c_hat,
            d_hat=d_hat,
            g=g,
            outline=outline,
        )

    def with_densities(self, densities: ArrayLike, reference_density: float) -> Pendulum:
        """The same geometry with per-body densities: `m` and `J` scale with the density."""
        rho = jnp.asarray(densities, dtype=jnp.float64)
        if rho.shape not in ((), (self.n,)):
            raise ValueError(f"densities: expected a scalar or shape ({self.n},), got {rho.shape}.")
        c = _concrete(rho)
        if c is not None and not (np.all(np.isfinite(c)) and np.all(c > 0)):
            raise ValueError(f"densities: must be positive and finite, got {c}.")
        scale = rho / reference_density
        return eqx.tree_at(lambda p: (p.m, p.J), self, (self.m * scale, self.J * scale))


def paper_pendulum(
    n: int = 10,
    densities: ArrayLike | None = None,
    c_hat: float = 0.01,
    d_hat: float = 0.001,
    g: float = 9.81,
    upper_hinge: str = "a",
    mirror: bool = False,
) -> Pendulum:
    """The paper's pendulum of `n` identical L-bodies (Sect. 3.2, Fig. 2).

    Each body is `l_body()` (a = 0.4 m, b = 0.5 m, t = 0.1 m, thickness 0.01 m, density
    7850 kg/m³; $m = 6.28$ kg), with $\\hat c_i = 0.01$ N m s/rad and
    $\\hat d_i = 0.001$ N m s³/rad³. `densities` (scalar or `(n,)`) replaces 7850 per body,
    as for the actual system of Sect. 4.2 (`PAPER_ACTUAL_DENSITIES`); m and J scale with it,
    and it may be a traced array (for sweeps and gradients).
    """
    if not (isinstance(n, int | np.integer) and n >= 1):
        raise ValueError(f"n: must be a positive integer, got {n!r}.")
    body = l_body(upper_hinge=upper_hinge, mirror=mirror, density=PAPER_DENSITY)
    p = Pendulum.from_bodies([body] * int(n), c_hat=c_hat, d_hat=d_hat, g=g)
    if densities is not None:
        p = p.with_densities(densities, PAPER_DENSITY)
    return p


def over_states(fn: Callable) -> Callable:
    """`fn(p, *states)`, written for one state (each argument `(n,)`), extended to a batch:
    states of shape `(..., n)` (e.g. a trajectory `(T, n)`) are broadcast against each other
    and mapped by `jax.vmap` over their leading axes; the result gets the same leading axes.
    One state goes straight to `fn`. A state whose last axis is not the pendulum's `n` is a
    `ValueError` naming the argument (shapes are static: raised at trace time)."""
    names = fn.__code__.co_varnames[1 : fn.__code__.co_argcount]

    @functools.wraps(fn)
    def batched(p: Pendulum, *states):
        states = [jnp.asarray(s, dtype=jnp.float64) for s in states]
        for name, s in zip(names, states, strict=True):
            if s.ndim == 0 or s.shape[-1] != p.n:
                raise ValueError(
                    f"{name}: expected shape (n,) or (..., n) with n = {p.n} (one value per "
                    f"body, any leading batch axes), got {s.shape}."
                )
        lead = jnp.broadcast_shapes(*(s.shape[:-1] for s in states))
        if not lead:
            return fn(p, *states)
        flat = [jnp.broadcast_to(s, lead + s.shape[-1:]).reshape(-1, p.n) for s in states]
        out = jax.vmap(fn, in_axes=(None,) + (0,) * len(flat))(p, *flat)
        return out.reshape(lead + out.shape[1:])

    return batched


def _mbar(m: Array) -> Array:
    r"""$\bar m_i = \sum_{k>i} m_k$ (Eq. 6), $\bar m_n = 0$."""
    return jnp.cumsum(m[::-1])[::-1] - m
