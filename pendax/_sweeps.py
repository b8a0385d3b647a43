r"""Monte-Carlo sweeps over uncertain actual systems (Sect. 4.2 at scale).

The paper shows one draw of ten densities and claims the add-on works for every density in
7850 ± 150 kg/m³. A sweep draws thousands of actual pendulums from an `UncertaintyModel`,
simulates each against the nominal system and reports per-sample tracking statistics.

**Formulation.** The nominal closed loop is solved *once* (Rodas5P, dense output, tight
tolerance); every sample integrates only its tracking error $(e_a, \dot e_a)$ (2n states):
$\ddot e_a = M_a^{-1}(Q_a + Q^C + Q^u) - M^{-1}(Q + Q^C)$ at $\theta_a = \theta(t) + e_a$ with the
nominal state $\theta(t)$ from the dense solution (Eqs. 46–47, 60). Integrating the small error
state keeps its ~1e-10 digits, which the actual state $\theta_a \approx 3$ rad at rtol 1e-7 would
lose (measured: 3e-8 of spurious error); the nominal is fixed, so the error formulation's failure
in a *coupled* solve (NOTES.md) does not arise. Per-sample numbers agree with the coupled
`simulate_uncertain` (max |e_a| 1.50303e-10 vs 1.50306e-10 on one sample) and are taken at every
accepted step of the error solve.

**Scale-out.** Samples run in fixed-size chunks (bounded memory for any count), each chunk
`vmap`ped and sharded over all local devices with `jax.shard_map` (each device runs its own
adaptive loop), and across processes with `jax.distributed` (chunks dealt round-robin, results
all-gathered). A sample's numbers do not depend on the chunk, device or process it ran on
(to a few ulp across device counts).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec
from jaxtyping import Array, ArrayLike, Float

from ._control import LyapunovController, SlidingModeController
from ._dynamics import forward_dynamics
from ._pendulum import PAPER_DENSITY, Pendulum, _concrete
from ._robust import beta_required
from ._simulate import NominalVectorField, _check_tolerances
from ._solver import Rodas5P

__all__ = [
    "Uniform",
    "Normal",
    "UncertaintyModel",
    "paper_uncertainty",
    "SweepResult",
    "solve_nominal_dense",
    "sweep",
    "sweep_pendulums",
]

_FIELDS = ("density", "m", "J", "l", "b", "psi", "c_hat", "d_hat")


class Uniform(eqx.Module):
    """Per-body uniform distribution on `[low, high]` (scalars broadcast over the bodies)."""

    low: Float[Array, "..."]
    high: Float[Array, "..."]

    def __init__(self, low: ArrayLike, high: ArrayLike):
        self.low = jnp.asarray(low, dtype=jnp.float64)
        self.high = jnp.asarray(high, dtype=jnp.float64)
        lo, hi = _concrete(self.low), _concrete(self.high)
        if lo is not None and hi is not None:
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
                raise ValueError(f"Uniform: need finite low < high, got low={lo}, high={hi}.")

    def sample(self, key, shape):
        return jax.random.uniform(key, shape, minval=self.low, maxval=self.high)


class Normal(eqx.Module):
    """Per-body normal distribution `N(mean, std²)` truncated to `[low, high]`."""

    mean: Float[Array, "..."]
    std: Float[Array, "..."]
    low: Float[Array, "..."]
    high: Float[Array, "..."]

    def __init__(
        self, mean: ArrayLike, std: ArrayLike, low: ArrayLike = -np.inf, high: ArrayLike = np.inf
    ):
        self.mean, self.std, self.low, self.high = (
            jnp.asarray(x, dtype=jnp.float64) for x in (mean, std, low, high)
        )
        c = [_concrete(x) for x in (self.mean, self.std, self.low, self.high)]
        if all(x is not None for x in c):
            mean, std, lo, hi = c
            if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
                raise ValueError(f"Normal: need a finite mean and std > 0, got {mean}, {std}.")
            if not np.all(hi > lo) or not np.all((mean >= lo) & (mean <= hi)):
                raise ValueError(f"Normal: need low < mean < high, got low={lo}, high={hi}.")

    def sample(self, key, shape):
        lo = (self.low - self.mean) / self.std
        hi = (self.high - self.mean) / self.std
        return self.mean + self.std * jax.random.truncated_normal(key, lo, hi, shape)


class UncertaintyModel(eqx.Module):
    """Distributions of the actual pendulum's parameters.

    `dists` maps a parameter name to a `Uniform` or `Normal` drawn per body: `"density"`
    (scales `m` and `J` from `reference_density`, as in Sect. 4.2), or any `Pendulum` field
    `"m"`, `"J"`, `"l"`, `"b"`, `"psi"`, `"c_hat"`, `"d_hat"` (absolute values). Parameters not
    named keep their nominal values. Draws are validated like a `Pendulum` (positive m, J, l, b;
    non-negative damping) by clipping the distribution bounds where needed.
    """

    dists: dict
    reference_density: float = eqx.field(static=True, default=PAPER_DENSITY)

    def __check_init__(self):
        if not self.dists:
            raise ValueError("dists: name at least one uncertain parameter.")
        for k, d in self.dists.items():
            if k not in _FIELDS:
                raise ValueError(f"dists: unknown parameter {k!r}; choose from {_FIELDS}.")
            if not isinstance(d, Uniform | Normal):
                raise ValueError(f"dists[{k!r}]: must be Uniform or Normal.")
            lo = _concrete(d.low)
            if k in ("density", "m", "J", "l", "b") and lo is not None and np.any(lo <= 0):
                raise ValueError(f"dists[{k!r}]: the lower bound must be positive, got {lo}.")
            if k in ("c_hat", "d_hat") and lo is not None and np.any(lo < 0):
                raise ValueError(f"dists[{k!r}]: the lower bound must be non-negative, got {lo}.")

    def sample(self, key: Array, p: Pendulum, num: int) -> tuple[dict, Pendulum]:
        """`num` actual pendulums around `p`: `(values, batched_pendulum)`, `values[name]`
        of shape `(num, n)`. Sample `i` depends only on `(key, i)`, not on `num`."""
        if not (isinstance(num, int | np.integer) and num > 0):
            raise ValueError(f"samples: must be a positive integer, got {num!r}.")
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(num))
        return _sample_keys(self, p, keys)


@eqx.filter_jit
def _sample_keys(model: UncertaintyModel, p: Pendulum, keys: Array):
    names = sorted(model.dists)

    def one(k):
        sub = jax.random.split(k, len(names))
        vals = {nm: model.dists[nm].sample(s, (p.n,)) for nm, s in zip(names, sub, strict=True)}
        q = p
        if "density" in vals:
            q = q.with_densities(vals["density"], model.reference_density)
        for nm in names:
            if nm != "density":
                q = eqx.tree_at(lambda r, nm=nm: getattr(r, nm), q, vals[nm])
        return vals, q

    return jax.vmap(one)(keys)


def paper_uncertainty(n: int = 10, halfwidth: float = 150.0) -> UncertaintyModel:
    """Per-body density uniform in 7850 ± `halfwidth` kg/m³ (Sect. 4.2)."""
    return UncertaintyModel({"density": Uniform(jnp.full(n, PAPER_DENSITY - halfwidth),
                                                jnp.full(n, PAPER_DENSITY + halfwidth))})  # fmt: skip


def solve_nominal_dense(
    p: Pendulum, controller: LyapunovController, theta0: Array, t1: float, rtol: float, atol: float,
    max_steps: int = 100_000,
) -> diffrax.Solution:  # fmt: skip
    """The nominal closed loop solved once with dense output (for the sweep's actual solves)."""
    sol = _nominal_dense(p, controller, jnp.asarray(theta0, jnp.float64), t1, rtol, atol, max_steps)
    if not bool(sol.result == diffrax.RESULTS.successful):
        raise RuntimeError(
            f"The nominal solve of the sweep failed: {sol.result}. Try a larger max_steps."
        )
    return sol


@eqx.filter_jit
def _nominal_dense(p, controller, theta0, t1, rtol, atol, max_steps):
    return diffrax.diffeqsolve(
        diffrax.ODETerm(NominalVectorField(p, controller)), Rodas5P(), 0.0, t1, 1e-4,
        (theta0, jnp.zeros_like(theta0)), saveat=diffrax.SaveAt(dense=True, t1=True),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol), max_steps=max_steps,
        throw=False,
    )  # fmt: skip


