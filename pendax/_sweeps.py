r"""Monte-Carlo sweeps over uncertain actual systems (Sect. 4.2 at scale).

The paper shows one draw of ten densities and claims the add-on works for every density in
7850 ± 150 kg/m³. A sweep draws thousands of actual pendulums from an `UncertaintyModel`,
simulates each against the nominal system and reports per-sample tracking statistics.

**Formulation.** The nominal closed loop is solved *once* (Rodas5P, dense output, tight
tolerance); every sample integrates only its tracking error (`TrackingErrorLoop`, 2n states).
Integrating the small error state keeps its ~1e-10 digits, which the actual state
$\theta_a \approx 3$ rad at rtol 1e-7 would lose (measured: 3e-8 of spurious error); the nominal
is fixed, so the error formulation's failure in a *coupled* solve does not arise. Per-sample
numbers agree with the coupled `simulate_uncertain` (max |e_a| 1.50303e-10 vs 1.50306e-10 on
one sample) and are taken at every accepted step of the error solve (`TrackingErrorLoop.observe`).

**Scale-out** (`pendax._distributed`): samples run in fixed-size chunks, each chunk split over
the local devices, every device running the same compiled `vmap` program, and across processes
with `jax.distributed`.

**Streaming.** Each finished chunk goes to a `sink` as a `SweepChunk` and the engine keeps
nothing of it, so memory is bounded by the chunk whatever the sample count; `SweepStats` holds
the running reductions the summary and the histograms need. Without a sink the chunks are
collected into a `SweepResult` (per-sample arrays in memory).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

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
from ._control import LyapunovController, SlidingModeController
from ._distributed import (
    LANES,
    chunk_fill,
    chunk_indices,
    device_map,
    gather_chunks,
    process_chunks,
    sweep_plan,
)
from ._pendulum import Pendulum
from ._simulate import _check_controller, _check_tolerances, _state_vector
from ._uncertainty import UncertaintyModel

__all__ = [
    "LogHistogram", "SweepChunk", "SweepResult", "SweepStats", "solve_nominal_dense", "sweep",
    "sweep_pendulums",
]  # fmt: skip

FAILED_KEPT = 50
"""How many failed samples (the first) a summary lists with their parameters."""
QUANTILES = (0.5, 0.9, 0.99, 1.0)
HISTOGRAMS = ("max_abs_e", "max_abs_edot", "beta_required")
"""The stats a `SweepStats` histograms (over the successful samples)."""
MAXIMA = ("max_norm_s", "beta_required", "peak_abs_Qu")
"""The stats whose maximum over the successful samples a summary reports."""


def solve_nominal_dense(
    p: Pendulum, controller: LyapunovController, theta0: ArrayLike, t1: float, rtol: float,
    atol: float, max_steps: int = 100_000,
) -> diffrax.Solution:  # fmt: skip
    """The nominal closed loop solved once with dense output (the sweep's reference run)."""
    theta0 = jnp.asarray(theta0, jnp.float64)
    sol = _nominal_dense(NominalLoop(p, controller), theta0, t1, rtol, atol, max_steps)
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


@dataclasses.dataclass(frozen=True)
class _TrackOne:
    """One sample's tracking-error solve and its per-sample statistics (hashable: the compiled
    chunk program is cached on it)."""

    t1: float
    rtol: float
    atol: float
    max_steps: int

    def __call__(self, shared, p_actual):
        nominal, p, controller, smc, theta_f = shared
        loop = TrackingErrorLoop(nominal, p, p_actual, controller, smc)
        z = jnp.zeros_like(p.m)
        saveat = diffrax.SaveAt(
            subs=[diffrax.SubSaveAt(steps=True, fn=loop.observe), diffrax.SubSaveAt(t1=True)]
        )
        sol = solve_loop(loop, (z, z), self.t1, saveat=saveat, rtol=self.rtol, atol=self.atol,
                         dt0=ERROR_DT0, max_steps=self.max_steps)  # fmt: skip
        filled = jnp.isfinite(sol.ts[0])[:, None]
        per = jnp.max(jnp.where(filled, sol.ys[0], -jnp.inf), axis=0)
        theta_T = sol.ys[1][0][-1] + nominal.ys[0][-1]
        out = {k: per[i] for i, k in enumerate(TRACKING_STATS)}
        out["final_error"] = jnp.max(jnp.abs(theta_T - theta_f))
        out["success"] = sol.result == diffrax.RESULTS.successful
        out["steps"] = sol.stats["num_steps"]
        return out


class LogHistogram:
    """Counts of values on a fixed log grid, `PER_DECADE` bins per decade over [1e-300, 1e300]
    (values beyond clamp to the end bins, NaN counts as +inf), with the exact min and max:
    accumulated chunk by chunk (`add`), the same whatever the chunking."""

    PER_DECADE = 100
    LOW, HIGH = -300, 300

    def __init__(self):
        self.counts = np.zeros((self.HIGH - self.LOW) * self.PER_DECADE, np.int64)
        self.min, self.max = math.inf, -math.inf

    def _bin(self, x):
        e = np.log10(np.clip(x, 10.0**self.LOW, 10.0**self.HIGH))
        return np.minimum(((e - self.LOW) * self.PER_DECADE).astype(np.int64), len(self.counts) - 1)

    def edge(self, k):
        """The lower edge of grid bin `k`."""
        return 10.0 ** (self.LOW + np.asarray(k) / self.PER_DECADE)

    def add(self, x) -> None:
        x = np.asarray(x, np.float64)
        if x.size:
            x = np.where(np.isnan(x), np.inf, x)
            np.add.at(self.counts, self._bin(x), 1)
            self.min, self.max = min(self.min, float(x.min())), max(self.max, float(x.max()))

    @property
    def count(self) -> int:
        return int(self.counts.sum())

    def _value(self, rank: int) -> float:
        """The upper edge of the bin holding the value of `rank` (from 0), capped at the max."""
        k = int(np.searchsorted(np.cumsum(self.counts), rank + 1))
        return min(float(self.edge(k + 1)), self.max)

    def quantile(self, q: float) -> float:
        """NumPy's (linear) quantile with each value replaced by the upper edge of its bin: at or
        above the exact quantile by at most one bin (2.3 %); q = 1 gives the exact max."""
        h = (self.count - 1) * q
        lo, hi = self._value(math.floor(h)), self._value(math.ceil(h))
        return lo + (h - math.floor(h)) * (hi - lo)

    def coarse(self, lo: float, hi: float, bins: int = 39) -> tuple[np.ndarray, np.ndarray]:
        """`(edges, counts)` over [lo, hi] in at most `bins` bins, each a run of whole grid bins
        (exact counts of what falls in them)."""
        a, b = int(self._bin(lo)), int(self._bin(hi)) + 1
        starts = np.arange(a, b, max(1, math.ceil((b - a) / bins)))
        return self.edge(np.append(starts, b)), np.add.reduceat(self.counts[a:b], starts - a)


@dataclasses.dataclass(frozen=True)
class SweepChunk:
    """One chunk's results, handed to a sweep's `sink` as the chunk finishes: samples `start`,
    `start + 1`, ... (`indices`), `params[name]` `(len, ...)` and `stats[name]` `(len,)` as in
    `SweepResult`."""

    start: int
    params: dict
    stats: dict

    def __len__(self) -> int:
        return len(self.stats["success"])

    @property
    def indices(self) -> np.ndarray:
        return np.arange(self.start, self.start + len(self))

    def records(self) -> np.ndarray:
        """One record per sample (a structured array): fields `param_<name>`, then the stats;
        the rows of `pendax sweep`'s `samples.npy`."""
        cols = {**{f"param_{k}": v for k, v in self.params.items()}, **self.stats}
        rec = np.empty(len(self), [(k, v.dtype, v.shape[1:]) for k, v in cols.items()])
        for k, v in cols.items():
            rec[k] = v
        return rec

    def sample(self, i: int) -> dict:
        """Sample `i` of the chunk (from 0): its global index and parameters (JSON-ready)."""
        return {"index": self.start + int(i), **{k: v[i].tolist() for k, v in self.params.items()}}


@dataclasses.dataclass
class SweepStats:
    """Running reductions of a sweep, updated chunk by chunk (`add`): everything `summary()` and
    `pendax.plots.plot_sweep` need, with no per-sample array (what a streamed sweep returns).
    Counts, maxima, the first `FAILED_KEPT` failures and the worst (successful) sample are
    exact; quantiles come from the `LogHistogram`s of `HISTOGRAMS`. A failed sample counts as
    out of bounds and is never the worst sample (`worst_sample` is None if none succeeded)."""

    bound_e: float
    bound_edot: float
    beta: float
    eps: float
    wall_time_s: float = 0.0
    devices: int = 0
    processes: int = 0
    lanes: int = 0
    first_round_s: float = 0.0
    first_round_samples: int = 0
    samples: int = 0
    succeeded: int = 0
    within_bounds: int = 0
    beta_guaranteed: int = 0
    failed_samples: list = dataclasses.field(default_factory=list)
    maxima: dict = dataclasses.field(default_factory=dict)
    worst_sample: dict | None = None
    worst_score: float = -math.inf
    histograms: dict = dataclasses.field(
        default_factory=lambda: {k: LogHistogram() for k in HISTOGRAMS}
    )

    @classmethod
    def of(cls, result: SweepResult) -> SweepStats:
        """The reductions of an in-memory result (its arrays taken as one chunk)."""
        r = result
        stats = cls(r.bound_e, r.bound_edot, r.beta, r.eps, r.wall_time_s, r.devices, r.processes,
                    r.lanes, r.first_round_s, r.first_round_samples)  # fmt: skip
        stats.add(SweepChunk(0, r.params, r.stats))
        return stats

    def add(self, chunk: SweepChunk) -> None:
        st = chunk.stats
        ok = st["success"]
        self.samples += len(chunk)
        self.succeeded += int(ok.sum())
        self.within_bounds += int(st["within_bounds"].sum())  # False for a failed sample
        self.beta_guaranteed += int(((st["beta_required"] <= self.beta) & ok).sum())
        room = FAILED_KEPT - len(self.failed_samples)
        self.failed_samples += [chunk.sample(i) for i in np.flatnonzero(~ok)[:room]]
        if ok.any():
            for k in MAXIMA:
                self.maxima[k] = max(self.maxima.get(k, -math.inf), float(np.max(st[k][ok])))
        for k, h in self.histograms.items():
            h.add(st[k][ok])
        # the worst sample: the first successful one of the largest
        # max(|e_a|/bound_e, |edot_a|/bound_edot) (NaN as +inf); failures are listed apart
        score = np.maximum(st["max_abs_e"] / self.bound_e, st["max_abs_edot"] / self.bound_edot)
        score = np.where(ok, np.where(np.isnan(score), np.inf, score), -np.inf)
        w = int(np.argmax(score))
        if ok[w] and score[w] > self.worst_score:
            self.worst_score = float(score[w])
            self.worst_sample = {**chunk.sample(w), **{k: v[w].item() for k, v in st.items()}}

    @property
    def within_bounds_fraction(self) -> float:
        return self.within_bounds / self.samples

    def histogram(self, key: str) -> LogHistogram:
        """The histogram of stat `key` (one of `HISTOGRAMS`) over the successful samples."""
        return self.histograms[key]

    def summary(self) -> dict:
        """The numbers a user reads at a glance (JSON-serialisable); the quantiles of max |e_a|
        and max |ė_a| are `LogHistogram.quantile`s (key `quantiles` says so)."""
        n, wall = self.samples, self.wall_time_s

        def quant(key):
            h = self.histograms[key]
            return {f"q{int(q * 100)}": h.quantile(q) for q in QUANTILES} if h.count else {}

        return {
            "samples": n,
            "succeeded": self.succeeded,
            "failed": n - self.succeeded,
            "failed_samples": list(self.failed_samples),
            "within_bounds_fraction": self.within_bounds_fraction,
            "bound_e": self.bound_e,
            "bound_edot": self.bound_edot,
            "max_abs_e_quantiles": quant("max_abs_e"),
            "max_abs_edot_quantiles": quant("max_abs_edot"),
            "quantiles": f"from log bins ({LogHistogram.PER_DECADE} per decade): at most 2.3 % "
            "above the exact value; q100 exact",
            "max_norm_s_max": self.maxima.get("max_norm_s"),
            "worst_sample": self.worst_sample,
            "beta": self.beta,
            "beta_required_max": self.maxima.get("beta_required"),
            "beta_guaranteed_fraction": self.beta_guaranteed / n,
            "peak_abs_Qu_max": self.maxima.get("peak_abs_Qu"),
            "wall_time_s": wall,
            "samples_per_second": n / wall if wall > 0 else None,
            "first_round_s": self.first_round_s,
            "steady_samples_per_second": (
                (n - self.first_round_samples) / (wall - self.first_round_s)
                if n > self.first_round_samples and wall > self.first_round_s
                else None
            ),
            "devices": self.devices,
            "processes": self.processes,
            "lanes": self.lanes,
        }


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """Per-sample results of a sweep (NumPy arrays of length `samples`) and what produced them.

    `params[name]` `(samples, n)`: the sampled parameters; `stats[name]` `(samples,)`:
    `success`, `max_abs_e`, `max_abs_edot`, `within_bounds`, `max_norm_s`, `beta_required`,
    `peak_abs_Qu`, `final_error`, `steps`. `within_bounds` is False for a failed sample (its
    maxima cover only the steps it took).
    """

    params: dict
    stats: dict
    bound_e: float
    bound_edot: float
    beta: float
    eps: float
    wall_time_s: float
    devices: int
    processes: int
    lanes: int = 0
    first_round_s: float = 0.0
    first_round_samples: int = 0

    @property
    def samples(self) -> int:
        return len(self.stats["success"])

    @property
    def succeeded(self) -> int:
        return int(self.stats["success"].sum())

    @property
    def within_bounds_fraction(self) -> float:
        return float(np.mean(self.stats["within_bounds"]))

    def histogram(self, key: str) -> LogHistogram:
        """The `LogHistogram` of stat `key` over the successful samples."""
        h = LogHistogram()
        h.add(self.stats[key][self.stats["success"]])
        return h

    def summary(self) -> dict:
        """`SweepStats.summary()` of these arrays, with exact quantiles."""
        s = SweepStats.of(self).summary()
        ok = self.stats["success"]
        for key in ("max_abs_e", "max_abs_edot"):
            x = self.stats[key][ok]
            s[f"{key}_quantiles"] = (
                {f"q{int(q * 100)}": float(np.quantile(x, q)) for q in QUANTILES} if len(x) else {}
            )
        s["quantiles"] = "exact"
        return s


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
    nominal system `p` under `controller` + `smc`, all starting at rest at `theta0`.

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
) -> SweepResult | SweepStats:
    """Simulate the batch `actuals` (a `Pendulum` whose arrays have a leading sample axis)
    against the nominal system; the engine behind `sweep`.

    Each chunk holds `chunk_size` samples *per device* (default 64; the last chunk is padded by
    repeating its last sample), and every device runs them through the one compiled program of
    `pendax._distributed.LANES` lanes (`pendax._distributed.device_map`), so a sample's draws,
    flags, step counts and numbers are bit-for-bit the same whatever the sample count, the chunk
    size, the device count and the process count; the result's `lanes` records the program's
    width. `chunk_size` is the unit of progress and streaming only. A sweep smaller than
    `chunk_size` × devices uses only as many devices as it fills. Under `jax.distributed` each
    process runs every `process_count`-th chunk, and each round of
    chunks is all-gathered. Failures (`throw=False` per sample) are counted and reported with
    their parameters. `callback(done, total, elapsed_s)` follows this process's samples: after
    each of its chunks, `done` of its `total` samples (padding apart) are finished.

    Without `sink`, returns a `SweepResult` (per-sample arrays in memory). With it,
    `sink(SweepChunk)` receives every chunk in sample order as it finishes (on every process)
    and the engine keeps none, so memory is bounded by the chunk whatever the sample count;
    returns the `SweepStats`.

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
                sink=sink)  # fmt: skip


def _run(p, controller, smc, theta0, samples, draw, sink=None, **kwargs):
    """`_sweep` into `sink` and its `SweepStats`, or, without a sink, into a `SweepResult`."""
    if sink is not None and not callable(sink):
        raise ValueError(f"sink: must be callable (it receives each SweepChunk), got {sink!r}.")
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
        return SweepResult(cat("params"), cat("stats"), **bounds, wall_time_s=wall, devices=nd,
                           processes=jax.process_count(), lanes=lanes, first_round_s=first[0],
                           first_round_samples=first[1])  # fmt: skip
    stats = SweepStats(**bounds, processes=jax.process_count())

    def both(chunk):
        stats.add(chunk)
        sink(chunk)

    wall, nd, lanes, first = _sweep(p, controller, smc, theta0, samples, draw, both, **kwargs)
    stats.wall_time_s, stats.devices, stats.lanes = wall, nd, lanes
    stats.first_round_s, stats.first_round_samples = first
    return stats


def _sweep(
    p, controller, smc, theta0, samples: int, draw: Callable, sink: Callable, *, t1: float = 25.0,
    rtol: float = 1e-7, atol: float = 1e-14, nominal_rtol: float = 1e-10,
    nominal_atol: float = 1e-12, chunk_size: int | None = None, max_steps: int = 20_000,
    devices: list | None = None, progress: bool = False, callback: Callable | None = None,
) -> tuple[float, int, int, tuple[float, int]]:  # fmt: skip
    """The engine of `sweep` and `sweep_pendulums`: `draw(indices) -> (values, actuals)` gives
    the samples of one chunk, `sink(SweepChunk)` takes its results; returns the wall time, the
    device count, the lane count and (time, samples) at the end of the first round of chunks
    (the nominal solve and the compilation are in that time)."""
    devices = list(jax.local_devices() if devices is None else devices)
    per, nd, n_chunks = sweep_plan(samples, chunk_size, len(devices))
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
    run = device_map(_TrackOne(float(t1), float(rtol), float(atol), int(max_steps)), tuple(devices))
    shared = (nominal, p, controller, smc, theta_f)

    def compute(c):
        values, sub = draw(chunk_indices(c, chunk, samples))
        out = run(shared, sub)
        out.update({f"param_{k}": v for k, v in values.items()})
        return jax.tree_util.tree_map(np.asarray, out)

    sizes = [chunk_fill(c, chunk, samples) for c in mine]  # this process's samples a chunk
    total = sum(sizes)
    bar = None
    if progress:
        bar = tqdm(total=total, unit="sample", desc="sweep")
    # round r: process q runs chunk r * pcount + q; a process without one in the last round
    # recomputes the last chunk as its stand-in in the all-gather (it would wait there anyway)
    for r in range(math.ceil(n_chunks / pcount)):
        out = compute(mine[r] if r < len(mine) else n_chunks - 1)
        el = time.perf_counter() - t_start
        done = sum(sizes[: r + 1])
        if r < len(mine) and bar is not None:
            bar.update(sizes[r])
            bar.set_postfix(samples_per_s=f"{done / el:.2f}")
        if r < len(mine) and callback is not None:
            callback(done, total, el)
        got = gather_chunks({k: v[None] for k, v in out.items()}, pcount)  # (pcount, chunk)
        for q, c in enumerate(range(r * pcount, min((r + 1) * pcount, n_chunks))):
            sink(_chunk(c, chunk, samples, {k: v[q] for k, v in got.items()}, smc))
        if r == 0:
            first = (
                time.perf_counter() - t_start,
                sum(chunk_fill(c, chunk, samples) for c in range(min(pcount, n_chunks))),
            )
    if bar is not None:
        bar.close()
    return time.perf_counter() - t_start, nd, LANES, first


def _chunk(c: int, chunk: int, samples: int, out: dict, smc) -> SweepChunk:
    """The `SweepChunk` of chunk `c` from its raw results `out` (`chunk` samples, the
    padding dropped)."""
    size = chunk_fill(c, chunk, samples)
    params = {k[len("param_") :]: v[:size] for k, v in out.items() if k.startswith("param_")}
    stats = {k: v[:size] for k, v in out.items() if not k.startswith("param_")}
    stats["success"] = stats["success"].astype(bool)
    # a failed sample's maxima cover only the steps it took: never within bounds
    stats["within_bounds"] = (
        stats["success"]
        & (stats["max_abs_e"] <= float(smc.bound_e))
        & (stats["max_abs_edot"] <= float(smc.bound_edot))
    )
    return SweepChunk(c * chunk, params, stats)
