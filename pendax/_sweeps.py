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

**Scale-out** (`pendax._distributed`): samples run in fixed-size chunks (bounded memory for
any count), each chunk split over the local devices, every device running the same compiled
`vmap` program, and across processes with `jax.distributed`.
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

from ._closed_loop import TRACKING_STATS, NominalLoop, TrackingErrorLoop, solve_loop
from ._control import LyapunovController, SlidingModeController
from ._distributed import chunk_indices, device_map, gather_chunks, process_chunks
from ._pendulum import Pendulum
from ._simulate import _check_controller, _check_tolerances, _state_vector
from ._uncertainty import UncertaintyModel

__all__ = ["SweepResult", "solve_nominal_dense", "sweep", "sweep_pendulums"]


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
                         dt0=1e-6, max_steps=self.max_steps)  # fmt: skip
        filled = jnp.isfinite(sol.ts[0])[:, None]
        per = jnp.max(jnp.where(filled, sol.ys[0], -jnp.inf), axis=0)
        theta_T = sol.ys[1][0][-1] + nominal.ys[0][-1]
        out = {k: per[i] for i, k in enumerate(TRACKING_STATS)}
        out["final_error"] = jnp.max(jnp.abs(theta_T - theta_f))
        out["success"] = sol.result == diffrax.RESULTS.successful
        out["steps"] = sol.stats["num_steps"]
        return out


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """Per-sample results of a sweep (NumPy arrays of length `samples`) and what produced them.

    `params[name]` `(samples, n)`: the sampled parameters; `stats[name]` `(samples,)`:
    `success`, `max_abs_e`, `max_abs_edot`, `within_bounds`, `max_norm_s`, `beta_required`,
    `peak_abs_Qu`, `final_error`, `steps`.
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

    def summary(self) -> dict:
        """The numbers a user reads at a glance (JSON-serialisable)."""
        st = self.stats
        ok = st["success"]
        n = len(ok)
        qs = (0.5, 0.9, 0.99, 1.0)

        def quant(x):
            x = x[ok]
            return {f"q{int(q * 100)}": float(np.quantile(x, q)) for q in qs} if len(x) else {}

        failed = np.flatnonzero(~ok)
        score = np.where(
            ok,
            np.maximum(st["max_abs_e"] / self.bound_e, st["max_abs_edot"] / self.bound_edot),
            np.inf,
        )
        worst = int(np.argmax(score))
        return {
            "samples": n,
            "succeeded": int(ok.sum()),
            "failed": int((~ok).sum()),
            "failed_samples": [
                {"index": int(i), **{k: v[i].tolist() for k, v in self.params.items()}}
                for i in failed[:50]
            ],
            "within_bounds_fraction": float(np.mean(st["within_bounds"] & ok)),
            "bound_e": self.bound_e,
            "bound_edot": self.bound_edot,
            "max_abs_e_quantiles": quant(st["max_abs_e"]),
            "max_abs_edot_quantiles": quant(st["max_abs_edot"]),
            "max_norm_s_max": float(np.max(st["max_norm_s"][ok])) if ok.any() else None,
            "worst_sample": {
                "index": worst,
                **{k: v[worst].tolist() for k, v in self.params.items()},
                **{k: (v[worst].item()) for k, v in st.items()},
            },
            "beta": self.beta,
            "beta_required_max": float(np.max(st["beta_required"][ok])) if ok.any() else None,
            "beta_guaranteed_fraction": float(np.mean((st["beta_required"] <= self.beta) & ok)),
            "peak_abs_Qu_max": float(np.max(st["peak_abs_Qu"][ok])) if ok.any() else None,
            "wall_time_s": self.wall_time_s,
            "samples_per_second": n / self.wall_time_s if self.wall_time_s > 0 else None,
            "devices": self.devices,
            "processes": self.processes,
        }


def sweep(
    p: Pendulum,
    controller: LyapunovController,
    smc: SlidingModeController,
    theta0: ArrayLike,
    model: UncertaintyModel,
    samples: int,
    seed: int = 0,
    **kwargs,
) -> SweepResult:
    """Simulate `samples` actual pendulums drawn from `model` (seeded by `seed`) against the
    nominal system `p` under `controller` + `smc`, all starting at rest at `theta0`.

    Sample `i` is drawn from `fold_in(PRNGKey(seed), i)`, so it is the same whatever the sample
    count, chunking, device or process count; each chunk draws its own samples, so memory is
    bounded by the chunk (plus the per-sample results). Keyword arguments as for
    `sweep_pendulums`.
    """
    if not (isinstance(samples, int | np.integer) and samples > 0):
        raise ValueError(f"samples: must be a positive integer, got {samples!r}.")
    if not (isinstance(seed, int | np.integer) and 0 <= seed < 2**63):
        raise ValueError(f"seed: must be an integer in [0, 2**63), got {seed!r}.")
    key = jax.random.PRNGKey(seed)
    model.sample(key, p, 1)  # checks the model against p before any compute
    draw = lambda idx: model.sample_at(key, p, idx)
    return _sweep(p, controller, smc, theta0, int(samples), draw, **kwargs)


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
    chunk_size: int = 64,
    max_steps: int = 20_000,
    devices: list | None = None,
    progress: bool = False,
    callback: Callable[[int, int, float], None] | None = None,
) -> SweepResult:
    """Simulate the batch `actuals` (a `Pendulum` whose arrays have a leading sample axis)
    against the nominal system; the engine behind `sweep`.

    Each chunk holds `chunk_size` samples *per device* (the last chunk is padded by repeating
    its last sample), and every device runs the same compiled single-device program of
    `chunk_size` lanes (`pendax._distributed.device_map`), so a sample's draws, flags, step
    counts and numbers are bit-for-bit the same whatever the sample count and on 1 or many
    devices and processes. They do depend on `chunk_size`, the lane count of the program
    (XLA compiles another width apart; module docstring of `pendax._distributed`). A sweep
    smaller than `chunk_size` × devices uses only as many devices as it fills. Under
    `jax.distributed` each process runs every `process_count`-th chunk and the results are
    all-gathered. Memory is bounded by the chunk, whatever the sample count. Failures
    (`throw=False` per sample) are counted and reported with their parameters.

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

    return _sweep(p, controller, smc, theta0, samples, draw, t1=t1, rtol=rtol, atol=atol,
                  nominal_rtol=nominal_rtol, nominal_atol=nominal_atol, chunk_size=chunk_size,
                  max_steps=max_steps, devices=devices, progress=progress, callback=callback)  # fmt: skip


