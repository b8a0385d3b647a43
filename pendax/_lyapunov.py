r"""Lyapunov functions and the Lyapunov constraint $\dot V = -\alpha V$ (Eqs. 30–32, 35).

Enforcing $\dot V = -\alpha V$ along the motion is the constraint $A\ddot\theta = b$ with
$A = \partial V/\partial\dot\theta$ and $b = -(\partial V/\partial\theta)\dot\theta - \alpha V$
(Eqs. 31–32). $A$ and $b$ come from JAX autodiff for every $V$.
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._pendulum import _concrete

__all__ = ["AbstractLyapunov", "QuadraticLyapunov", "CustomLyapunov", "lyapunov_constraint"]


class AbstractLyapunov(eqx.Module):
    """A Lyapunov function $V(\\theta, \\dot\\theta) \\ge 0$ with a decay rate $\\alpha > 0$
    and, where it has one, the target configuration `theta_f` (None if it has none)."""

    alpha: eqx.AbstractVar[Float[Array, ""]]
    theta_f: eqx.AbstractVar[Float[Array, " n"] | None]

    @abc.abstractmethod
    def __call__(self, theta: Float[Array, " n"], thetadot: Float[Array, " n"]) -> Float[Array, ""]:
        """$V(\\theta, \\dot\\theta)$."""

    @abc.abstractmethod
    def constraint_split(
        self, theta: Float[Array, " n"], thetadot: Float[Array, " n"]
    ) -> tuple[Float[Array, " n"], Float[Array, ""]] | None:
        """$(g, h)$ with $b = A\\cdot g + h$ exactly (Eq. 32), or None where V has no such
        split (then the controller forms $b - AM^{-1}Q$ directly)."""

    def arrival_rate(self) -> Float[Array, ""]:
        """The rate (1/s) at which the scale-free distance from $A = 0$ falls as Eq. (36)
        brings the loop onto it; sets the sliding guard's default pull. 1 for a user V."""
        return jnp.ones((), jnp.float64)

    def check_consistency(self) -> None:
        """Raise `ValueError` where $\\alpha$ is known to be inconsistent with V on $A = 0$
        (checked by `simulate` before any compute); nothing for a user V (docs/paper-notes.md,
        'Choosing alpha for a user V')."""

    def sliding_motion(
        self, theta: Float[Array, " n"], thetadot: Float[Array, " n"], rate: Float[ArrayLike, ""]
    ) -> tuple[Float[Array, " n"], Float[Array, ""], Float[Array, ""]]:
        r"""The motion that holds the loop on the singular manifold $A = 0$, and the distance
        from it.

        Returns $(\ddot\theta_s, \rho^2, \zeta)$: $\ddot\theta_s = -H^{-1}(J\dot\theta + \kappa A)$
        with $H = \partial A/\partial\dot\theta$, $J = \partial A/\partial\theta$ and
        $\kappa$ = `rate`, so that $\dot A = -\kappa A$ (A = 0 is invariant and attracting);
        and $\rho^2 = A H^{-1} A^T/(2V)$, the scale-free squared distance from $A = 0$
        ($|A|^2/(2a_2V) \in [0, 1]$ for Eq. 35); and the side $\zeta \in [-1, 1]$ of the
        manifold: +1 where Eq. (36) itself drives the loop onto $A = 0$, -1 where it drives it
        away (the sliding guard holds the loop on $A = 0$ in a wider band there; 1 when
        unknown). This generic version differentiates V twice
        ($O(n^2)$ memory); `QuadraticLyapunov` has the closed form. On $A = 0$ the motion
        keeps $\dot V = -\alpha V$ only where V is consistent there ($b = 0$ wherever
        $A = 0$; docs/paper-notes.md, 'Choosing alpha for a user V').
        """

        def grad_v(th, thd):
            return jax.grad(self, argnums=1)(th, thd)

        A, j_thd = jax.jvp(lambda th: grad_v(th, thetadot), (theta,), (thetadot,))
        H = jax.jacfwd(grad_v, argnums=1)(theta, thetadot)
        sol = jnp.linalg.solve(0.5 * (H + H.T), jnp.stack([j_thd + rate * A, A], axis=1))
        v = self(theta, thetadot)
        return -sol[:, 0], _safe_ratio(A @ sol[:, 1], 2.0 * v), jnp.ones(())


