"""The sweep's per-sample solve written with diffrax's own saving: the readable route that
`pendax._sweeps._TrackOne` (with `pendax._solver.recording.Recording`) must reproduce.

Per-sample maxima from `SubSaveAt(steps=True, fn=observe)` (a `max_steps`-row buffer) and
the envelope from `SubSaveAt(ts=grid, fn=observe)`; under `vmap` both buffers are selected at
every step and save, which is what `Recording` avoids. The tests check that the two give the
same per-sample statistics bit for bit (and the envelopes to round-off); the sweep benchmark
times them in the same process (`bench_sweep`)."""

from __future__ import annotations

import dataclasses

import diffrax
import jax.numpy as jnp

from pendax._closed_loop import ERROR_DT0, TRACKING_STATS, TrackingErrorLoop, solve_loop
from pendax._sweeps import _SERIES, ENVELOPE_POINTS, ENVELOPES


@dataclasses.dataclass(frozen=True)
class SaveAtTrackOne:
    """`_TrackOne`'s signature and outputs, through `diffrax.SaveAt`."""

    max_steps: int
    envelope_points: int = ENVELOPE_POINTS

    def __call__(self, shared, item):
        nominal, drive, p, controller, smc, theta_f, (t1, rtol, atol) = shared
        p_actual, e0, edot0 = item
        loop = TrackingErrorLoop(nominal, p, p_actual, controller, smc, drive=drive)
        grid = jnp.linspace(0.0, t1, self.envelope_points)
        saveat = diffrax.SaveAt(subs=[
            diffrax.SubSaveAt(steps=True, fn=loop.observe), diffrax.SubSaveAt(t1=True),
            diffrax.SubSaveAt(ts=grid, fn=loop.observe),
        ])  # fmt: skip
        sol = solve_loop(loop, (e0, edot0), t1, saveat=saveat, rtol=rtol, atol=atol,
                         dt0=ERROR_DT0, max_steps=self.max_steps)  # fmt: skip
        ts, at_steps = sol.ts[0], sol.ys[0]
        filled = jnp.isfinite(ts)
        per = jnp.max(jnp.where(filled[:, None], at_steps, -jnp.inf), axis=0)
        theta_T = sol.ys[1][0][-1] + nominal.ys[0][-1]
        out = {k: per[i] for i, k in enumerate(TRACKING_STATS)}
        out["final_error"] = jnp.max(jnp.abs(theta_T - theta_f))
        out["success"] = sol.result == diffrax.RESULTS.successful
        out["steps"] = sol.stats["num_steps"]
        inside = (at_steps[:, 0] <= smc.bound_e) & (at_steps[:, 1] <= smc.bound_edot)
        last = jnp.max(jnp.where(filled & ~inside, jnp.arange(len(ts)), -1))
        after = jnp.minimum(last + 1, jnp.sum(filled) - 1)
        out["bounds_time"] = jnp.where(last < 0, 0.0, ts[jnp.maximum(after, 0)])
        out["on_nominal"] = jnp.all(e0 == 0) & jnp.all(edot0 == 0)
        for k in ENVELOPES:
            out[f"series_{k}"] = sol.ys[2][:, TRACKING_STATS.index(_SERIES[k])]
        return out