def _sweep(
    p, controller, smc, theta0, samples: int, draw: Callable, *, t1: float = 25.0,
    rtol: float = 1e-7, atol: float = 1e-14, nominal_rtol: float = 1e-10,
    nominal_atol: float = 1e-12, chunk_size: int = 64, max_steps: int = 20_000,
    devices: list | None = None, progress: bool = False, callback: Callable | None = None,
) -> SweepResult:  # fmt: skip
    """The engine of `sweep` and `sweep_pendulums`: `draw(indices) -> (values, actuals)`
    gives the samples of one chunk."""
    if not (isinstance(chunk_size, int | np.integer) and chunk_size > 0):
        raise ValueError(f"chunk_size: must be a positive integer, got {chunk_size!r}.")
    _check_tolerances(rtol, atol, t1)
    devices = list(jax.local_devices() if devices is None else devices)
    devices = devices[: max(1, math.ceil(samples / int(chunk_size)))]
    nd = len(devices)
    chunk = int(chunk_size) * nd
    theta0 = _state_vector("theta0", theta0, p.n)
    _check_controller(p, controller)
    theta_f = controller.V.theta_f
    theta_f = jnp.full(p.n, jnp.nan) if theta_f is None else jnp.broadcast_to(theta_f, (p.n,))
    t_start = time.perf_counter()
    nominal = solve_nominal_dense(p, controller, theta0, t1, nominal_rtol, nominal_atol)
    n_chunks = int(math.ceil(samples / chunk))
    mine = process_chunks(n_chunks)
    run = device_map(_TrackOne(float(t1), float(rtol), float(atol), int(max_steps)), tuple(devices))
    shared = (nominal, p, controller, smc, theta_f)
    results = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(mine) * chunk, unit="sample", desc="sweep")
    for j, c in enumerate(mine):
        idx = chunk_indices(c, chunk, samples)
        values, sub = draw(idx)
        out = run(shared, sub)
        out.update({f"param_{k}": v for k, v in values.items()})
        results.append(jax.tree_util.tree_map(np.asarray, out))
        if bar is not None:
            el = time.perf_counter() - t_start
            bar.update(chunk)
            bar.set_postfix(samples_per_s=f"{(j + 1) * chunk / el:.2f}")
        if callback is not None:
            callback(j + 1, len(mine), time.perf_counter() - t_start)
    if bar is not None:
        bar.close()
    stacked = {k: np.stack([r[k] for r in results]) for k in results[0]}  # (my_chunks, chunk)
    stacked = gather_chunks(stacked, n_chunks)
    flat = {k: v.reshape(-1, *v.shape[2:])[:samples] for k, v in stacked.items()}
    params = {k[len("param_") :]: v for k, v in flat.items() if k.startswith("param_")}
    stats = {k: v for k, v in flat.items() if not k.startswith("param_")}
    stats["success"] = stats["success"].astype(bool)
    stats["within_bounds"] = (stats["max_abs_e"] <= float(smc.bound_e)) & (
        stats["max_abs_edot"] <= float(smc.bound_edot)
    )
    wall = time.perf_counter() - t_start
    return SweepResult(
        params=params, stats=stats,
        bound_e=float(smc.bound_e), bound_edot=float(smc.bound_edot), beta=float(smc.beta),
        eps=float(smc.eps), wall_time_s=wall, devices=nd, processes=jax.process_count(),
    )  # fmt: skip