def _safe_ratio(num: Array, den: Array) -> Array:
    """`num / den`, and 0 where `den <= 0`, with finite gradients (the double-`where` trick)."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


_FLOOR = 1e5 * float(np.finfo(np.float64).eps)  # QuadraticLyapunov.sliding_motion


def scalar_value(v) -> Array:
    """`v` as a float64 scalar, or a `ValueError`: a V must return one number per state."""
    v = jnp.asarray(v, dtype=jnp.float64)
    if v.size != 1:
        raise ValueError(
            f"controller.V: must return a scalar, got an array of shape {v.shape} (a "
            "Lyapunov function is one number per state: sum the terms of a vector)."
        )
    return v.reshape(())


def _check_alpha(alpha) -> Array:
    alpha = jnp.asarray(alpha, dtype=jnp.float64)
    if alpha.shape != ():
        raise ValueError(f"alpha: expected a scalar, got shape {alpha.shape}.")
    c = _concrete(alpha)
    if c is not None and not (np.isfinite(c) and c > 0):
        raise ValueError(f"alpha: must be positive and finite, got {c}.")
    return alpha


class QuadraticLyapunov(AbstractLyapunov):
    r"""The quadratic Lyapunov function of Eq. (35), with the cross term corrected
    (docs/paper-notes.md, 'The Lyapunov function'):

    $$V = \tfrac12 a_1 e^Te + \tfrac12 a_2\dot\theta^T\dot\theta + a_{12}\dot\theta^Te,
    \qquad e = \theta - \theta^{final}.$$

    Positive definite iff $a_1 > 0$ and $a_1a_2 > a_{12}^2$ (then also $a_2 > 0$). The decay
    rate defaults to $\alpha = 2a_{12}/a_2$, the value that keeps the constraint consistent
    where $A = 0$ (Sect. 3.2); `simulate` refuses a larger $\alpha$ (`check_consistency`: the
    constraint cannot hold on $A = 0$), a smaller one keeps the loop off $A = 0$. Exactly $a_2V = \tfrac12|A|^2 + \tfrac12 c|e|^2$ with
    $c = a_1a_2 - a_{12}^2$: $V$ can only fall to $c|e|^2/(2a_2)$ with $A \ne 0$
    (docs/paper-notes.md, "The singular manifold").
    """

    a1: Float[Array, ""]
    a2: Float[Array, ""]
    a12: Float[Array, ""]
    theta_f: Float[Array, " n"]
    alpha: Float[Array, ""]

    def __init__(
        self,
        theta_f: ArrayLike,
        a1: ArrayLike = 1.0,
        a2: ArrayLike = 1.0,
        a12: ArrayLike = 0.5,
        alpha: ArrayLike | None = None,
        n: int | None = None,
    ):
        theta_f = jnp.asarray(theta_f, dtype=jnp.float64)
        if n is not None:
            if theta_f.ndim == 0:
                theta_f = jnp.full((n,), theta_f)
            if theta_f.shape != (n,):
                raise ValueError(f"theta_f: expected shape ({n},), got {theta_f.shape}.")
        if theta_f.ndim != 1 or theta_f.shape[0] == 0:
            raise ValueError(
                f"theta_f: expected a 1-d array with one angle per body, got {theta_f.shape}."
            )
        a1, a2, a12 = (jnp.asarray(x, dtype=jnp.float64) for x in (a1, a2, a12))
        for name, x in (("a1", a1), ("a2", a2), ("a12", a12)):
            if x.shape != ():
                raise ValueError(f"{name}: expected a scalar, got shape {x.shape}.")
        c1, c2, c12, cf = (_concrete(x) for x in (a1, a2, a12, theta_f))
        if cf is not None and not np.all(np.isfinite(cf)):
            raise ValueError(f"theta_f: must be finite, got {cf}.")
        if c1 is not None and not (np.isfinite(c1) and c1 > 0):
            raise ValueError(f"a1: V is positive definite only for a1 > 0, got a1 = {c1}.")
        if None not in (c1, c2, c12) and not (
            np.isfinite(c2) and np.isfinite(c12) and c1 * c2 > c12**2
        ):
            raise ValueError(
                f"a1*a2 > a12**2 is required for V to be positive definite, got a1*a2 = {c1 * c2}, "
                f"a12**2 = {c12**2}."
            )
        if c2 is not None and not c2 > 0:
            raise ValueError(f"a2: must be positive, got {c2}.")
        if alpha is None and c12 is not None and not c12 > 0:
            raise ValueError(
                f"a12: must be positive, got a12 = {c12}: the default decay rate is "
                "alpha = 2*a12/a2, and any alpha must satisfy 0 < alpha <= 2*a12/a2 (the "
                "consistency condition of Sect. 3.2)."
            )
        self.a1, self.a2, self.a12, self.theta_f = a1, a2, a12, theta_f
        self.alpha = _check_alpha(2.0 * a12 / a2 if alpha is None else alpha)

    def __call__(self, theta, thetadot):
        e = theta - self.theta_f
        return 0.5 * self.a1 * e @ e + 0.5 * self.a2 * thetadot @ thetadot + self.a12 * thetadot @ e

    def constraint_split(self, theta, thetadot) -> tuple[Float[Array, " n"], Float[Array, ""]]:
        r"""$(g, h)$ with $b = A\cdot g + h$ exactly (Eq. 32):
        $g = -[(a_1a_2 - 2a_{12}^2)e + 2a_{12}A]/a_2^2$ and $h = (2a_{12}/a_2 - \alpha)V$, which
        is 0 for the default $\alpha$ — the consistency of Sect. 3.2: $b = 0$ wherever $A = 0$.

        The controller forms $b - AM^{-1}Q = A\cdot(g - M^{-1}Q) + h$ from it, free of the
        cancellation in $b$ that leaves round-off noise of relative size $\epsilon/|A|$ near
        the singular manifold $A = 0$.
        """
        e = theta - self.theta_f
        A = self.a2 * thetadot + self.a12 * e
        g = -((self.a1 * self.a2 - 2 * self.a12**2) * e + 2 * self.a12 * A) / self.a2**2
        h = (2 * self.a12 / self.a2 - self.alpha) * self(theta, thetadot)
        return g, h

    def sliding_motion(self, theta, thetadot, rate):
        r"""Closed form for Eq. (35): $\ddot\theta_s = -(a_{12}\dot\theta + \kappa A)/a_2$
        (so $\dot A = -\kappa A$), $\rho^2 = |A|^2/(2a_2V) \in [0, 1]$ and
        $\zeta = A\cdot e/(|A||e|)$: under Eq. (36)
        $\frac{d}{dt}|A|^2 = -\frac2{a_2}(a_{12}|A|^2 + c\,e\cdot A)$, so near $A = 0$ the
        loop is driven onto it where $\zeta > 0$ and away where $\zeta < 0$. On $A = 0$ with
        $\alpha = 2a_{12}/a_2$ the motion gives $\dot V = -\alpha V$ exactly."""
        e = theta - self.theta_f
        A = self.a2 * thetadot + self.a12 * e
        thetadd = -(self.a12 * thetadot + rate * A) / self.a2
        side = (A @ e) / jnp.sqrt((A @ A) * (e @ e) + 1e-300)
        # round-off floor of A (e = theta - theta_f loses digits near the target): below it
        # the state resolves no A, and rho would grow as V -> 0 while nothing moves
        scale = self.a12 * (jnp.max(jnp.abs(theta)) + jnp.max(jnp.abs(self.theta_f)))
        noise2 = theta.size * (_FLOOR * (scale + self.a2 * jnp.max(jnp.abs(thetadot)))) ** 2
        rho2 = _safe_ratio(A @ A, 2.0 * self.a2 * self(theta, thetadot) + noise2)
        return thetadd, rho2, side

    def arrival_rate(self) -> Float[Array, ""]:
        r"""$\sqrt c/a_2$: near $A = 0$, $\dot\rho \approx -(\sqrt c/a_2)\,\zeta$ under Eq. (36)."""
        return jnp.sqrt(self.c) / self.a2

    def check_consistency(self) -> None:
        r"""`ValueError` if $\alpha > 2a_{12}/a_2$ (concrete values only): then $b < 0$ on
        $A = 0$, V would have to fall below its floor $c|e|^2/(2a_2)$, and the constraint
        cannot hold once the loop reaches the manifold (Sect. 3.2)."""
        ca, c2, c12 = (_concrete(x) for x in (self.alpha, self.a2, self.a12))
        if None not in (ca, c2, c12) and ca > 2 * c12 / c2 * (1 + 1e-12):
            raise ValueError(
                f"alpha: {float(ca)} breaks the consistency condition alpha <= 2*a12/a2 = "
                f"{2 * float(c12) / float(c2)} (Sect. 3.2): V would have to fall below its floor "
                "c|e|^2/(2 a2), so the constraint cannot hold once the loop reaches A = 0; leave "
                "alpha out for 2*a12/a2."
            )

    @property
    def c(self) -> Float[Array, ""]:
        """$c = a_1a_2 - a_{12}^2 > 0$."""
        return self.a1 * self.a2 - self.a12**2


class CustomLyapunov(AbstractLyapunov):
    """A user-supplied Lyapunov function `fn(theta, thetadot) -> scalar` with decay rate `alpha`.

    `fn` must be a JAX-traceable function, positive definite about the target and zero there;
    its gradients (for $A$ and $b$) come from autodiff. `params` (any pytree, default None) is
    passed as a third argument when given, so it can be differentiated or vmapped. `theta_f`
    (optional) names the target, for the reports that measure the distance to it.
    """

    fn: Callable
    alpha: Float[Array, ""]
    params: object = None
    theta_f: Float[Array, " n"] | None = None

    def __init__(
        self,
        fn: Callable,
        alpha: ArrayLike,
        params: object = None,
        theta_f: ArrayLike | None = None,
    ):
        if not callable(fn):
            raise ValueError("fn: must be callable as fn(theta, thetadot[, params]).")
        self.fn = fn
        self.alpha = _check_alpha(alpha)
        self.params = params
        self.theta_f = None if theta_f is None else jnp.asarray(theta_f, dtype=jnp.float64)

    def constraint_split(self, theta, thetadot) -> None:
        """None: a user V has no known split of b."""
        return None

    def __call__(self, theta, thetadot):
        v = (
            self.fn(theta, thetadot)
            if self.params is None
            else self.fn(theta, thetadot, self.params)
        )
        return scalar_value(v)


def lyapunov_constraint(
    V: AbstractLyapunov, theta: Float[ArrayLike, " n"], thetadot: Float[ArrayLike, " n"]
) -> tuple[Float[Array, " n"], Float[Array, ""]]:
    r"""The constraint row $A = \partial V/\partial\dot\theta$ and $b = -(\partial V/\partial\theta)\dot\theta - \alpha V$ (Eq. 32)."""
    theta = jnp.asarray(theta, dtype=jnp.float64)
    thetadot = jnp.asarray(thetadot, dtype=jnp.float64)
    v, (dv_dth, dv_dthd) = jax.value_and_grad(V, argnums=(0, 1))(theta, thetadot)
    return dv_dthd, -dv_dth @ thetadot - V.alpha * v
