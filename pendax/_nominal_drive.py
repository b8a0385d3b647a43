r"""The nominal drive: what every sample of a sweep reads off the one nominal run (Sect. 4.2).

A sample's tracking error (`TrackingErrorLoop`) sees the nominal run only through four
functions of time, the same in every lane: $\theta(t)$, $\dot\theta(t)$, the control
$Q^C(t)$ (Eqs. 34/36) and the nominal accelerations $\ddot\theta(t) = M^{-1}(Q + Q^C)$.
Evaluated exactly, they cost the controller at the nominal state (a mass-matrix solve and
$V$'s derivatives) in every stage of every step of every sample, and its derivative in $t$
once a step. `tabulate_drive` evaluates them once, at Chebyshev points on every step of the
nominal solve, and keeps on each step their Chebyshev series of degree `DRIVE_DEGREE`; a
sample evaluates the series (`NominalDrive.evaluate`, Clenshaw's recurrence) instead.

**Accuracy.** On one step of the nominal solve the dense output $\theta$, $\dot\theta$ is a
polynomial of degree below `DRIVE_DEGREE`, which the series reproduces to round-off; $Q^C$
and $\ddot\theta$ are smooth functions of it away from $A = 0$. Each step's series is checked
against the exact functions at `2 * DRIVE_DEGREE` further points and the step is halved while
that error exceeds `DRIVE_RTOL` of the quantity's peak and halving reduces it: near $A = 0$
(case i: t ≈ 0.65 s) the exact $Q^C$ carries round-off noise of ≈ 3e-11 of its peak, which
no interpolant removes, and there the refinement stops at the noise. `NominalDrive.error`
is the largest checked error left, relative to each quantity's peak (25 s, 1e-10 / 1e-12:
708, 716 and 761 intervals, errors 5.5e-12, 6.1e-12 and 4.2e-12 in cases i, ii, iii; at 4,096
random times the series are within 3e-12 of the exact functions); `tabulate_drive` warns
where it is above `DRIVE_WARN` (a control that jumps inside a nominal step).

**Shapes.** The table is padded to a power-of-two count of intervals (at least 1024), so a
nominal run over another horizon or at another tolerance usually fits the same compiled
sample program.
"""

from __future__ import annotations

import warnings

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._control import LyapunovController
from ._pendulum import Pendulum

__all__ = [
    "DRIVE_DEGREE",
    "DRIVE_RTOL",
    "DRIVE_WARN",
    "NominalDrive",
    "exact_drive",
    "tabulate_drive",
]

DRIVE_DEGREE = 9
"""The degree of the Chebyshev series on each interval of a `NominalDrive`."""
DRIVE_RTOL = 1e-12
"""The error, relative to each quantity's peak, to which a `NominalDrive` refines its
intervals (where refinement still reduces the error)."""
DRIVE_WARN = 1e-8
"""A `NominalDrive` whose checked error is above this is reported by a warning."""
_MIN_INTERVALS = 1024
_MAX_HALVINGS = 40
_POINTS = 1024  # the exact functions are evaluated in batches of this many times


class NominalDrive(eqx.Module):
    r"""$\theta$, $\dot\theta$, $Q^C$ and $\ddot\theta$ of a nominal run as piecewise Chebyshev
    series (module docstring); built by `tabulate_drive`."""

    starts: Float[Array, " K"]
    ends: Float[Array, " K"]
    coeffs: Float[Array, "K d m"]
    error: Float[Array, ""]

    def evaluate(self, t: Float[Array, ""]) -> tuple[Array, Array, Array, Array]:
        """`(theta, thetadot, Q_c, thetadd)` of the nominal run at `t`."""
        k = jnp.clip(jnp.searchsorted(self.starts, t, side="right") - 1, 0, len(self.starts) - 1)
        a, b, c = self.starts[k], self.ends[k], self.coeffs[k]
        s = (2.0 * t - a - b) / (b - a)
        b1 = b2 = jnp.zeros(c.shape[-1], c.dtype)
        for j in range(c.shape[0] - 1, 0, -1):
            b1, b2 = c[j] + 2.0 * s * b1 - b2, b1
        v = c[0] + s * b1 - b2
        n = c.shape[-1] // 4
        return v[:n], v[n : 2 * n], v[2 * n : 3 * n], v[3 * n :]


def _row(x: Array, i: Array) -> Array:
    """`x[i]` as a gather of one row, whose transpose is a scatter-add (not the dynamic
    update slice of `x[i]`'s): a reverse pass that accumulates the cotangent of `x` over many
    steps then updates the one row in place."""
    return jnp.take(x, jnp.reshape(i, (1,)), axis=0, mode="clip")[0]


def dense_evaluate(sol: diffrax.Solution, t) -> Array:
    """`sol.evaluate(t)` (diffrax's `DenseInterpolation`, the same operations) with the step's
    times and coefficients read by `_row`. Read inside a differentiated solve, diffrax's
    indexing made its reverse pass rebuild the whole `max_steps`-long cotangent of the dense
    output at every step of that solve (3 ms a step for the tuner's 20,000-step buffers)."""
    it = sol.interpolation
    t = t * it.direction
    ts = it.ts
    outside = (it.ts_size <= 1) | (t < ts[0]) | (t > _row(ts, it.ts_size - 1))
    t = jnp.where(outside, jnp.nan, t)
    i = jnp.clip(jnp.searchsorted(ts, t, side="left") - 1, min=0, max=it.ts_size - 2)
    infos = jax.tree.map(lambda x: _row(x, i), it.infos)
    out = it.interpolation_cls(t0=_row(ts, i), t1=_row(ts, i + 1), **infos).evaluate(t)
    trivial = (t == it.t0_if_trivial) & (it.ts_size == 1)
    return jax.tree.map(lambda y0, y: jnp.where(trivial, y0, y), it.y0_if_trivial, out)


