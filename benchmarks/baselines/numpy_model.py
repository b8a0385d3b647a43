"""The n-body planar pendulum of Udwadia & Koganti (2015) in plain NumPy.

An independent implementation (it does not import pendax) of

* the equations of motion, Eqs. (4)-(8) and (25)-(29):
  ``M(θ) θ̈ = Q := -(S(θ)[θ̇]² + C θ̇ + D(θ̇) + F(θ))``;
* the Lyapunov-constraint controller, Eq. (36), with the *corrected* Lyapunov
  function (docs/paper-notes.md, "The Lyapunov function")
  ``V = ½ a1 |θ-θf|² + ½ a2 |θ̇|² + a12 θ̇ᵀ(θ-θf)`` and a Tikhonov guard on
  the denominator ``d = A M⁻¹ Aᵀ`` (docs/paper-notes.md, "Guarding A = 0"):
  ``λ = (b - A z) d / (d² + (δ V)²)``, ``Q^C = Aᵀ λ``;
* the sliding-mode add-on of Sect. 4, Eqs. (37)-(44), on the coupled
  nominal + actual system, integrating the *actual* state (not the error).

Conventions (Fig. 1): θ_i is the absolute angle of body i's hinge line (upper
hinge → lower hinge) from the downward vertical, counter-clockwise positive;
ψ_i is the angle from the hinge line to the upper-hinge → CM line, also
counter-clockwise; the CM of body i is at distance b_i·l_i from its upper
hinge.  With the plane's y axis up, the hinge line of body i points along
(sin θ_i, −cos θ_i).

All model functions broadcast over leading batch dimensions: θ, θ̇ may have
shape (..., n).  The right-hand sides accept y of shape (N,) or (N, k) (the
SciPy ``vectorized=True`` layout).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

G_DEFAULT = 9.81
NOMINAL_DENSITY = 7850.0
#: Sect. 4.2: the actual densities of bodies 1..10 (kg/m³).
ACTUAL_DENSITIES = np.array(
    [7863.02, 7783.51, 7827.35, 7953.44, 7701.41, 7736.47, 7901.23, 7947.76, 7741.01, 7872.53]
)


# ----------------------------------------------------------------------------
# Geometry of the L-shaped body (Fig. 2)
# ----------------------------------------------------------------------------
def _polygon_moments(xy: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Area, centroid and polar second moment about the centroid of a simple
    counter-clockwise polygon (shoelace formulas)."""
    x, y = xy[:, 0], xy[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cr = x * y1 - x1 * y
    area = 0.5 * cr.sum()
    cx = ((x + x1) * cr).sum() / (6 * area)
    cy = ((y + y1) * cr).sum() / (6 * area)
    ixx = ((y * y + y * y1 + y1 * y1) * cr).sum() / 12.0  # ∫ y² dA about origin
    iyy = ((x * x + x * x1 + x1 * x1) * cr).sum() / 12.0  # ∫ x² dA about origin
    j_origin = ixx + iyy
    j_c = j_origin - area * (cx * cx + cy * cy)
    return float(area), np.array([cx, cy]), float(j_c)


def l_body_geometry(
    a: float = 0.4,
    b: float = 0.5,
    t: float = 0.1,
    thickness: float = 0.01,
    density: float = NOMINAL_DENSITY,
    upper: str = "a",
    mirror: bool = False,
) -> dict:
    """Mass properties and hinge geometry of the L of Fig. 2.

    Outer corner at the origin, the ``a`` arm along +x, the ``b`` arm along +y,
    both of width ``t``.  Hinges at the mid-points of the two arm end faces:
    (a, t/2) and (t/2, b).  ``upper='a'`` (default, as in docs/paper-notes.md,
    "Fig. 2 geometry": both caption angles are measured at the hinge on the
    a-arm) puts the upper hinge on the end of the a-arm.  ``mirror`` flips the
    sign of ψ.

    Returns a dict with area, mass, J (about the CM, normal axis), l, b (the
    ratio, so that the CM is at b·l from the upper hinge), bl, psi (rad), the
    centroid and the hinge points (in the body's drawing frame).
    """
    poly = np.array([[0, 0], [a, 0], [a, t], [t, t], [t, b], [0, b]], dtype=float)
    area, cm, jpolar = _polygon_moments(poly)
    h_a = np.array([a, t / 2])
    h_b = np.array([t / 2, b])
    up, lo = (h_a, h_b) if upper == "a" else (h_b, h_a)
    u = lo - up  # hinge line
    c = cm - up  # upper hinge -> CM
    length = float(np.hypot(*u))
    bl = float(np.hypot(*c))
    psi = math.atan2(u[0] * c[1] - u[1] * c[0], u @ c)  # from u to c, ccw
    if mirror:
        psi = -psi
    mass = thickness * density * area
    return dict(
        area=area,
        mass=mass,
        J=thickness * density * jpolar,
        polar_moment=jpolar,
        l=length,
        b=bl / length,
        bl=bl,
        psi=psi,
        cm=cm,
        upper_hinge=up,
        lower_hinge=lo,
        thickness=thickness,
        density=density,
    )


# ----------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------
@dataclasses.dataclass
class Pendulum:
    """Physical parameters of an n-body pendulum (arrays of length n)."""

    m: np.ndarray
    J: np.ndarray
    l: np.ndarray
    b: np.ndarray
    psi: np.ndarray
    c_hat: np.ndarray
    d_hat: np.ndarray
    g: float = G_DEFAULT

    def __post_init__(self):
        for f in ("m", "J", "l", "b", "psi", "c_hat", "d_hat"):
            setattr(self, f, np.asarray(getattr(self, f), dtype=float))
        n = self.n
        self.mbar = np.concatenate([np.cumsum(self.m[::-1])[::-1][1:], [0.0]])  # Σ_{k>i} m_k
        self.mb = self.m * self.b
        self.ll = np.outer(self.l, self.l)
        self.upper = np.triu(np.ones((n, n), dtype=bool), 1)
        self.m_diag = self.J + self.l**2 * (self.m * self.b**2 + self.mbar)
        # C, Eq. (26): c_ii = ĉ_i + ĉ_{i+1}, c_{i,i+1} = c_{i+1,i} = -ĉ_{i+1}, ĉ_{n+1} = 0
        ch1 = np.concatenate([self.c_hat[1:], [0.0]])
        C = np.diag(self.c_hat + ch1)
        off = -self.c_hat[1:]
        C += np.diag(off, 1) + np.diag(off, -1)
        self.C = C

    @property
    def n(self) -> int:
        return self.m.shape[0]

    def replace(self, **kw) -> Pendulum:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d.update(kw)
        return Pendulum(**d)


def paper_pendulum(
    densities=None,
    n: int = 10,
    c_hat: float = 0.01,
    d_hat: float = 0.001,
    g: float = G_DEFAULT,
    upper: str = "a",
    mirror: bool = False,
) -> Pendulum:
    """The paper's pendulum: n identical L-bodies (Sect. 3.2).

    ``densities`` (length n) scales each body's mass and J (Sect. 4.2); the
    default is the nominal 7850 kg/m³ for every body.  Pass
    ``ACTUAL_DENSITIES`` for the paper's actual system.
    """
    geo = l_body_geometry(upper=upper, mirror=mirror)
    rho = np.full(n, NOMINAL_DENSITY) if densities is None else np.asarray(densities, float)
    scale = rho / NOMINAL_DENSITY
    return Pendulum(
        m=geo["mass"] * scale,
        J=geo["J"] * scale,
        l=np.full(n, geo["l"]),
        b=np.full(n, geo["b"]),
        psi=np.full(n, geo["psi"]),
        c_hat=np.full(n, c_hat),
        d_hat=np.full(n, d_hat),
        g=g,
    )


# ----------------------------------------------------------------------------
# Equations of motion
# ----------------------------------------------------------------------------
def mass_matrix(p: Pendulum, th: np.ndarray) -> np.ndarray:
    """M(θ), Eqs. (4)-(5); shape (..., n, n)."""
    d = th[..., :, None] - th[..., None, :]  # θ_ij = θ_i - θ_j
    P = p.ll * (p.mb * np.cos(d - p.psi) + p.mbar * np.cos(d))  # column j uses body j
    U = np.where(p.upper, P, 0.0)
    return U + np.swapaxes(U, -1, -2) + np.diag(p.m_diag)


def s_matrix(p: Pendulum, th: np.ndarray) -> np.ndarray:
    """S(θ), Eq. (7), skew-symmetric; shape (..., n, n)."""
    d = th[..., :, None] - th[..., None, :]
    P = p.ll * (p.mb * np.sin(d - p.psi) + p.mbar * np.sin(d))
    U = np.where(p.upper, P, 0.0)
    return U - np.swapaxes(U, -1, -2)


def gravity_vector(p: Pendulum, th: np.ndarray) -> np.ndarray:
    """F(θ), Eq. (8)."""
    return p.g * p.l * (p.mb * np.sin(th + p.psi) + p.mbar * np.sin(th))


def gravity_jacobian(p: Pendulum, th: np.ndarray) -> np.ndarray:
    """∂F/∂θ (diagonal: f_i depends on θ_i only)."""
    return np.diag(p.g * p.l * (p.mb * np.cos(th + p.psi) + p.mbar * np.cos(th)))


def cubic_damping(p: Pendulum, thd: np.ndarray) -> np.ndarray:
    """D(θ̇), Eq. (27): d_i = d̂_i r_i³ - d̂_{i+1} r_{i+1}³, r_i = θ̇_i - θ̇_{i-1}."""
    prev = np.concatenate([np.zeros_like(thd[..., :1]), thd[..., :-1]], axis=-1)
    tau = p.d_hat * (thd - prev) ** 3
    nxt = np.concatenate([tau[..., 1:], np.zeros_like(tau[..., :1])], axis=-1)
    return tau - nxt


def generalized_force(p: Pendulum, th: np.ndarray, thd: np.ndarray) -> np.ndarray:
    """Q = -(S[θ̇]² + Cθ̇ + D + F), Eq. (29)."""
    Sq = np.einsum("...ij,...j->...i", s_matrix(p, th), thd * thd)
    Cq = thd @ p.C.T
    return -(Sq + Cq + cubic_damping(p, thd) + gravity_vector(p, th))


def uncontrolled_accel(p: Pendulum, th: np.ndarray, thd: np.ndarray) -> np.ndarray:
    """θ̈ = M⁻¹ Q (no control)."""
    return np.linalg.solve(mass_matrix(p, th), generalized_force(p, th, thd)[..., None])[..., 0]


def energy(p: Pendulum, th: np.ndarray, thd: np.ndarray) -> np.ndarray:
    """Kinetic + potential energy ½θ̇ᵀMθ̇ + Σ m_i g y_i (y up, pivot at 0)."""
    T = 0.5 * np.einsum("...i,...ij,...j->...", thd, mass_matrix(p, th), thd)
    # y_i (CM) = -Σ_{k<i} l_k cos θ_k - b_i l_i cos(θ_i + ψ_i)
    # => U = Σ_i m_i g y_i = -g Σ_i [m_i b_i l_i cos(θ_i+ψ_i) + m̄_i l_i cos θ_i]
    U = -p.g * np.sum(p.l * (p.mb * np.cos(th + p.psi) + p.mbar * np.cos(th)), axis=-1)
    return T + U


def body_positions(p: Pendulum, th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hinge points O_1..O_n, CMs) in the plane, y up, pivot O at the origin."""
    hl = p.l * np.stack([np.sin(th), -np.cos(th)], -1).T  # (2, n)
    hinges = np.cumsum(hl, axis=1)
    upper = hinges - hl
    cms = upper + p.b * p.l * np.stack([np.sin(th + p.psi), -np.cos(th + p.psi)])
    return hinges.T, cms.T


# ----------------------------------------------------------------------------
# Static equilibrium
# ----------------------------------------------------------------------------
def static_equilibrium(p: Pendulum) -> dict:
    """Stable static equilibrium, F(θ) = 0, solved with scipy.optimize.root.

    Each f_i depends on θ_i alone; the stable root has θ_i between -ψ_i and 0
    (θ_n = -ψ_n).  Start from the weighted guess -ψ_i m_i b_i / (m_i b_i + m̄_i),
    solve, and check stability: the eigenvalues of M⁻¹ ∂F/∂θ must be real and
    positive (M⁻¹K is similar to the SPD matrix M^{-½} K M^{-½} when K is SPD).
    """
    from scipy.optimize import root

    guess = -p.psi * p.mb / (p.mb + p.mbar)
    sol = root(
        lambda th: gravity_vector(p, th),
        guess,
        jac=lambda th: gravity_jacobian(p, th),
        method="hybr",
        options=dict(xtol=1e-14),
    )
    th = sol.x
    closed = np.arctan2(-p.mb * np.sin(p.psi), p.mb * np.cos(p.psi) + p.mbar)
    K = gravity_jacobian(p, th)
    ev = np.linalg.eigvals(np.linalg.solve(mass_matrix(p, th), K))
    stable = bool(np.all(np.abs(ev.imag) < 1e-9 * np.abs(ev).max()) and np.all(ev.real > 0))
    return dict(
        theta=th,
        success=bool(sol.success) or float(np.abs(gravity_vector(p, th)).max()) < 1e-12,
        residual=float(np.abs(gravity_vector(p, th)).max()),
        closed_form_error=float(np.abs(th - closed).max()),
        eig_Minv_K=np.sort(ev.real),
        stable=stable,
    )


def start_state(p: Pendulum) -> np.ndarray:
    """y0 = (θ_eq, 0): the stable static equilibrium, at rest."""
    eq = static_equilibrium(p)
    if not (eq["success"] and eq["stable"]):
        raise RuntimeError(f"static equilibrium not found/stable: {eq}")
    return np.concatenate([eq["theta"], np.zeros(p.n)])


# ----------------------------------------------------------------------------
# Controller, Eqs. (30)-(36)
# ----------------------------------------------------------------------------
@dataclasses.dataclass
class Controller:
    """Lyapunov-constraint controller (corrected Eq. 35, Eq. 36).

    ``delta`` is the Tikhonov guard δ of λ = (b - A z) d / (d² + (δV)²);
    ``delta=0`` gives the unguarded Eq. (36).
    """

    theta_f: np.ndarray | float = math.pi
    a1: float = 1.0
    a2: float = 1.0
    a12: float = 0.5
    alpha: float | None = None  # default 2 a12 / a2
    delta: float = 1e-12

    def __post_init__(self):
        if self.alpha is None:
            self.alpha = 2.0 * self.a12 / self.a2


def lyapunov(c: Controller, th: np.ndarray, thd: np.ndarray) -> np.ndarray:
    e = th - c.theta_f
    return (
        0.5 * c.a1 * np.sum(e * e, -1)
        + 0.5 * c.a2 * np.sum(thd * thd, -1)
        + c.a12 * np.sum(thd * e, -1)
    )


def _control_terms(p: Pendulum, c: Controller, th, thd, Q=None, M=None):
    """Return (θ̈ of the controlled system, Q^C, V, A, d)."""
    if M is None:
        M = mass_matrix(p, th)
    if Q is None:
        Q = generalized_force(p, th, thd)
    e = th - c.theta_f
    A = c.a2 * thd + c.a12 * e  # ∂V/∂θ̇
    dVdth = c.a1 * e + c.a12 * thd  # ∂V/∂θ
    V = (
        0.5 * c.a1 * np.sum(e * e, -1)
        + 0.5 * c.a2 * np.sum(thd * thd, -1)
        + c.a12 * np.sum(thd * e, -1)
    )
    b = -np.sum(dVdth * thd, -1) - c.alpha * V
    zw = np.linalg.solve(M, np.stack([Q, A], -1))  # [M⁻¹Q, M⁻¹Aᵀ]
    z, w = zw[..., 0], zw[..., 1]
    d = np.sum(A * w, -1)
    r = b - np.sum(A * z, -1)
    lam = r * d / (d * d + (c.delta * V) ** 2)
    lam = np.where(d == 0.0, 0.0, lam) if c.delta == 0.0 else lam
    QC = A * lam[..., None]
    acc = z + w * lam[..., None]
    return acc, QC, V, A, d


def control_force(p: Pendulum, c: Controller, th, thd) -> np.ndarray:
    """Q^C(θ, θ̇), Eq. (36) with the guard."""
    return _control_terms(p, c, th, thd)[1]


def closed_loop_accel(p: Pendulum, c: Controller, th, thd) -> np.ndarray:
    """θ̈ = M⁻¹(Q + Q^C)."""
    return _control_terms(p, c, th, thd)[0]


def _split(y, k, n):
    """y of shape (N,) or (N, m) -> k blocks of shape (..., n) (batch last->first)."""
    yy = y.T if y.ndim == 2 else y
    return [yy[..., i * n : (i + 1) * n] for i in range(k)]


def _join(parts, vectorized):
    out = np.concatenate(parts, -1)
    return out.T if vectorized else out


def make_nominal_rhs(p: Pendulum, c: Controller):
    """f(t, y) for y = (θ, θ̇), 2n states; works with SciPy's vectorized layout."""
    n = p.n

    def rhs(t, y):
        th, thd = _split(y, 2, n)
        acc = _control_terms(p, c, th, thd)[0]
        return _join([thd, acc], y.ndim == 2)

    return rhs


def make_uncontrolled_rhs(p: Pendulum):
    n = p.n

    def rhs(t, y):
        th, thd = _split(y, 2, n)
        return _join([thd, uncontrolled_accel(p, th, thd)], y.ndim == 2)

    return rhs


@dataclasses.dataclass
class SlidingMode:
    """Sect. 4.1: Q^u = -β s/ε, s = ė_a + k e_a, e_a = θ_a - θ."""

    beta: float = 1e5
    eps: float = 1e-4
    k: float = 10.0


def make_uncertain_rhs(p_nom: Pendulum, p_act: Pendulum, c: Controller, sm: SlidingMode):
    """f(t, y) for the coupled system y = (θ, θ̇, θ_a, θ̇_a), 4n states (Eqs. 37-44).

    Q^C is computed from the nominal state and applied to both systems; the
    actual system also gets Q^u.  The actual state is integrated directly.
    """
    n = p_nom.n
    gain = sm.beta / sm.eps

    def rhs(t, y):
        th, thd, tha, thda = _split(y, 4, n)
        acc, QC, *_ = _control_terms(p_nom, c, th, thd)
        s = (thda - thd) + sm.k * (tha - th)
        Qa = generalized_force(p_act, tha, thda) + QC - gain * s
        acca = np.linalg.solve(mass_matrix(p_act, tha), Qa[..., None])[..., 0]
        return _join([thd, acc, thda, acca], y.ndim == 2)

    return rhs


def uncertain_start_state(p_nom: Pendulum, p_act: Pendulum | None = None) -> np.ndarray:
    """Both systems start at the nominal static equilibrium, at rest.

    (Remark 5/the Appendix assume identical initial conditions; the actual
    system's own equilibrium differs from the nominal one only slightly because
    m̄_i/m_i ratios change with the densities.)
    """
    y0 = start_state(p_nom)
    return np.concatenate([y0, y0])


def theta_final(case) -> float:
    """θf for the paper's cases: 'i' → π, 'ii' → 5π/4, 'iii' → 3π (or a number)."""
    table = {"i": math.pi, "ii": 5 * math.pi / 4, "iii": 3 * math.pi}
    return table[case] if isinstance(case, str) else float(case)
