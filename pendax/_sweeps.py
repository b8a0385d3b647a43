r"""Monte-Carlo sweeps over uncertain actual systems (Sect. 4.2 at scale).

The paper shows one draw of ten densities and claims the add-on works for every density in
7850 ± 150 kg/m³. A sweep draws thousands of actual pendulums from an `UncertaintyModel`,
simulates each against the nominal system and reports per-sample tracking statistics.

**Formulation.** The nominal closed loop is solved *once* (Rodas5P, dense output, tight
tolerance); every sample integrates only its tracking error (`TrackingErrorLoop`, 2n states).
Integrating the small error state keeps its ~1e-10 digits, which the actual state
$\theta_a \approx 3$ rad at rtol 1e-7 would lose (measured: 3e-8 of spurious error); the nominal
is fixed, so the error formulation's failure in a *coupled* solve does not arise. Per-sample
numbers agree with the coupled `simulate_uncertain` (sample 0 of seed 0, case i, 25 s: max
|e_a| 1.19945e-10 vs 1.19932e-10, β required 66.18 vs 66.13) and are taken at every accepted
step of the error solve (`TrackingErrorLoop.observe`), reduced in the solver state as the solve
goes (`pendax._solver.recording.Recording`: under `vmap`, diffrax's save buffers were copied at
every step, 3/4 of a chunk's time).
What a sample reads off the nominal run (its state, $Q^C$ and accelerations) is tabulated once
for all samples (`pendax._nominal_drive.tabulate_drive`), so no lane evaluates the controller
(on that sample the exact route gives max |e_a| 3e-10 and β 2e-9 relative away).

**Scale-out** (`pendax._distributed`): samples run in fixed-size chunks, each chunk split over
the local devices, every device running the same compiled `vmap` program, and across processes
with `jax.distributed`.

**Streaming.** Each finished chunk goes to a `sink` as a `SweepChunk` and the engine keeps
nothing of it, so memory is bounded by the chunk whatever the sample count; `SweepStats`
(`pendax._sweep_stats`) holds the running reductions the summary, the histograms and the
envelopes over time need. Without a sink the chunks are collected into a `SweepResult`
(per-sample arrays in memory).

**Faults.** With a `checkpoint`, the running `SweepStats` is handed over after every chunk;
`resume=` continues from it, after its samples, and ends with the uninterrupted sweep's
numbers, because a sample's result never depends on the chunking. A peer process that dies
under `jax.distributed` ends the survivors' all-gather with a `RuntimeError`, never a hang.

**Uncertain start** (Remark 5): a model with `theta0`/`thetadot0` fields starts each actual
system off the nominal one, at $e_a(0) \ne 0$; the Eq. (45) bounds then hold only
asymptotically, so `within_bounds` asks that they hold from some step before $t_1$ on
(`bounds_time`: the first accepted step after the last one at which a bound is exceeded),
not throughout.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike
from tqdm.auto import tqdm

from ._closed_loop import (
    ERROR_DT0,
    TRACKING_STATS,
    NominalLoop,
    TrackingErrorLoop,
    solve_loop,
)
from ._control import LyapunovController, SlidingModeController, exportable
from ._distributed import (
    LANES,
    chunk_fill,
    chunk_indices,
    device_map,
    gather_chunks,
    process_chunks,
    resolve_threads,
    sweep_plan,
)
from ._nominal_drive import tabulate_drive
from ._pendulum import Pendulum
from ._simulate import _check_controller, _check_tolerances, _state_vector
from ._solver import Rodas5P
from ._solver.recording import Recording
from ._sweep_stats import (
    ENVELOPES,
    FAILED_KEPT,
    HISTOGRAMS,
    MAXIMA,
    QUANTILES,
    LogEnvelope,
    LogHistogram,
    SweepChunk,
    SweepResult,
    SweepStats,
)
from ._uncertainty import UncertaintyModel

__all__ = [
    "ENVELOPE_POINTS", "FAILED_KEPT", "HISTOGRAMS", "MAXIMA", "QUANTILES", "LogEnvelope",
    "LogHistogram", "SweepChunk", "SweepResult", "SweepStats", "solve_nominal_dense", "sweep",
    "sweep_pendulums",
]  # fmt: skip


def solve_nominal_dense(
    p: Pendulum, controller: LyapunovController, theta0: ArrayLike, t1: float, rtol: float,
    atol: float, max_steps: int = 100_000,
) -> diffrax.Solution:  # fmt: skip
    """The nominal closed loop solved once with dense output (the sweep's reference run)."""
    theta0 = jnp.asarray(theta0, jnp.float64)
    f64 = lambda x: jnp.asarray(x, jnp.float64)  # traced: a new horizon or tolerance reuses it
    sol = _nominal_dense(NominalLoop(p, controller), theta0, f64(t1), f64(rtol), f64(atol),
                         max_steps)  # fmt: skip
    if not bool(sol.result == diffrax.RESULTS.successful):
        raise RuntimeError(
            f"The nominal solve of the sweep failed: {diffrax.RESULTS[sol.result]} "
            "Try a larger max_steps."
        )
    return sol


@eqx.filter_jit
def _nominal_dense(loop, theta0, t1, rtol, atol, max_steps):
    return solve_loop(
        loop, (theta0, jnp.zeros_like(theta0)), t1, saveat=diffrax.SaveAt(dense=True, t1=True),
        rtol=rtol, atol=atol, max_steps=max_steps,
    )  # fmt: skip


# the TRACKING_STATS that the ENVELOPES follow over time
_SERIES = dict(abs_e="max_abs_e", abs_edot="max_abs_edot", beta_required="beta_required")
ENVELOPE_POINTS = 201
"""The times of a sweep's envelope grid (`numpy.linspace(0, t1, ENVELOPE_POINTS)`)."""


@dataclasses.dataclass(frozen=True)
class _TrackOne:
    """One sample's tracking-error solve and its per-sample statistics (hashable: the compiled
    chunk program is cached on it). The horizon and tolerances come traced in `shared`, so a
    new one does not compile a new program."""

    max_steps: int
    envelope_points: int = ENVELOPE_POINTS

    def __call__(self, shared, item):
        nominal, drive, p, controller, smc, theta_f, (t1, rtol, atol) = shared
        p_actual, e0, edot0 = item
        loop = TrackingErrorLoop(nominal, p, p_actual, controller, smc, drive=drive)
        observe = lambda t, y: loop.observe(t, y, None)

        def fold(acc, t, y):  # at every accepted step: the maxima, and bounds_time's bookkeeping
            top, since, was_out = acc
            v = observe(t, y)
            out = ~((v[0] <= smc.bound_e) & (v[1] <= smc.bound_edot))  # NaN is out
            return jnp.maximum(top, v), jnp.where(out | was_out, t, since), out

        acc0 = (jnp.full(len(TRACKING_STATS), -jnp.inf), jnp.zeros(()), jnp.zeros((), bool))
        grid = jnp.linspace(0.0, t1, self.envelope_points)
        solver = Recording(Rodas5P(), fold, acc0, grid)
        sol = solve_loop(loop, (e0, edot0), t1, solver=solver, rtol=rtol, atol=atol,
                         saveat=diffrax.SaveAt(t1=True, solver_state=True), dt0=ERROR_DT0,
                         max_steps=self.max_steps)  # fmt: skip
        rec = sol.solver_state
        top, since, _ = rec.acc
        theta_T = sol.ys[0][-1] + nominal.ys[0][-1]
        out = {k: top[i] for i, k in enumerate(TRACKING_STATS)}
        out["final_error"] = jnp.max(jnp.abs(theta_T - theta_f))
        out["success"] = sol.result == diffrax.RESULTS.successful
        out["steps"] = sol.stats["num_steps"]
        # the first accepted step after the last one at which an Eq. (45) bound is exceeded
        # (the last step if that is it; 0 if none is)
        out["bounds_time"] = since
        out["on_nominal"] = jnp.all(e0 == 0) & jnp.all(edot0 == 0)
        unreached = jnp.isinf(rec.on_grid[0][:, 0])[:, None]  # inf, as SubSaveAt(ts=) leaves
        on_grid = jnp.where(unreached, jnp.inf, jax.vmap(observe)(grid, rec.on_grid))
        for k in ENVELOPES:
            out[f"series_{k}"] = on_grid[:, TRACKING_STATS.index(_SERIES[k])]
        return out


def sweep(
    p: Pendulum,
    controller: LyapunovController,
    smc: SlidingModeController,
    theta0: ArrayLike,
    model: UncertaintyModel,
    samples: int,
    seed: int = 0,
    **kwargs,
) -> SweepResult | SweepStats:
    """Simulate `samples` actual pendulums drawn from `model` (seeded by `seed`) against the
    nominal system `p` under `controller` + `smc`. The nominal system starts at rest at
    `theta0`; each actual one there too, unless `model` draws its start (`theta0`,
    `thetadot0` fields: Remark 5, where the Eq. (45) bounds hold asymptotically).

    Sample `i` is drawn from `fold_in(PRNGKey(seed), i)`, so it is the same whatever the sample
    count, chunking, device or process count; each chunk draws its own samples. Keyword
    arguments as for `sweep_pendulums` (`sink=` streams the results instead of keeping them).
    """
    if not (isinstance(samples, int | np.integer) and samples > 0):
        raise ValueError(f"samples: must be a positive integer, got {samples!r}.")
    if not (isinstance(seed, int | np.integer) and 0 <= seed < 2**63):
        raise ValueError(f"seed: must be an integer in [0, 2**63), got {seed!r}.")
    key = jax.random.PRNGKey(seed)
    model.sample(key, p, 1)  # checks the model against p before any compute
    draw = lambda idx: model.sample_at(key, p, idx)
    return _run(p, controller, smc, theta0, int(samples), draw, **kwargs)


def sweep_pendulums(
    p: Pendulum,
    controller: LyapunovController,
    smc: SlidingModeController,
    theta0: ArrayLike,
    actuals: Pendulum,
    *,
    params: dict | None = None,
    t1: float = 25.0,
    rtol: float = 1e-7,
    atol: float = 1e-14,
    nominal_rtol: float = 1e-10,
    nominal_atol: float = 1e-12,
    chunk_size: int | None = None,
    max_steps: int = 20_000,
    devices: list | None = None,
    progress: bool = False,
    callback: Callable[[int, int, float], None] | None = None,
    sink: Callable[[SweepChunk], None] | None = None,
    checkpoint: Callable[[SweepStats], None] | None = None,
    resume: SweepStats | None = None,
    envelope_points: int = ENVELOPE_POINTS,
    threads: int | None = None,
) -> SweepResult | SweepStats:
    """Simulate the batch `actuals` (a `Pendulum` whose arrays have a leading sample axis)
    against the nominal system; the engine behind `sweep`.

    Each chunk holds `chunk_size` samples *per device* (default 64; the last chunk is padded by
    repeating its last sample), and every device runs them through the one compiled program of
    `pendax._distributed.LANES` lanes (`pendax._distributed.device_map`), so a sample's draws,
    flags, step counts and numbers are bit-for-bit the same whatever the sample count, the chunk
    size, the device count and the process count; the result's `lanes` records the program's
    width. Each device runs `threads` groups at once (default
    `pendax._distributed.host_threads`: the usable cores shared out among the devices), and
    the next chunks are computed while one is handed over; neither changes a number.
    `chunk_size` is the unit of progress and streaming only. A sweep smaller than
    `chunk_size` × devices uses only as many devices as it fills. Under `jax.distributed` each
    process runs every `process_count`-th chunk, and each round of
    chunks is all-gathered. Failures (`throw=False` per sample) are counted and reported with
    their parameters. `callback(done, total, elapsed_s)` follows this process's samples: after
    each of its chunks, `done` of its `total` samples (padding apart) are finished and
    handed to `sink` (and `checkpoint`).
    `params["theta0"]`, `params["thetadot0"]` `(samples, n)`, where given, are the actual
    systems' starts (default the nominal one).

    Without `sink`, returns a `SweepResult` (per-sample arrays in memory). With it,
    `sink(SweepChunk)` receives every chunk in sample order as it finishes (on every process)
    and the engine keeps none, so memory is bounded by the chunk whatever the sample count;
    returns the `SweepStats`. `checkpoint(stats)` then receives the running `SweepStats` after
    each chunk's `sink`; `resume=` such a checkpoint continues the sweep after its samples (into
    a copy of it), so a killed sweep loses nothing: the result is the uninterrupted one.

    Every sample also records the `ENVELOPES` at `envelope_points` equally spaced times of
    [0, t1] (`SweepChunk.series`), reduced to bands over time (`SweepStats.envelope`).

    `rtol`/`atol` apply to the error state (atol 1e-14 resolves errors of ~1e-10); the nominal
    solve uses `nominal_rtol`/`nominal_atol`, tight because the error dynamics are driven by its
    dense interpolant.
    """
    samples = int(jax.tree_util.tree_leaves(actuals)[0].shape[0])
    if actuals.m.ndim != 2 or actuals.m.shape[1] != p.n:
        raise ValueError(
            f"actuals: expected a batch of pendulums with n = {p.n}, got m of shape {actuals.m.shape}."
        )
    params = params or {}

    def draw(idx):
        pick = lambda x: x[idx]
        return {k: pick(v) for k, v in params.items()}, jax.tree_util.tree_map(pick, actuals)

    return _run(p, controller, smc, theta0, samples, draw, t1=t1, rtol=rtol, atol=atol,
                nominal_rtol=nominal_rtol, nominal_atol=nominal_atol, chunk_size=chunk_size,
                max_steps=max_steps, devices=devices, progress=progress, callback=callback,
                sink=sink, checkpoint=checkpoint, resume=resume,
                envelope_points=envelope_points, threads=threads)  # fmt: skip


def _run(p, controller, smc, theta0, samples, draw, sink=None, checkpoint=None, resume=None,
         **kwargs):  # fmt: skip
    """`_sweep` into `sink` and its `SweepStats`, or, without a sink, into a `SweepResult`."""
    if sink is not None and not callable(sink):
        raise ValueError(f"sink: must be callable (it receives each SweepChunk), got {sink!r}.")
    if checkpoint is not None and not callable(checkpoint):
        raise ValueError(f"checkpoint: must be callable (it receives the SweepStats), got "
                         f"{checkpoint!r}.")  # fmt: skip
    if (checkpoint is not None or resume is not None) and sink is None:
        raise ValueError("checkpoint, resume: need a sink (a streamed sweep).")
    if not isinstance(smc, SlidingModeController):
        raise ValueError(
            f"smc: must be a SlidingModeController (the add-on of Sect. 4 that each actual "
            f"system runs, and whose Eq. (45) bounds the sweep checks), got {type(smc).__name__}."
        )
    bounds = dict(bound_e=float(smc.bound_e), bound_edot=float(smc.bound_edot),
                  beta=float(smc.beta), eps=float(smc.eps))  # fmt: skip
    if sink is None:
        parts = []
        wall, nd, lanes, first = _sweep(p, controller, smc, theta0, samples, draw, parts.append,
                                        **kwargs)  # fmt: skip
        cat = lambda name: {k: np.concatenate([getattr(c, name)[k] for c in parts])
                            for k in getattr(parts[0], name)}  # fmt: skip
        return SweepResult(**bounds, wall_time_s=wall, devices=nd, processes=jax.process_count(),
                           lanes=lanes, first_round_s=first[0], first_round_samples=first[1],
                           params=cat("params"), stats=cat("stats"), series=cat("series"),
                           times=parts[0].times)  # fmt: skip
    if resume is None:
        stats = SweepStats(**bounds, processes=jax.process_count(), total=samples)
    else:
        stats = _resumed(resume, bounds, samples)
        if stats.samples == samples:
            return stats
    done, wall0 = stats.samples, stats.wall_time_s

    def both(chunk):
        stats.add(chunk)
        sink(chunk)
        if checkpoint is not None:
            checkpoint(stats)

    wall, nd, lanes, first = _sweep(p, controller, smc, theta0, samples, draw, both, start=done,
                                    **kwargs)  # fmt: skip
    stats.wall_time_s, stats.devices, stats.lanes = wall0 + wall, nd, lanes
    stats.processes = jax.process_count()
    if not done:
        stats.first_round_s, stats.first_round_samples = first
    return stats


def _resumed(resume, bounds: dict, samples: int) -> SweepStats:
    """A copy of the checkpoint `resume`, checked against this sweep."""
    if not isinstance(resume, SweepStats):
        raise ValueError(
            f"resume: must be a SweepStats (a checkpoint), got {type(resume).__name__}."
        )
    if resume.total != samples:
        raise ValueError(f"resume: the checkpoint is of a sweep of {resume.total} samples, this "
                         f"one has {samples}.")  # fmt: skip
    theirs = {k: getattr(resume, k) for k in bounds}
    if theirs != bounds:
        raise ValueError(f"resume: the checkpoint's add-on {theirs} is not this sweep's {bounds}.")
    return copy.deepcopy(resume)


def _sweep(
    p, controller, smc, theta0, samples: int, draw: Callable, sink: Callable, *, t1: float = 25.0,
    rtol: float = 1e-7, atol: float = 1e-14, nominal_rtol: float = 1e-10,
    nominal_atol: float = 1e-12, chunk_size: int | None = None, max_steps: int = 20_000,
    devices: list | None = None, progress: bool = False, callback: Callable | None = None,
    start: int = 0, envelope_points: int = ENVELOPE_POINTS, threads: int | None = None,
) -> tuple[float, int, int, tuple[float, int]]:  # fmt: skip
    """The engine of `sweep` and `sweep_pendulums`: `draw(indices) -> (values, actuals)` gives
    the samples, `sink(SweepChunk)` takes the results of the samples `start`, `start + 1`, ...
    chunk by chunk; returns the wall time, the device count, the lane count and (time, samples)
    at the end of the first round of chunks (the nominal solve and the compilation are in that
    time)."""
    if not (isinstance(envelope_points, int | np.integer) and envelope_points >= 2):
        raise ValueError(f"envelope_points: must be an integer >= 2, got {envelope_points!r}.")
    devices = list(jax.local_devices() if devices is None else devices)
    todo = samples - start
    per, nd, n_chunks = sweep_plan(todo, chunk_size, len(devices))
    depth = resolve_threads(threads, nd)
    _check_tolerances(rtol, atol, t1)
    devices = devices[:nd]
    chunk = per * nd
    theta0 = _state_vector("theta0", theta0, p.n)
    _check_controller(p, controller)
    theta_f = controller.V.theta_f
    theta_f = jnp.full(p.n, jnp.nan) if theta_f is None else jnp.broadcast_to(theta_f, (p.n,))
    t_start = time.perf_counter()
    nominal = solve_nominal_dense(p, controller, theta0, t1, nominal_rtol, nominal_atol)
    mine = process_chunks(n_chunks)
    pcount = jax.process_count()
    run = device_map(_TrackOne(int(max_steps), int(envelope_points)), tuple(devices), depth,
                     cache=exportable(controller))  # fmt: skip
    tol = tuple(jnp.asarray(x, jnp.float64) for x in (t1, rtol, atol))
    shared = (nominal, tabulate_drive(nominal, p, controller), p, controller, smc, theta_f, tol)
    times = np.linspace(0.0, float(t1), int(envelope_points))

    def compute(c):
        values, sub = draw(start + chunk_indices(c, chunk, todo))
        e0, edot0 = (jnp.asarray(values[k], jnp.float64) - x if k in values
                     else jnp.zeros((chunk, p.n), jnp.float64)
                     for k, x in (("theta0", theta0), ("thetadot0", 0.0)))  # fmt: skip
        out = run(shared, (sub, e0, edot0))
        out.update({f"param_{k}": v for k, v in values.items()})
        return jax.tree_util.tree_map(np.asarray, out)

    sizes = [chunk_fill(c, chunk, todo) for c in mine]  # this process's samples a chunk
    total = sum(sizes)
    bar = None
    if progress:
        bar = tqdm(total=total, unit="sample", desc="sweep")
    # round r: process q runs chunk r * pcount + q; a process without one in the last round
    # recomputes the last chunk as its stand-in in the all-gather (it would wait there anyway).
    # The next rounds' chunks are computed meanwhile, as many in all as each device runs groups
    # at once (`host_threads`), and taken in order.
    rounds = math.ceil(n_chunks / pcount)
    ahead = ThreadPoolExecutor(depth, thread_name_prefix="pendax-chunks")
    pending = {}
    try:
        for r in range(rounds):
            for q in range(r, min(r + depth, rounds)):
                if q not in pending:
                    pending[q] = ahead.submit(compute, mine[q] if q < len(mine) else n_chunks - 1)
            out = pending.pop(r).result()
            el = time.perf_counter() - t_start
            done = sum(sizes[: r + 1])
            try:
                got = gather_chunks({k: v[None] for k, v in out.items()}, pcount)  # (pcount, chunk)
            except Exception as err:  # the all-gather's transport failing: a peer is gone
                line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                raise RuntimeError(
                    f"sweep: another process of the sweep stopped or cannot be reached ({line}); "
                    f"the first {start + r * pcount * chunk} samples are complete. Restart every "
                    "process and resume (pendax sweep --resume)."
                ) from None
            for q, c in enumerate(range(r * pcount, min((r + 1) * pcount, n_chunks))):
                sink(_chunk(c, chunk, todo, start, {k: v[q] for k, v in got.items()}, times))
            # reported once the sink has its chunk: what the progress counts is written
            if r < len(mine) and bar is not None:
                bar.update(sizes[r])
                bar.set_postfix(samples_per_s=f"{done / el:.2f}")
            if r < len(mine) and callback is not None:
                callback(done, total, el)
            if r == 0:
                first = (
                    time.perf_counter() - t_start,
                    sum(chunk_fill(c, chunk, todo) for c in range(min(pcount, n_chunks))),
                )
    finally:
        ahead.shutdown(wait=False, cancel_futures=True)
    if bar is not None:
        bar.close()
    return time.perf_counter() - t_start, nd, LANES, first


def _chunk(c: int, chunk: int, todo: int, start: int, out: dict, times) -> SweepChunk:
    """The `SweepChunk` of chunk `c` (of size `chunk`, over the `todo` samples from `start`)
    from its raw results `out`, the padding dropped."""
    size = chunk_fill(c, chunk, todo)
    params = {k[len("param_") :]: v[:size] for k, v in out.items() if k.startswith("param_")}
    series = {k[len("series_") :]: v[:size] for k, v in out.items() if k.startswith("series_")}
    stats = {k: v[:size] for k, v in out.items() if not k.startswith(("param_", "series_"))}
    stats["success"] = ok = stats["success"].astype(bool)
    # started on the nominal state, the Eq. (45) bounds hold throughout; off it (Remark 5)
    # asymptotically: from some step before t1 on. Never for a failed sample (its maxima
    # cover only the steps it took).
    on_nominal = stats.pop("on_nominal").astype(bool)
    held = np.where(on_nominal, stats["bounds_time"] == 0, stats["bounds_time"] < times[-1])
    stats["within_bounds"] = ok & held
    return SweepChunk(start + c * chunk, params, stats, series, times)
