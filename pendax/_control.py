r"""Controllers: the fundamental-equation Lyapunov controller (Eqs. 33–36) and the
sliding-mode add-on for the uncertain system (Eqs. 38–44).

**The singular manifold.** $Q^C = A^T(b - AM^{-1}Q)/(AM^{-1}A^T)$ is $0/0$ where $A = 0$. Along
any motion that keeps $\dot V = -\alpha V$ (Eq. 35, $\alpha = 2a_{12}/a_2$),
$\frac{d}{dt}|A|^2 = -\frac{2}{a_2}(a_{12}|A|^2 + c\,e\cdot A)$ is fixed by the state, so the
loop reaches $A = 0$ in finite time (t* ≈ 0.65 s in case i) whatever the torque; there the
constraint reads $0 = 0$ and the continuation is not unique (docs/paper-notes.md, 'The
singular manifold', 'Through A = 0').

**The sliding guard** (`guard="slide"`, the default). pendax continues on the manifold: the
motion $\ddot\theta_s = -(a_{12}\dot\theta + \kappa A)/a_2$ gives $\dot A = -\kappa A$, so
$A = 0$ is invariant and attracting, and on it $V = c|e|^2/(2a_2)$ and
$\dot e = -(a_{12}/a_2)e$ give $\dot V = -\alpha V$ exactly (the Filippov sliding motion of
the layer). The controller hands over from Eq. (36) to it by a $C^2$ weight $\sigma$ of the
scale-free distance $\rho = |A|/\sqrt{2a_2V}$ (`slide_weight`): $\ddot\theta =
(1-\sigma)\ddot\theta_{36} + \sigma\ddot\theta_s$, $Q^C = M\ddot\theta - Q$, with $\sigma = 1$
for $\rho \le w$ and 0 for $\rho \ge 2w$ (`slide_width` $w$ = 2e-4; 50× wider on the side where
Eq. 36 drives the loop away from $A = 0$, reached only by a step overshooting it), and
$\kappa = \sqrt c/(2a_2w)$ (`slide_rate`, matched to the rate at which Eq. 36 arrives). Off
the band the force is Eq. (36) (the Tikhonov guard's, to round-off). Inside it the
constraint is off by $A\cdot(\ddot\theta_s - g) = O(|A|)$, which costs V about
$2w^2 + 2\sqrt c\,w/(a_2\kappa) = 6w^2$ relative. A user V gets
the same through `AbstractLyapunov.sliding_motion` (autodiff, $O(n^2)$).

**The Tikhonov guard** (`guard="tikhonov"`, and inside Eq. 36 of the sliding guard):
regularise the $m \times m$ Gram matrix $K = G G^T$ (a scalar $d = AM^{-1}A^T$ for one
constraint),

$$\lambda = (K^2 + \mu^2 I)^{-1} K (b - AM^{-1}Q), \qquad \mu = \delta\,V,$$

which equals $K^+(b - AM^{-1}Q)$ unless $K \lesssim \delta V$; `delta = 1e-15` by default.
Values and gradients are finite everywhere, $A = 0$ and $V = 0$ included. Alone, it lets the
loop slide inside the layer $K \lesssim \mu$, where the constraint is weakened
($A\ddot\theta - b = -\sigma r$, $\sigma = \mu^2/(K^2 + \mu^2)$), and leave it again
erratically: V off by ~1e-5 whatever the tolerance, no progress below rtol ~1e-6, gradients
wrong by orders of magnitude, numbers that depend on round-off (`benchmarks/bench_singular.py`).

**The exact guard** (`guard="exact"`, for the quadratic V of Eq. 35). For Eq. (35)
$b = A\cdot g + h$ exactly (`QuadraticLyapunov.constraint_split`, $h = 0$ for
$\alpha = 2a_{12}/a_2$), so the smooth force $M(g - M^{-1}Q)$, which gives $\ddot\theta = g$,
satisfies the constraint for every $A$. It hands over to it inside the Tikhonov layer,
$Q^C = A^T\lambda + \sigma\,M(g - M^{-1}Q)$, so $A\ddot\theta = b$ holds to round-off; but
$\ddot\theta = g$ drives $A$ through zero ($\dot A = -(ce + a_{12}A)/a_2$), the two parts
balance stiffly, its step count is erratic (640 to 3,642 steps in benchmark `singular`'s cases
i-iii) and its gradients blow up. Kept for comparison; a user V (no split) and several
constraint rows use Tikhonov instead.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import _chain
from ._dynamics import generalized_forces, mass_matrix, spd_solve, use_chain
from ._lyapunov import AbstractLyapunov, _safe_ratio, lyapunov_constraint
from ._pendulum import Pendulum, _concrete

__all__ = [
    "fundamental_control",
    "LyapunovController",
    "SlidingModeController",
    "ControlDiagnostics",
]


GUARDS = ("slide", "tikhonov", "exact")  # the treatments of the A = 0 layer (module docstring)


def _check_guard(guard: str) -> None:
    if guard not in GUARDS:
        raise ValueError(f"guard: must be one of {GUARDS}, got {guard!r}.")


SLIDE_WIDE = 50.0  # the sliding band's width on the far side of A = 0, in units of `slide_width`


def _smoothstep(x: Array) -> Array:
    """0 for x <= 0, 1 for x >= 1, the C^2 quintic between."""
    x = jnp.clip(x, 0.0, 1.0)
    return x**3 * (10.0 + x * (6.0 * x - 15.0))


def slide_weight(
    rho2: Float[ArrayLike, ""], width: Float[ArrayLike, ""], side: Float[ArrayLike, ""] = 1.0
) -> Float[Array, ""]:
    r"""The hand-over weight $\sigma \in [0, 1]$ of the sliding guard (module docstring): 1 for
    $\rho \le w$, 0 for $\rho \ge 2w$, a $C^2$ quintic step in $\rho^2$ between, with
    $w$ = `width` where Eq. (36) drives the loop onto $A = 0$ (`side` $\zeta \ge 0$) and
    `SLIDE_WIDE` times wider where it drives it away ($\zeta \le -1/2$), so that $A = 0$
    attracts from both sides. In $\rho^2$, so its derivative is finite at $A = 0$."""
    far = _smoothstep(-2.0 * jnp.asarray(side))
    w2 = width**2 * (1.0 + (SLIDE_WIDE**2 - 1.0) * far)
    return _smoothstep((4.0 - rho2 / w2) / 3.0)


def fundamental_control(
    M: Float[Array, "n n"],
    Q: Float[Array, " n"],
    A: Float[Array, "m n"],
    b: Float[Array, " m"],
    N: Float[Array, "n n"] | None = None,
    mu: Float[ArrayLike, ""] = 0.0,
    split: tuple[Float[Array, " n"], Float[Array, ""]] | None = None,
    guard: str = "tikhonov",
) -> tuple[Float[Array, " n"], Float[Array, " m"]]:
    r"""The control force of the fundamental equation, Eq. (34), for constraints $A\ddot\theta = b$.

    $Q^C = N^{-1/2}G^+(b - AM^{-1}Q)$ with $G = AM^{-1}N^{-1/2}$ minimises $Q^{C\,T}NQ^C$ among
    all forces that satisfy the constraints (Eq. 33). With $W = M^{-1}A^T$ and $Y = N^{-1}W$ this
    is $Q^C = Y K^+ r$, $K = W^TY = GG^T$, $r = b - AM^{-1}Q$: Cholesky solves only, no inverses.
    `N=None` means $N = M^{-1}$, where $Y = A^T$ and Eq. (36) results. `mu` is the Tikhonov guard
    on $K^+$ (module docstring). `A` may have several rows. For one constraint, `split = (g, h)`
    with $b = A\cdot g + h$ (e.g. `QuadraticLyapunov.constraint_split`) forms
    $r = A\cdot(g - z) + h$ without cancellation, and with `guard="exact"` adds
    $\sigma M(g - z)$, $\sigma = \mu^2/(k^2 + \mu^2)$, which keeps $A\ddot\theta = b$ exact
    inside the guarded layer (module docstring).

    **Returns:** `(Q_c, lam)`, the force and the multipliers $\lambda = K^+ r$ (so
    $Q^C = Y\lambda$).
    """
    _check_guard(guard)
    A = jnp.atleast_2d(A)
    b = jnp.atleast_1d(b)
    rhs = jnp.concatenate([Q[:, None], A.T], axis=1)
    sol = spd_solve(M, rhs)
    z, W = sol[:, 0], sol[:, 1:]
    Y = A.T if N is None else spd_solve(N, W)
    Q_c, lam, _ = _eq34(z, W, Y, A, b, mu, split, guard, lambda v: M @ v)
    return Q_c, lam


def _eq34_guard(guard: str) -> str:
    """The guard Eq. (34) itself runs with: the sliding guard hands over from Tikhonov's."""
    return "tikhonov" if guard == "slide" else guard


