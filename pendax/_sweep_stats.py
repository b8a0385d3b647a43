r"""The reductions of a Monte-Carlo sweep: per-chunk results, running statistics and
log-binned histograms and envelopes, the same whatever the chunking (`pendax._sweeps` runs the
sweep; this module only reduces what it hands over).

- `SweepChunk`: one chunk's per-sample parameters, statistics and series on the envelope grid.
- `SweepStats`: running reductions (counts, maxima, the failures, the worst sample, histograms
  of the per-sample maxima and envelopes over time), with no per-sample array; picklable, so a
  sweep can be checkpointed and resumed.
- `SweepResult`: the per-sample arrays of an in-memory sweep.
- `LogHistogram`, `LogEnvelope`: counts on a fixed log grid (one distribution; one
  distribution at each time of a fixed grid), exact extremes.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["LogHistogram", "LogEnvelope", "SweepChunk", "SweepStats", "SweepResult"]

FAILED_KEPT = 50
"""How many failed samples (the first) a summary lists with their parameters."""
QUANTILES = (0.5, 0.9, 0.99, 1.0)
HISTOGRAMS = ("max_abs_e", "max_abs_edot", "beta_required")
"""The stats a `SweepStats` histograms (over the successful samples)."""
MAXIMA = ("max_norm_s", "beta_required", "peak_abs_Qu", "bounds_time")
"""The stats whose maximum over the successful samples a summary reports."""
ENVELOPES = ("abs_e", "abs_edot", "beta_required")
r"""The series a sweep records at every time of its envelope grid, per sample: max over the
bodies of $|e_{a,i}|$ and $|\dot e_{a,i}|$, and the right side of Eq. (53)."""


class _LogGrid:
    """A fixed log grid of `PER_DECADE` bins per decade over [10^LOW, 10^HIGH] (values beyond
    clamp to the end bins), shared by `LogHistogram` and `LogEnvelope`."""

    PER_DECADE: int
    LOW: int
    HIGH: int

    @property
    def _bins(self) -> int:
        return (self.HIGH - self.LOW) * self.PER_DECADE

    def _bin(self, x):
        e = np.log10(np.clip(x, 10.0**self.LOW, 10.0**self.HIGH))
        return np.minimum(((e - self.LOW) * self.PER_DECADE).astype(np.int64), self._bins - 1)

    def edge(self, k):
        """The lower edge of grid bin `k`."""
        return 10.0 ** (self.LOW + np.asarray(k) / self.PER_DECADE)

    def quantile(self, q: float):
        """NumPy's (linear) quantile with each value replaced by the upper edge of its bin: at or
        above the exact quantile by at most one bin; q = 1 gives the exact max."""
        h = (self.count - 1) * q
        lo, hi = self._value(math.floor(h)), self._value(math.ceil(h))
        return lo + (h - math.floor(h)) * (hi - lo)


class LogHistogram(_LogGrid):
    """Counts of values on a fixed log grid, `PER_DECADE` bins per decade over [1e-300, 1e300]
    (values beyond clamp to the end bins, NaN counts as +inf), with the exact min and max:
    accumulated chunk by chunk (`add`), the same whatever the chunking. `quantile` is at most
    one bin (2.3 %) above the exact one."""

    PER_DECADE = 100
    LOW, HIGH = -300, 300

    def __init__(self):
        self.counts = np.zeros(self._bins, np.int64)
        self.min, self.max = math.inf, -math.inf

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

    def coarse(self, lo: float, hi: float, bins: int = 39) -> tuple[np.ndarray, np.ndarray]:
        """`(edges, counts)` over [lo, hi] in at most `bins` bins, each a run of whole grid bins
        (exact counts of what falls in them)."""
        a, b = int(self._bin(lo)), int(self._bin(hi)) + 1
        starts = np.arange(a, b, max(1, math.ceil((b - a) / bins)))
        return self.edge(np.append(starts, b)), np.add.reduceat(self.counts[a:b], starts - a)


class LogEnvelope(_LogGrid):
    """The distribution over samples of a series on a fixed time grid `times`: at each time,
    counts on a log grid of `PER_DECADE` bins per decade over [1e-30, 1e10] (values beyond clamp
    to the end bins, NaN counts as +inf), with the exact maximum; accumulated chunk by chunk
    (`add`), the same whatever the chunking, in memory independent of the sample count.
    `quantile` gives one value a time, at most one bin (12 %) above the exact one."""

    PER_DECADE = 20
    LOW, HIGH = -30, 10

    def __init__(self, times):
        self.times = np.asarray(times, np.float64)
        self.counts = np.zeros((len(self.times), self._bins), np.int64)
        self.max = np.full(len(self.times), -np.inf)

    @property
    def count(self) -> int:
        return int(self.counts[0].sum()) if len(self.times) else 0

    def add(self, x) -> None:
        """Add samples `x` of shape `(samples, len(times))`."""
        x = np.asarray(x, np.float64)
        if not len(x):
            return
        x = np.where(np.isnan(x), np.inf, x)
        k = self._bin(x)
        np.add.at(self.counts, (np.broadcast_to(np.arange(len(self.times)), k.shape), k), 1)
        self.max = np.maximum(self.max, x.max(axis=0))

    def _value(self, rank: int) -> np.ndarray:
        k = np.argmax(np.cumsum(self.counts, axis=1) >= rank + 1, axis=1)
        return np.minimum(self.edge(k + 1), self.max)


def _bands(times, quantile) -> dict:
    """The envelope bands (JSON-ready): `t` and, per series, `q50`, `q90`, `q99`, `q100`."""
    return {"t": np.asarray(times).tolist(),
            **{k: {f"q{int(q * 100)}": quantile(k, q).tolist() for q in QUANTILES}
               for k in ENVELOPES}}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class SweepChunk:
    """One chunk's results, handed to a sweep's `sink` as the chunk finishes: samples `start`,
    `start + 1`, ... (`indices`), `params[name]` `(len, ...)` and `stats[name]` `(len,)` as in
    `SweepResult`; `series[name]` `(len, len(times))`, the `ENVELOPES` on the grid `times`."""

    start: int
    params: dict
    stats: dict
    series: dict = dataclasses.field(default_factory=dict)
    times: np.ndarray | None = None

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
class _SweepRun:
    """What `SweepStats` and `SweepResult` both carry besides the samples: the Eq. (45) bounds
    `bound_e`, `bound_edot` and the add-on's `beta`, `eps` the sweep checked; the wall time
    (compilation included), devices, processes and lanes it ran on; the time and sample count
    of its first round (compilation included), from which the steady rate is taken."""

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


@dataclasses.dataclass
class SweepStats(_SweepRun):
    """Running reductions of a sweep, updated chunk by chunk (`add`): everything `summary()` and
    `pendax.plots.plot_sweep` need, with no per-sample array (what a streamed sweep returns).
    Counts, maxima, the first `FAILED_KEPT` failures and the worst (successful) sample are
    exact; quantiles come from the `LogHistogram`s of `HISTOGRAMS`, the bands over time from the
    `LogEnvelope`s of `ENVELOPES` (over the successful samples). A failed sample counts as out
    of bounds and is never the worst sample (`worst_sample` is None if none succeeded). `total`
    is the sweep's planned sample count; a `SweepStats` with `samples < total` is a checkpoint
    that `sweep(..., resume=)` continues (it pickles)."""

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
    total: int = 0
    envelopes: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def of(cls, result: SweepResult) -> SweepStats:
        """The reductions of an in-memory result (its arrays taken as one chunk)."""
        r = result
        run = {f.name: getattr(r, f.name) for f in dataclasses.fields(_SweepRun)}
        stats = cls(**run, total=r.samples)
        stats.add(SweepChunk(0, r.params, r.stats, r.series, r.times))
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
        if chunk.series:
            for k in ENVELOPES:
                if k not in self.envelopes:
                    self.envelopes[k] = LogEnvelope(chunk.times)
                self.envelopes[k].add(chunk.series[k][ok])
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

    def envelope(self, key: str, q: float) -> tuple[np.ndarray, np.ndarray]:
        """`(times, values)`: at each time of the envelope grid, the quantile `q` over the
        successful samples of series `key` (one of `ENVELOPES`; `LogEnvelope.quantile`)."""
        env = self.envelopes[key]
        return env.times, env.quantile(q)

    def _envelopes(self) -> dict | None:
        env = next(iter(self.envelopes.values()), None)
        if env is None or not env.count:
            return None
        bands = _bands(env.times, lambda k, q: self.envelope(k, q)[1])
        return {**bands, "quantiles": f"from log bins ({LogEnvelope.PER_DECADE} per decade): "
                "at most 12 % above the exact value; q100 exact"}  # fmt: skip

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
            "bounds_time_max": self.maxima.get("bounds_time"),
            "envelopes": self._envelopes(),
        }


@dataclasses.dataclass(kw_only=True)
class SweepResult(_SweepRun):
    """Per-sample results of a sweep (NumPy arrays of length `samples`) and what produced them.

    `params[name]` `(samples, n)`: the sampled parameters; `stats[name]` `(samples,)`:
    `success`, `max_abs_e`, `max_abs_edot`, `within_bounds`, `max_norm_s`, `beta_required`,
    `peak_abs_Qu`, `final_error`, `steps`, `bounds_time` (the first accepted step from which
    both Eq. (45) bounds hold at every step; 0 if throughout). `within_bounds` is False for a failed
    sample (its maxima cover only the steps it took). `series[name]` `(samples, len(times))`:
    the `ENVELOPES` on the envelope grid `times`. The sweep's bounds and run come first, as for
    `SweepStats` (`bound_e, bound_edot, beta, eps, wall_time_s, devices, processes, lanes,
    first_round_s, first_round_samples`); `params`, `stats`, `series` and `times` are keywords.
    """

    params: dict
    stats: dict
    series: dict = dataclasses.field(default_factory=dict)
    times: np.ndarray | None = None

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
        if s["envelopes"] is not None:
            x = lambda k, q: np.quantile(self.series[k][ok], q, axis=0)
            s["envelopes"] = {**_bands(self.times, x), "quantiles": "exact"}
        return s

    def envelope(self, key: str, q: float) -> tuple[np.ndarray, np.ndarray]:
        """`(times, values)`: the exact quantile `q` over the successful samples of series
        `key` at each time of the envelope grid."""
        return self.times, np.quantile(self.series[key][self.stats["success"]], q, axis=0)