class _Args(eqx.Module):
    nominal: diffrax.Solution
    p: Pendulum
    p_actual: Pendulum
    controller: LyapunovController
    smc: SlidingModeController


def _error_vf(t, y, a: _Args):
    r"""Tracking-error dynamics: $\ddot e_a = M_a^{-1}(Q_a + Q^C + Q^u) - M^{-1}(Q + Q^C)$ at
    $\theta_a = \theta(t) + e_a$, with the nominal state $\theta(t)$ from the dense solution."""
    theta, thetadot = a.nominal.evaluate(t)
    e, edot = y
    d = a.controller.diagnostics(a.p, theta, thetadot)
    tau = d.Q_c + a.smc(e, edot)
    return edot, forward_dynamics(a.p_actual, theta + e, thetadot + edot, tau) - d.thetadd


def _step_stats(t, y, a: _Args):
    theta, thetadot = a.nominal.evaluate(t)
    e, edot = y
    qc = a.controller(a.p, theta, thetadot)
    qu = a.smc(e, edot)
    br = beta_required(a.p, a.p_actual, a.smc.k, qc, theta, thetadot, theta + e, thetadot + edot)
    return jnp.stack([
        jnp.max(jnp.abs(e)), jnp.max(jnp.abs(edot)), jnp.linalg.norm(a.smc.sliding_variable(e, edot)),
        jnp.max(jnp.abs(qu)), br,
    ])  # fmt: skip