def _eq34(z, W, Y, A, b, mu, split, guard, product):
    r"""Eq. (34) from the solves $z = M^{-1}Q$, $W = M^{-1}A^T$, $Y = N^{-1}W$; `product(v)`
    is $Mv$ (exact guard only). Returns `(Q_c, lam, sigma)`, `sigma` None unless the exact
    guard is on."""
    K = W.T @ Y
    r = b - A @ z if split is None else A @ (split[0] - z) + split[1]
    mu2 = jnp.asarray(mu, dtype=jnp.float64) ** 2
    if A.shape[0] == 1:
        k = K[0, 0]
        lam = _safe_ratio(k * r[0], k * k + mu2)[None]
        if split is not None and guard == "exact":
            sigma = _safe_ratio(mu2, k * k + mu2)
            return Y @ lam + sigma * product(split[0] - z), lam, sigma
    else:
        K = 0.5 * (K + K.T)
        lam = _tikhonov(K, r, mu2)
    return Y @ lam, lam, None


def _tikhonov(K: Array, r: Array, mu2: Array) -> Array:
    """$(K^2 + \\mu^2)^{-1}Kr$ by an eigendecomposition of the symmetric PSD $K$ (zero modes → 0)."""
    w, U = jnp.linalg.eigh(K)
    w = jnp.maximum(w, 0.0)
    # relative floor: modes below round-off of the largest are treated as exact zeros
    w = jnp.where(w > 1e-14 * jnp.max(w), w, 0.0)
    return U @ (_safe_ratio(w * (U.T @ r), w * w + mu2))


