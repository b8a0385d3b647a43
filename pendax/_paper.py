"""The published systems and cases of Sects. 3.2 and 4.2."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._control import LyapunovController, SlidingModeController
from ._equilibrium import static_equilibrium
from ._lyapunov import QuadraticLyapunov
from ._pendulum import PAPER_ACTUAL_DENSITIES, Pendulum, paper_pendulum

PAPER_RTOL, PAPER_ATOL, PAPER_ATOL_UNCERTAIN = 1e-7, 1e-9, 1e-10
"""The paper's tolerances (Sect. 3.2; the uncertain system's atol, Sect. 4.2)."""

__all__ = ["PAPER_CASES", "PaperCase", "paper_case"]

PAPER_CASES = {"i": np.pi, "ii": 5 * np.pi / 4, "iii": 3 * np.pi}
"""Target angle of every body in the paper's three swing-ups (Sect. 3.2)."""


class PaperCase(eqx.Module):
    """One of the paper's swing-ups: the nominal pendulum `p`, the actual one `p_actual`
    (Sect. 4.2 densities), the nominal `controller` (Eq. 35 with a1 = a2 = 1, a12 = 0.5,
    α = 1; Eq. 36), the add-on `smc` (ε = 1e-4, k = 10, β = 1e5), the start `theta0` (the
    stable static equilibrium, or 0) at rest, and the paper's tolerances."""

    name: str = eqx.field(static=True)
    theta_final: float = eqx.field(static=True)
    p: Pendulum
    p_actual: Pendulum
    controller: LyapunovController
    smc: SlidingModeController
    theta0: Float[Array, " n"]
    t1: float = eqx.field(static=True, default=25.0)
    rtol: float = eqx.field(static=True, default=PAPER_RTOL)
    atol: float = eqx.field(static=True, default=PAPER_ATOL)
    atol_uncertain: float = eqx.field(static=True, default=PAPER_ATOL_UNCERTAIN)


def paper_case(
    case: str = "i",
    n: int = 10,
    start: str = "equilibrium",
    delta: float | None = None,
    guard: str = "slide",
    a1: float = 1.0,
    a2: float = 1.0,
    a12: float = 0.5,
) -> PaperCase:
    """The paper's case `"i"` (θf = π), `"ii"` (5π/4) or `"iii"` (3π) of Sect. 3.2 / 4.2.

    `start="equilibrium"` (default) starts at rest in the stable static equilibrium, as the
    paper says; `start="zero"` at θ = 0 at rest. `delta` overrides the controller's A = 0 guard,
    `guard` picks it (`LyapunovController`: `"slide"`, the default, `"tikhonov"` or `"exact"`).
    """
    if case not in PAPER_CASES:
        raise ValueError(f"case: must be one of {sorted(PAPER_CASES)}, got {case!r}.")
    if start not in ("equilibrium", "zero"):
        raise ValueError(f"start: must be 'equilibrium' or 'zero', got {start!r}.")
    p = paper_pendulum(n)
    dens = PAPER_ACTUAL_DENSITIES if n == 10 else np.resize(PAPER_ACTUAL_DENSITIES, n)
    p_actual = paper_pendulum(n, densities=dens)
    V = QuadraticLyapunov(PAPER_CASES[case], a1=a1, a2=a2, a12=a12, n=n)
    kw = {"guard": guard} | ({} if delta is None else {"delta": delta})
    theta0 = static_equilibrium(p) if start == "equilibrium" else jnp.zeros(n)
    return PaperCase(
        name=case,
        theta_final=float(PAPER_CASES[case]),
        p=p,
        p_actual=p_actual,
        controller=LyapunovController(V, **kw),
        smc=SlidingModeController(),
        theta0=theta0,
    )