_STATS = ("max_abs_e", "max_abs_edot", "max_norm_s", "peak_abs_Qu", "beta_required")


def _solve_one(static, nominal, p, controller, smc, theta0, theta_f, p_actual):
    t1, rtol, atol, max_steps = static
    args = _Args(nominal, p, p_actual, controller, smc)
    z = jnp.zeros_like(theta0)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_error_vf), Rodas5P(linear_solver="xla"), 0.0, t1, 1e-6, (z, z),
        args=args,
        saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(steps=True, fn=_step_stats), diffrax.SubSaveAt(t1=True)]),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol), max_steps=max_steps,
        throw=False,
    )  # fmt: skip
    ts, stats = sol.ts[0], sol.ys[0]
    filled = jnp.isfinite(ts)[:, None]
    per = jnp.max(jnp.where(filled, stats, -jnp.inf), axis=0)
    theta_T = sol.ys[1][0][-1] + nominal.ys[0][-1]
    out = {k: per[i] for i, k in enumerate(_STATS)}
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


@functools.lru_cache(maxsize=16)
def _chunk_runner(static, devices: tuple, batching: str):
    mesh = Mesh(np.array(devices), ("s",))
    one = lambda nom, p, c, smc, th0, thf, pa: _solve_one(static, nom, p, c, smc, th0, thf, pa)
    if batching == "vmap":
        batched = jax.vmap(one, in_axes=(None, None, None, None, None, None, 0))
    else:

        def batched(nom, p, c, smc, th0, thf, pas):
            return jax.lax.map(lambda pa: one(nom, p, c, smc, th0, thf, pa), pas)

    rep, shd = PartitionSpec(), PartitionSpec("s")
    f = jax.shard_map(batched, mesh=mesh, in_specs=(rep, rep, rep, rep, rep, rep, shd), out_specs=shd,
                      check_vma=False)  # fmt: skip
    return eqx.filter_jit(f)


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
    count, chunking, device or process count. Keyword arguments go to `sweep_pendulums`.
    """
    if not (isinstance(samples, int | np.integer) and samples > 0):
        raise ValueError(f"samples: must be a positive integer, got {samples!r}.")
    params, actuals = model.sample(jax.random.PRNGKey(seed), p, int(samples))
    return sweep_pendulums(p, controller, smc, theta0, actuals, params=params, **kwargs)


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
    batching: str = "vmap",
    progress: bool = False,
    callback: Callable[[int, int, float], None] | None = None,
) -> SweepResult:
    """Simulate the batch `actuals` (a `Pendulum` whose arrays have a leading sample axis)
    against the nominal system; the engine behind `sweep`.

    Each chunk holds `chunk_size` samples *per device* (the last chunk is padded by repeating
    its last sample): every device always runs a `vmap` of `chunk_size` lanes, so a sample's
    draws, flags and step counts are bit-for-bit the same on 1 or many devices and processes,
    and its numbers agree to a few ulp (the programs are compiled apart). Chunks are sharded
    over `devices` (default: all local devices) with `jax.shard_map`; under `jax.distributed`
    each process runs every `process_count`-th chunk and the results are all-gathered.
    Memory is bounded by the chunk, whatever the sample count. Failures (`throw=False` per
    sample) are counted and reported with their parameters.

    `rtol`/`atol` apply to the error state (atol 1e-14 resolves errors of ~1e-10); the nominal
    solve uses `nominal_rtol`/`nominal_atol`, tight because the error dynamics are driven by its
    dense interpolant.
    """
    samples = int(jax.tree_util.tree_leaves(actuals)[0].shape[0])
    if not (isinstance(chunk_size, int | np.integer) and chunk_size > 0):
        raise ValueError(f"chunk_size: must be a positive integer, got {chunk_size!r}.")
    _check_tolerances(rtol, atol, t1)
    if actuals.m.ndim != 2 or actuals.m.shape[1] != p.n:
        raise ValueError(
            f"actuals: expected a batch of pendulums with n = {p.n}, got m of shape {actuals.m.shape}."
        )
    devices = list(jax.local_devices() if devices is None else devices)
    nd = len(devices)
    chunk = int(chunk_size) * nd
    theta0 = jnp.asarray(theta0, jnp.float64)
    theta_f = controller.V.theta_f if hasattr(controller.V, "theta_f") else jnp.full(p.n, jnp.nan)
    t_start = time.perf_counter()
    nominal = solve_nominal_dense(p, controller, theta0, t1, nominal_rtol, nominal_atol)
    n_chunks = int(math.ceil(samples / chunk))
    pid, pcount = jax.process_index(), jax.process_count()
    mine = list(range(pid, n_chunks, pcount))
    if batching not in ("vmap", "map"):
        raise ValueError(f"batching: must be 'vmap' or 'map', got {batching!r}.")
    run = _chunk_runner(
        (float(t1), float(rtol), float(atol), int(max_steps)), tuple(devices), batching
    )
    results = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(mine) * chunk, unit="sample", desc="sweep")
    for j, c in enumerate(mine):
        idx = np.minimum(np.arange(c * chunk, (c + 1) * chunk), samples - 1)  # pad by repetition
        sub = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], actuals)
        out = run(nominal, p, controller, smc, theta0, theta_f, sub)
        out = jax.tree_util.tree_map(np.asarray, out)
        results.append(out)
        if bar is not None:
            el = time.perf_counter() - t_start
            bar.update(chunk)
            bar.set_postfix(samples_per_s=f"{(j + 1) * chunk / el:.2f}")
        if callback is not None:
            callback(j + 1, len(mine), time.perf_counter() - t_start)
    if bar is not None:
        bar.close()
    stacked = {k: np.stack([r[k] for r in results]) for k in results[0]}  # (my_chunks, chunk)
    if pcount > 1:
        from jax.experimental import multihost_utils

        per_proc = int(math.ceil(n_chunks / pcount))
        pad = per_proc - len(mine)
        stacked = {
            k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) if pad else v
            for k, v in stacked.items()
        }
        gathered = multihost_utils.process_allgather(
            stacked, tiled=False
        )  # (pcount, per_proc, chunk)
        full = {k: np.empty((n_chunks, chunk), np.asarray(v).dtype) for k, v in gathered.items()}
        for q in range(pcount):
            for jj, c in enumerate(range(q, n_chunks, pcount)):
                for k in full:
                    full[k][c] = np.asarray(gathered[k])[q, jj]
        stacked = full
    stats = {k: v.reshape(-1)[:samples] for k, v in stacked.items()}
    stats["success"] = stats["success"].astype(bool)
    stats["within_bounds"] = (stats["max_abs_e"] <= float(smc.bound_e)) & (
        stats["max_abs_edot"] <= float(smc.bound_edot)
    )
    wall = time.perf_counter() - t_start
    return SweepResult(
        params={k: np.asarray(v) for k, v in (params or {}).items()}, stats=stats,
        bound_e=float(smc.bound_e), bound_edot=float(smc.bound_edot), beta=float(smc.beta),
        eps=float(smc.eps), wall_time_s=wall, devices=nd, processes=pcount,
    )  # fmt: skip