class ControlDiagnostics(eqx.Module):
    """What the Lyapunov controller sees at one state: `V`, `A`, `b`, `norm_A`, the
    multiplier `lam` ($\\lambda$, Eq. 36's scalar factor), `Q_c`, the controlled accelerations
    `thetadd`, the constraint residual `residual` $= A\\ddot\\theta - b$ and the sliding
    guard's weight `slide` ($\\sigma$: 0 off the manifold, 1 on it; 0 for the other guards)."""

    V: Float[Array, ""]
    A: Float[Array, " n"]
    b: Float[Array, ""]
    norm_A: Float[Array, ""]
    lam: Float[Array, ""]
    Q_c: Float[Array, " n"]
    thetadd: Float[Array, " n"]
    residual: Float[Array, ""]
    slide: Float[Array, ""]


DEFAULT_DELTA = 1e-15
"""The A = 0 guard `LyapunovController.delta` takes unless told otherwise."""


def exportable(controller) -> bool:
    """Whether programs of `controller` (a `LyapunovController`, or None) may go through the
    program cache (`pendax._cache.cached_program`): a weight N's SPD check (`eqx.error_if`)
    would become a NaN there instead of an error."""
    return getattr(controller, "N", None) is None


class LyapunovController(eqx.Module):
    r"""The nominal controller of Sect. 3: enforce $\dot V = -\alpha V$ at minimum cost $Q^{C\,T}NQ^C$.

    **Fields:**

    - `V`: an `AbstractLyapunov` (e.g. `QuadraticLyapunov`, Eq. 35);
    - `N`: the weight of Eq. (33): `None` for $N = M^{-1}$ (Eq. 36, the paper's choice and
      the fast default), a constant SPD `(n, n)` array, or a callable `N(theta) -> (n, n)`;
    - `delta`: the relative Tikhonov guard of the singular manifold $A = 0$ (module docstring),
      $\mu = \delta V$; `delta = 0` disables it;
    - `guard`: `"slide"` (default: hand over to the motion that stays on $A = 0$ once the
      loop reaches it), `"tikhonov"` (Eq. 36 regularised, alone) or `"exact"` (module
      docstring);
    - `slide_width`, `slide_rate`: the sliding guard's band $w$ in $\rho = |A|/\sqrt{2a_2V}$
      (default 2e-4) and the rate $\kappa$ (1/s) at which it pulls $A$ to 0; default None:
      matched, $\kappa = r/(2w)$ with $r$ = `V.arrival_rate()` ($\sqrt c/a_2$ for Eq. 35), so
      that at the band's edge the manifold pulls $A$ in as fast as Eq. (36) brings it (a
      faster pull overshoots: $\kappa$ = 1e4 gave a 1,579 N m spike for ~1e-4 s in case i);
    - `method`: `"auto"` (default), `"dense"` or `"chain"`: with `N = None`, the O(n) route
      (`pendax._chain`) from `pendax._dynamics.CHAIN_MIN_N` bodies on (`"auto"`), never
      (`"dense"`, Eqs. 4-8 and Cholesky) or always (`"chain"`); a given N is always dense.
    """

    V: AbstractLyapunov
    N: Float[Array, "n n"] | Callable | None = None
    delta: Float[Array, ""] = eqx.field(
        default=DEFAULT_DELTA, converter=lambda x: jnp.asarray(x, jnp.float64)
    )
    guard: str = eqx.field(default="slide", static=True)
    method: str = eqx.field(default="auto", static=True)
    slide_width: Float[Array, ""] = eqx.field(
        default=2e-4, converter=lambda x: jnp.asarray(x, jnp.float64)
    )
    slide_rate: Float[Array, ""] | None = eqx.field(
        default=None, converter=lambda x: None if x is None else jnp.asarray(x, jnp.float64)
    )

    def __check_init__(self):
        if not isinstance(self.V, AbstractLyapunov):
            raise ValueError("V: must be an AbstractLyapunov (e.g. QuadraticLyapunov).")
        _check_guard(self.guard)
        use_chain(1, self.method)  # validates the method
        c = _concrete(self.delta)
        if c is not None and not (c.shape == () and np.isfinite(c) and c >= 0):
            raise ValueError(f"delta: must be a non-negative scalar, got {c}.")
        for name in ("slide_width", "slide_rate"):
            if getattr(self, name) is None:
                continue
            c = _concrete(getattr(self, name))
            if c is not None and not (c.shape == () and np.isfinite(c) and c > 0):
                raise ValueError(f"{name}: must be a positive finite scalar, got {c}.")
        c = _concrete(self.slide_width)
        if c is not None and c >= 0.5:
            raise ValueError(f"slide_width: must be below 0.5 (rho lies in [0, 1]), got {c}.")
        if self.N is not None and not callable(self.N):
            n = np.asarray(self.N) if _concrete(self.N) is not None else None
            if n is not None:
                if n.ndim != 2 or n.shape[0] != n.shape[1]:
                    raise ValueError(f"N: expected a square matrix, got shape {n.shape}.")
                scale = np.max(np.abs(n)) if n.size else 0.0
                if not (np.all(np.isfinite(n)) and np.max(np.abs(n - n.T)) <= 1e-12 * scale):
                    raise ValueError(
                        "N: must be symmetric positive definite (it is not symmetric)."
                    )
                if np.linalg.eigvalsh(0.5 * (n + n.T)).min() <= 0:
                    raise ValueError(
                        "N: must be symmetric positive definite (an eigenvalue is <= 0)."
                    )

    def _weight(self, theta):
        if self.N is None:
            return None
        N = self.N(theta) if callable(self.N) else jnp.asarray(self.N, dtype=jnp.float64)
        return 0.5 * (N + N.T)

    def diagnostics(
        self, p: Pendulum, theta: Float[ArrayLike, " n"], thetadot: Float[ArrayLike, " n"]
    ) -> ControlDiagnostics:
        """The controller's quantities at one state (see `ControlDiagnostics`)."""
        theta = jnp.asarray(theta, dtype=jnp.float64)
        thetadot = jnp.asarray(thetadot, dtype=jnp.float64)
        return _traced_once(self, p, theta, thetadot)

    def _diagnostics(self, p, theta, thetadot) -> ControlDiagnostics:
        if self.N is None and use_chain(theta.shape[-1], self.method):
            return self._diagnostics_chain(p, theta, thetadot)
        M = mass_matrix(p, theta)
        Q = generalized_forces(p, theta, thetadot)
        v = self.V(theta, thetadot)
        A, b = lyapunov_constraint(self.V, theta, thetadot)
        N = self._weight(theta)
        split = self.V.constraint_split(theta, thetadot)
        Q_c, lam = fundamental_control(
            M, Q, A, b, N, self.delta * v, split, _eq34_guard(self.guard)
        )
        if N is not None:
            Q_c = eqx.error_if(
                Q_c, ~jnp.all(jnp.isfinite(Q_c)), "N(theta) is not SPD (Q_c is not finite)."
            )
        thetadd = spd_solve(M, Q + Q_c)
        return self._finish(theta, thetadot, v, A, b, lam, Q, Q_c, thetadd, lambda w: M @ w)

    def _finish(self, theta, thetadot, v, A, b, lam, Q, Q_c, thetadd, product):
        """The sliding guard's hand-over (module docstring), then the diagnostics."""
        sigma = jnp.zeros(())
        if self.guard == "slide":
            rate = self.slide_rate
            if rate is None:  # matched: A = 0 pulls A in as fast as Eq. (36) brings it at 2w
                rate = self.V.arrival_rate() / (2.0 * self.slide_width)
            thetadd_s, rho2, side = self.V.sliding_motion(theta, thetadot, rate)
            sigma = slide_weight(rho2, self.slide_width, side)
            thetadd = thetadd + sigma * (thetadd_s - thetadd)
            Q_c = Q_c + sigma * (product(thetadd_s) - Q - Q_c)
        norm_A = jnp.sqrt(jnp.sum(A**2) + 1e-300)
        return ControlDiagnostics(v, A, b, norm_A, lam[0], Q_c, thetadd, A @ thetadd - b, sigma)

    def _diagnostics_chain(self, p, theta, thetadot):
        r"""Eq. (36) in O(n): one chain solve $M^{-1}[Q, A^T]$ and, by linearity,
        $\ddot\theta = M^{-1}(Q + Q^C) = z + W\lambda\ (+\,\sigma(g - z))$ with no second
        solve; the exact guard's $M(g - z)$ is `_chain` `mass_matrix_product`."""
        gen = _chain._generators(p, theta)
        Q = _chain._forces(p, thetadot, gen)
        v = self.V(theta, thetadot)
        A, b = lyapunov_constraint(self.V, theta, thetadot)
        split = self.V.constraint_split(theta, thetadot)
        A2, b1 = jnp.atleast_2d(A), jnp.atleast_1d(b)
        sol = _chain._solve_with(gen, jnp.concatenate([Q[:, None], A2.T], axis=1))
        z, W = sol[:, 0], sol[:, 1:]

        def product(w):
            return _chain._product(gen, w[:, None])[:, 0]

        Q_c, lam, sigma = _eq34(
            z, W, A2.T, A2, b1, self.delta * v, split, _eq34_guard(self.guard), product
        )
        thetadd = z + W @ lam
        if sigma is not None:
            thetadd = thetadd + sigma * (split[0] - z)
        return self._finish(theta, thetadot, v, A, b, lam, Q, Q_c, thetadd, product)

    def __call__(
        self, p: Pendulum, theta: Float[ArrayLike, " n"], thetadot: Float[ArrayLike, " n"]
    ) -> Float[Array, " n"]:
        """$Q^C(\\theta, \\dot\\theta)$, Eq. (34) (Eq. 36 when `N is None`)."""
        return self.diagnostics(p, theta, thetadot).Q_c


