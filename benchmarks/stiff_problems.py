"""The standard stiff test set of the solver benchmark (`bench_solvers.py`), as pure functions.

Each problem is written once, generic over the array module (`xp` = `numpy` or `jax.numpy`),
so its JAX right-hand side (`jax_rhs(t, y, args)`, a diffrax vector field) and its NumPy one
(`numpy_rhs(t, y)`, for SciPy and CVODE) are the same formula; the NumPy Jacobian
(`numpy_jac(t, y)`) is written out by hand (checked against finite differences and
`jax.jacfwd` in tests/test_benchmarks_smoke.py). Definitions: Hairer & Wanner, *Solving ODEs II*
(2nd ed.), Sect. IV.10, and the IVP Test Set of Mazzia & Magherini (Bari), whose HIRES reference
solution is `HIRES_TESTSET_REFERENCE`.

- **HIRES** (Schäfer 1975): 8 species of plant physiology, t ∈ [0, 321.8122];
  atol = 1e-4·rtol (Hairer & Wanner's diagrams).
- **E5** (Enright, Hull & Lindberg 1975): 4 species, badly scaled, t ∈ [0, 1e13]; the standard
  fixed atol = 1.7e-24 for every rtol.
- **Van der Pol** in the stiff scaling y1' = y2, y2' = ((1 − y1²) y2 − y1)/ε with ε = 1/μ²,
  y(0) = (2, 0), t ∈ [0, 2] (one and a bit relaxation cycles for large μ), μ = 1e1 … 1e6;
  atol = rtol.
- **Brusselator** 1-D, N grid points (Hairer & Wanner's BRUSS with α = 1/50,
  u(0) = 1 + sin 2πx, v(0) = 3, Dirichlet boundary u = 1, v = 3), t ∈ [0, 10], 2N states
  y = (u_1 … u_N, v_1 … v_N); atol = rtol. Solved with dense Jacobians and dense LU by every
  solver (that is what it measures).

The error of a solution (`StiffProblem.error`) is the IVP Test Set's mixed error,
max |y_i(t) − y_ref,i(t)| / (atol/rtol + |y_ref,i(t)|) over the output times `ts` and the
components: relative where a component is above atol/rtol, absolute (scaled) below; the output
time is t1. E5 is the exception: at t1 = 1e13 its state is almost all below atol (y1 ≈ 1e-290),
so its outputs are t = 10^k, k = −4 … 13, and each component's error is scaled by its peak over
them, max_t,i |y_i(t) − y_ref,i(t)| / (|y_ref,i(t)| + max_t |y_ref,i|): float64 fixes the
absolute accuracy of a component near eps × its peak (y1 starts at 1.76e-3; y2 … y4 peak at
1e-10 … 1e-11 and then fall to 1e-20 and below, where two Rodas5P solutions at rtol 1e-12 and
1e-13, atol 1e-29 … 1e-34, differ by 3e-21, i.e. by O(1) relatively: no float64 solver resolves
them), and the peak-scaled error stays meaningful down to ≈ 1e-10.

Floating-point precision is the caller's: import pendax (or set `jax_enable_x64`) first.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

__all__ = [
    "HIRES_TESTSET_REFERENCE",
    "StiffProblem",
    "brusselator",
    "e5",
    "mixed_error",
    "hires",
    "stiff_set",
    "van_der_pol",
]


@dataclasses.dataclass(frozen=True, eq=False)
class StiffProblem:
    """One stiff initial value problem y' = f(t, y, p) on [0, t1].

    - `name`, `title`: short key and a plot title.
    - `family`: problems of one family share `f` and the shape of `y0` (only `p` and `y0`
      differ), so a jitted solve compiles once for all of them.
    - `f(t, y, p, xp)`: the right-hand side written with the array module `xp`.
    - `jac(t, y, p)`: the NumPy Jacobian ∂f/∂y (dense, n × n).
    - `p`: the parameters (a float or a NumPy array), `y0`, `t1`.
    - `atol_ratio` (atol = atol_ratio · rtol) or `atol_fixed` (one atol for every rtol).
    - `ts`: the output times of `error` (default: t1 alone); `dt0`: the first step tried.
    - `peak_scaled`: `error` scales each component by its peak (E5), not by atol/rtol.
    """

    name: str
    title: str
    family: str
    f: Callable
    jac: Callable
    p: object
    y0: np.ndarray
    t1: float
    atol_ratio: float | None = None
    atol_fixed: float | None = None
    ts: tuple[float, ...] | None = None
    dt0: float = 1e-6
    peak_scaled: bool = False

    def atol(self, rtol: float) -> float:
        return self.atol_fixed if self.atol_fixed is not None else self.atol_ratio * rtol

    @property
    def output_times(self) -> np.ndarray:
        return np.asarray(self.ts if self.ts is not None else (self.t1,), float)

    def error(self, y, y_ref, rtol: float) -> float:
        """The error of outputs `y` (one row per output time) at tolerance `rtol`."""
        if self.peak_scaled:
            return mixed_error(y, y_ref, np.abs(np.asarray(y_ref)).max(axis=0))
        return mixed_error(y, y_ref, self.atol(rtol) / rtol)

    def jax_rhs(self, t, y, args):
        """diffrax vector field; `args` = `p` (traced, so one compile serves a family)."""
        import jax.numpy as jnp

        return self.f(t, y, args, jnp)

    def numpy_rhs(self, t, y):
        return self.f(t, y, self.p, np)

    def numpy_jac(self, t, y):
        return self.jac(t, y, self.p)


def mixed_error(y, y_ref, floor) -> float:
    """max |y − y_ref| / (|y_ref| + floor) over all entries (`floor` a number or one per
    component; inf if y is not finite)."""
    y, y_ref = np.asarray(y, float), np.asarray(y_ref, float)
    if not np.all(np.isfinite(y)):
        return float("inf")
    return float(np.max(np.abs(y - y_ref) / (np.abs(y_ref) + floor)))


# ------------------------------------------------------------------------------- HIRES
def _hires_f(t, y, p, xp):
    y1, y2, y3, y4, y5, y6, y7, y8 = (y[i] for i in range(8))
    r = 280.0 * y6 * y8
    return xp.stack([
        -1.71 * y1 + 0.43 * y2 + 8.32 * y3 + 0.0007,
        1.71 * y1 - 8.75 * y2,
        -10.03 * y3 + 0.43 * y4 + 0.035 * y5,
        8.32 * y2 + 1.71 * y3 - 1.12 * y4,
        -1.745 * y5 + 0.43 * y6 + 0.43 * y7,
        -r + 0.69 * y4 + 1.71 * y5 - 0.43 * y6 + 0.69 * y7,
        r - 1.81 * y7,
        -r + 1.81 * y7,
    ])  # fmt: skip


def _hires_jac(t, y, p):
    J = np.zeros((8, 8))
    J[0, :3] = -1.71, 0.43, 8.32
    J[1, :2] = 1.71, -8.75
    J[2, 2:5] = -10.03, 0.43, 0.035
    J[3, 1:4] = 8.32, 1.71, -1.12
    J[4, 4:7] = -1.745, 0.43, 0.43
    J[5, 3:8] = 0.69, 1.71, -0.43 - 280.0 * y[7], 0.69, -280.0 * y[5]
    J[6, 5:8] = 280.0 * y[7], -1.81, 280.0 * y[5]
    J[7, 5:8] = -280.0 * y[7], 1.81, -280.0 * y[5]
    return J


#: y(321.8122) of the IVP Test Set (RADAU5 in quadruple precision, rtol = atol = 1.1e-18)
HIRES_TESTSET_REFERENCE = np.array([
    0.7371312573325668e-3, 0.1442485726316185e-3, 0.5888729740967575e-4, 0.1175651343283149e-2,
    0.2386356198831331e-2, 0.6238968252742796e-2, 0.2849998395185769e-2, 0.2850001604814231e-2,
])  # fmt: skip


def hires() -> StiffProblem:
    return StiffProblem(
        "HIRES", "HIRES (8 species, t ∈ [0, 321.8])", "hires", _hires_f, _hires_jac, 0.0,
        np.array([1.0, 0, 0, 0, 0, 0, 0, 0.0057]), 321.8122, atol_ratio=1e-4,
    )  # fmt: skip


# ------------------------------------------------------------------------------- E5
_E5_A, _E5_B, _E5_C, _E5_M = 7.89e-10, 1.1e7, 1.13e3, 1e6


def _e5_f(t, y, p, xp):
    y1, y2, y3, y4 = y[0], y[1], y[2], y[3]
    r1, r2, r3, r4 = _E5_A * y1, _E5_B * y1 * y3, _E5_M * _E5_C * y2 * y3, _E5_C * y4
    return xp.stack([-r1 - r2, r1 - r3, r1 - r2 - r3 + r4, r2 - r4])


def _e5_jac(t, y, p):
    A, B, C, M = _E5_A, _E5_B, _E5_C, _E5_M
    y1, y2, y3 = y[0], y[1], y[2]
    return np.array([
        [-A - B * y3, 0.0, -B * y1, 0.0],
        [A, -M * C * y3, -M * C * y2, 0.0],
        [A - B * y3, -M * C * y3, -B * y1 - M * C * y2, C],
        [B * y3, 0.0, B * y1, -C],
    ])  # fmt: skip


def e5() -> StiffProblem:
    return StiffProblem(
        "E5", "E5 (4 species, t ∈ [0, 1e13], atol 1.7e-24)", "e5", _e5_f, _e5_jac, 0.0,
        np.array([1.76e-3, 0.0, 0.0, 0.0]), 1e13, atol_fixed=1.7e-24,
        ts=tuple(10.0**k for k in range(-4, 14)), peak_scaled=True,
    )  # fmt: skip


# ------------------------------------------------------------------------------- Van der Pol
def _vdp_f(t, y, eps, xp):
    return xp.stack([y[1], ((1.0 - y[0] ** 2) * y[1] - y[0]) / eps])


def _vdp_jac(t, y, eps):
    return np.array([[0.0, 1.0], [(-2.0 * y[0] * y[1] - 1.0) / eps, (1.0 - y[0] ** 2) / eps]])


def van_der_pol(mu: float) -> StiffProblem:
    return StiffProblem(
        f"VdP mu={mu:.0e}", f"Van der Pol, μ = {mu:.0e} (ε = 1/μ², t ∈ [0, 2])", "vdp",
        _vdp_f, _vdp_jac, 1.0 / mu**2, np.array([2.0, 0.0]), 2.0, atol_ratio=1.0, dt0=1e-9,
    )  # fmt: skip


# ------------------------------------------------------------------------------- Brusselator
_BRUSS_ALPHA = 1.0 / 50.0


def _bruss_f(t, y, c, xp):
    n = y.shape[0] // 2
    u, v = y[:n], y[n:]
    one, three = xp.ones(1), 3.0 * xp.ones(1)
    ue, ve = xp.concatenate([one, u, one]), xp.concatenate([three, v, three])
    lap_u = ue[:-2] - 2.0 * u + ue[2:]
    lap_v = ve[:-2] - 2.0 * v + ve[2:]
    uuv = u * u * v
    return xp.concatenate([1.0 + uuv - 4.0 * u + c * lap_u, 3.0 * u - uuv + c * lap_v])


def _bruss_jac(t, y, c):
    n = y.shape[0] // 2
    u, v = y[:n], y[n:]
    lap = c * (np.eye(n, k=1) + np.eye(n, k=-1) - 2.0 * np.eye(n))
    return np.block([
        [np.diag(2.0 * u * v - 4.0) + lap, np.diag(u * u)],
        [np.diag(3.0 - 2.0 * u * v), np.diag(-u * u) + lap],
    ])  # fmt: skip


def brusselator(n: int = 64) -> StiffProblem:
    x = np.arange(1, n + 1) / (n + 1)
    y0 = np.concatenate([1.0 + np.sin(2 * np.pi * x), np.full(n, 3.0)])
    return StiffProblem(
        f"Brusselator N={n}", f"Brusselator 1-D, N = {n} ({2 * n} states, dense LU)", "bruss",
        _bruss_f, _bruss_jac, _BRUSS_ALPHA * (n + 1) ** 2, y0, 10.0, atol_ratio=1.0,
    )  # fmt: skip


VDP_MUS = (1e1, 1e2, 1e3, 1e4, 1e5, 1e6)


def stiff_set(bruss_n: int = 64, mus=VDP_MUS) -> list[StiffProblem]:
    """HIRES, E5, Van der Pol for each μ in `mus`, the Brusselator with `bruss_n` points."""
    return [hires(), e5(), *(van_der_pol(m) for m in mus), brusselator(bruss_n)]