def exact_drive(nominal: diffrax.Solution, p: Pendulum, controller: LyapunovController, t):
    """`(theta, thetadot, Q_c, thetadd)` at `t` from the dense output and the controller: what
    a `NominalDrive` tabulates."""
    y = dense_evaluate(nominal, t)
    theta, thetadot = y[0] if isinstance(y[0], tuple) else y  # ((theta, thetadot), I)
    d = controller.diagnostics(p, theta, thetadot)
    return theta, thetadot, d.Q_c, d.thetadd


@eqx.filter_jit
def _exact(nominal, p, controller, ts):
    return jax.vmap(lambda t: jnp.concatenate(exact_drive(nominal, p, controller, t)))(ts)


def tabulate_drive(
    nominal: diffrax.Solution, p: Pendulum, controller: LyapunovController
) -> NominalDrive:
    """The `NominalDrive` of `nominal` (a dense-output solve of `NominalLoop(p, controller)`)."""
    deg = DRIVE_DEGREE
    angles = np.pi * (np.arange(deg + 1) + 0.5) / (deg + 1)
    nodes, basis = np.cos(angles), np.cos(np.outer(np.arange(deg + 1), angles))
    check = np.cos(np.pi * (np.arange(2 * deg) + 0.5) / (2 * deg))
    at_check = np.cos(np.outer(np.arccos(check), np.arange(deg + 1)))  # T_k(check_i)

    def exact(ts):
        ts = ts.ravel()
        padded = np.pad(ts, (0, -len(ts) % _POINTS), mode="edge").reshape(-1, _POINTS)
        out = [np.asarray(_exact(nominal, p, controller, jnp.asarray(row))) for row in padded]
        return np.concatenate(out)[: len(ts)]

    def at(a, b, x):
        return (a[:, None] + b[:, None]) / 2 + (b - a)[:, None] / 2 * x

    def fit(a, b):  # the series on [a, b], their errors at the check points, the node values
        both = exact(at(a, b, np.concatenate([nodes, check]))).reshape(len(a), 3 * deg + 1, -1)
        vals, ref = both[:, : deg + 1], both[:, deg + 1 :]
        c = 2.0 / (deg + 1) * np.einsum("kj,ijv->ikv", basis, vals)
        c[:, 0] /= 2.0
        return c, np.abs(np.einsum("ikv,sk->isv", c, at_check) - ref), vals

    ts = np.asarray(nominal.interpolation.ts)
    ts = ts[np.isfinite(ts)]
    a, b = ts[:-1], ts[1:]
    keep = b > a
    a, b = a[keep], b[keep]
    c, err, vals = fit(a, b)
    n4 = vals.shape[-1]
    peak = np.abs(vals).reshape(-1, 4, n4 // 4).max(axis=(0, 2))
    scale = np.repeat(np.where(peak > 0, peak, 1.0), n4 // 4)
    err = (err / scale).max(axis=(1, 2))
    active = err > DRIVE_RTOL
    for _ in range(_MAX_HALVINGS):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        m = (a[idx] + b[idx]) / 2
        cc, ee, _ = fit(np.concatenate([a[idx], m]), np.concatenate([m, b[idx]]))
        ee = (ee / scale).max(axis=(1, 2))
        c1, c2, e1, e2 = cc[: idx.size], cc[idx.size :], ee[: idx.size], ee[idx.size :]
        better = (np.maximum(e1, e2) < 0.5 * err[idx]) & (m > a[idx]) & (m < b[idx])
        split = idx[better]
        if split.size == 0:
            break
        keep = np.ones(len(a), bool)
        keep[split] = False
        a = np.concatenate([a[keep], a[split], m[better]])
        b = np.concatenate([b[keep], m[better], b[split]])
        c = np.concatenate([c[keep], c1[better], c2[better]])
        err = np.concatenate([err[keep], e1[better], e2[better]])
        # only the new halves are tried again: an interval that halving did not improve is final
        active = np.concatenate([np.zeros(int(keep.sum()), bool), e1[better] > DRIVE_RTOL,
                                 e2[better] > DRIVE_RTOL])  # fmt: skip
        order = np.argsort(a, kind="stable")
        a, b, c, err, active = a[order], b[order], c[order], err[order], active[order]
    if err.max() > DRIVE_WARN:
        worst = float(a[np.argmax(err)])
        warnings.warn(
            f"The nominal drive's series are off by {err.max():.1e} of the peak near t = "
            f"{worst:.6g} s (the nominal control is not smooth there); the sweep's samples see "
            "that error in their driving term.",
            stacklevel=3,
        )
    size = max(_MIN_INTERVALS, 1 << int(np.ceil(np.log2(len(a)))))
    pad = size - len(a)
    return NominalDrive(
        jnp.asarray(np.concatenate([a, np.full(pad, np.inf)])),
        jnp.asarray(np.concatenate([b, np.full(pad, np.inf)])),
        jnp.asarray(np.concatenate([c, np.zeros((pad, *c.shape[1:]))])),
        jnp.asarray(err.max()),
    )