@eqx.filter_jit
def _traced_once(controller, p, theta, thetadot) -> ControlDiagnostics:
    # A solver evaluates the vector field many times per step (stages, Jacobian, dense output,
    # saved diagnostics), and diffrax traces its step more than once: behind a jit the
    # controller is traced once per signature and every further call reuses its jaxpr (one
    # paper-case solve traced in 13.8 s before, see benchmarks/README.md). XLA inlines it.
    return controller._diagnostics(p, theta, thetadot)


class SlidingModeController(eqx.Module):
    r"""The continuous sliding-mode add-on of Sect. 4.1: $Q^u = -\beta s/\varepsilon$ (Eq. 44),
    $s = \dot e_a + k e_a$ (Eq. 40), $e_a = \theta_a - \theta$ (Eq. 39).

    Inside $\Omega_\varepsilon = \{\|s\| \le \varepsilon\}$ the tracking errors obey Eq. (45):
    $|e_{a,i}| \le \varepsilon/k$, $|\dot e_{a,i}| \le 2\varepsilon$, provided $\beta$ satisfies
    Eq. (53). Paper values: $\varepsilon = 10^{-4}$, $k = 10$, $\beta = 10^5$.
    """

    k: Float[Array, ""] = eqx.field(default=10.0, converter=lambda x: jnp.asarray(x, jnp.float64))
    eps: Float[Array, ""] = eqx.field(default=1e-4, converter=lambda x: jnp.asarray(x, jnp.float64))
    beta: Float[Array, ""] = eqx.field(default=1e5, converter=lambda x: jnp.asarray(x, jnp.float64))

    def __check_init__(self):
        for name in ("k", "eps", "beta"):
            c = _concrete(getattr(self, name))
            if c is not None and not (c.shape == () and np.isfinite(c) and c > 0):
                raise ValueError(f"{name}: must be a positive finite scalar, got {c}.")

    def sliding_variable(self, e: Array, edot: Array) -> Array:
        """$s = \\dot e_a + k e_a$ (Eq. 40)."""
        return edot + self.k * e

    def __call__(self, e: Float[Array, " n"], edot: Float[Array, " n"]) -> Float[Array, " n"]:
        """$Q^u = -\\beta s/\\varepsilon$ (Eq. 44)."""
        return -self.beta / self.eps * self.sliding_variable(e, edot)

    @property
    def bound_e(self) -> Float[Array, ""]:
        """$\\varepsilon/k$, the bound on $|e_{a,i}|$ (Eq. 45)."""
        return self.eps / self.k

    @property
    def bound_edot(self) -> Float[Array, ""]:
        """$2\\varepsilon$, the bound on $|\\dot e_{a,i}|$ (Eq. 45)."""
        return 2.0 * self.eps
