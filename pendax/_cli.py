"""`pendax` command line: `pendax reproduce` (Sects. 3.2 and 4.2), `pendax sweep`, `pendax tune`
and `pendax info`.

Every option is checked before any compute, and so is the results folder (`pendax._outputs`);
long phases report on stderr (`--quiet` silences them); a bad input or a failed solve ends with
one line `pendax: error: ...` and exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from ._cache import enable_compilation_cache, program_counts
from ._control import GUARDS
from ._outputs import prepare_folder, run_metadata, stream_records, write_atomic, write_json
from ._reproduce import run_nominal, run_uncertain
from ._uncertainty import UncertaintySpec, check_distinct, parse_uncertainty

SWEEP_UNITS = {
    "param_density": "kg/m^3", "param_m": "kg", "param_J": "kg m^2", "param_l": "m",
    "param_b": "1 (CM ratio)", "param_psi": "rad", "param_c_hat": "N m s/rad",
    "param_d_hat": "N m s^3/rad^3", "max_abs_e, bound_e, final_error": "rad",
    "max_abs_edot, bound_edot": "rad/s", "peak_abs_Qu": "N m", "beta, beta_required": "N m",
    "param_theta0": "rad", "param_thetadot0": "rad/s", "bounds_time": "s", "wall_time_s": "s",
}  # fmt: skip


class _Log:
    """Phase messages on stderr with the time since the command started (none if quiet)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(f"[pendax {time.perf_counter() - self.t0:6.1f} s] {msg}", file=sys.stderr,
                  flush=True)  # fmt: skip


def _reproduce(args) -> int:
    import pendax as px

    log = _Log(args.quiet)
    cases = ["i", "ii", "iii"] if args.case == "all" else [args.case]
    out = prepare_folder(args.out, args.force)
    for name in cases:
        case = px.paper_case(name, n=args.n, start=args.start, delta=args.delta, guard=args.guard)
        log(f"case ({name}): theta_f = {case.theta_final:.6f}, nominal closed loop")
        s = run_nominal(px, case, args, out / f"case_{name}", out, log)
        print(
            f"[pendax] case ({name}) nominal: success={s['success']} steps={s['steps_accepted']}+"
            f"{s['steps_rejected']} rejected, run {s['wall_time_s']:.2f} s (compile "
            f"{s['compile_time_s']:.1f} s), max |V/V0e^-t - 1| = "
            f"{s['max_rel_dev_V_from_exponential']:.2e}, final max |e| = "
            f"{max(s['final_abs_error']):.2e} rad",
            flush=True,
        )
        if args.uncertain:
            log(f"case ({name}): uncertain (coupled nominal + actual)")
            u = run_uncertain(px, case, args, out / f"case_{name}_uncertain", out, log)
            print(
                f"[pendax] case ({name}) uncertain: success={u['success']} within_bounds="
                f"{u['within_bounds']} max|e_a| = {max(u['max_abs_e']):.2e} (bound "
                f"{u['bound_e']:.0e}), beta required {u['beta_required']:.1f} vs beta "
                f"{u['beta']:.0e}, run {u['wall_time_s']:.2f} s",
                flush=True,
            )
    print(f"[pendax] results in {out.resolve()}")
    return 0


_CLUSTER = {"joined": False}


def _init_distributed(args) -> None:
    """Join a `jax.distributed` cluster before any JAX computation, if asked."""
    explicit = args.coordinator is not None
    if args.distributed == "off" and not explicit:
        return
    import jax

    _CLUSTER["joined"] = True
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU hosts; GPUs ignore it
    # a program with CPU collectives loaded from the persistent cache aborted in the all-gather
    # (jaxlib 0.12.0.1, gloo): a cluster compiles afresh
    enable_compilation_cache(off=True)
    if explicit:
        jax.distributed.initialize(
            coordinator_address=args.coordinator, num_processes=args.num_processes,
            process_id=args.process_id,
        )  # fmt: skip
    else:
        jax.distributed.initialize()


def _sweep_specs(args) -> tuple[list[UncertaintySpec], float | None]:
    """The `--uncertainty` specs, `--halfwidth` (default 150 kg/m^3 when neither is given) as
    the density's, and that half-width (None if the density comes from `--uncertainty`)."""
    specs = list(args.uncertainty or [])
    if specs and args.halfwidth is None:
        return specs, None
    hw = 150.0 if args.halfwidth is None else args.halfwidth
    return [UncertaintySpec.parse(f"density=uniform:±{hw!r}"), *specs], hw


SAMPLE_OPTIONS = ("samples", "seed", "case", "n", "start", "guard", "delta", "t1", "rtol", "atol")
"""The `pendax sweep` options that define its samples and numbers: a resumed sweep must have the
same (with the uncertainty model), and the rerun command repeats them."""


def _sweep_settings(args, model, delta: float) -> dict:
    """What defines a sweep's samples and numbers (`SAMPLE_OPTIONS`, `delta` as resolved by
    the case, and the uncertainty model)."""
    values = {k: getattr(args, k) for k in SAMPLE_OPTIONS}
    return {**values, "delta": delta, "uncertainty": model.to_json()}


def _rerun_command(settings: dict, chunk: int | None, specs) -> str:
    """The `pendax sweep` command (without --out) that reruns the sweep of `settings`."""
    cmd = ["pendax", "sweep"]
    for k in SAMPLE_OPTIONS:
        v = settings[k]
        cmd += [f"--{k}", repr(v) if isinstance(v, float) else str(v)]
    if chunk is not None:
        cmd += ["--chunk", str(chunk)]
    for sp in specs:
        cmd += ["--uncertainty", sp.token]
    return shlex.join(cmd)


def _sweep(args) -> int:
    _init_distributed(args)
    import jax

    import pendax as px

    from . import _sweep_folder as folder
    from ._distributed import sweep_plan

    log = _Log(args.quiet)
    lead = jax.process_index() == 0
    case = px.paper_case(args.case, n=args.n, start=args.start, delta=args.delta,
                         guard=args.guard)  # fmt: skip
    specs, halfwidth = _sweep_specs(args)
    try:
        model = parse_uncertainty(specs, case.p, theta0=case.theta0)
    except ValueError as err:
        raise ValueError(f"--uncertainty {err}") from None
    delta = float(case.controller.delta)
    settings = _sweep_settings(args, model, delta)
    out = Path(args.out)
    prior = None
    if args.resume:
        try:
            prior = ("ok", folder.resume(out, settings)) if lead else None
        except ValueError as err:
            prior = ("error", str(err))
        kind, prior = folder.share(prior, lead)
        if kind == "error":
            raise ValueError(prior)
    elif lead:
        folder.start(out, args.force, settings, args.command_line)
    keep = 0 if prior is None else prior.samples
    per, devices, n_chunks = sweep_plan(args.samples, args.chunk, jax.local_device_count())
    log(
        f"sweep: {args.samples} samples, case ({args.case}), n = {args.n}, "
        f"{'; '.join(sp.token for sp in specs)}, seed {args.seed}; {n_chunks} chunk(s) of {per} "
        f"samples on each of {devices} device(s), {jax.process_count()} process(es)"
        + (f"; resuming after sample {keep}" if args.resume else "")
    )
    log("sweep: nominal solve (dense output), then compiling the per-device program")

    def on_chunk(done, total, elapsed):
        eta = (total - done) * elapsed / done
        log(f"sweep: {done}/{total} samples, {done / elapsed:.2f} samples/s, ETA {eta:.0f} s")

    # per-sample records go to disk chunk by chunk (process 0) with a checkpoint of the running
    # reductions after each; the summary and the figures come from those: memory is bounded
    # by the chunk, and a killed sweep resumes from its last chunk
    records = (stream_records(out / "samples.npy", args.samples, out, keep=keep) if lead
               else contextlib.nullcontext(lambda rows: None))  # fmt: skip
    before = program_counts()
    try:
        with records as append:
            res = px.sweep(
                case.p, case.controller, case.smc, case.theta0, model, args.samples, args.seed,
                t1=args.t1, rtol=args.rtol, atol=args.atol, chunk_size=args.chunk,
                threads=args.threads, callback=on_chunk, sink=lambda chunk: append(chunk.records()),
                checkpoint=(lambda st: folder.save_checkpoint(out, st)) if lead else None,
                resume=prior,
            )  # fmt: skip
    except OSError as err:
        raise RuntimeError(folder.write_failed(err, out, args.argv)) from None
    if not lead:
        return 0
    meta = {**run_metadata(SWEEP_UNITS, args.command_line),
            "resumed_after_sample": keep if args.resume else None,
            "program_cache": program_counts(before)}  # fmt: skip
    summary = {**settings, "chunk": args.chunk, "density_halfwidth": halfwidth,
               "uncertainty_options": [sp.token for sp in specs],
               "rerun": _rerun_command(settings, args.chunk, specs), **res.summary(),
               "meta": meta}  # fmt: skip
    write_json(out / "summary.json", summary, out)
    if not args.no_figures:
        from . import plots as pl

        log("sweep: figures (and the worst sample's coupled run)")
        write_atomic(out / "histograms.png",
                     lambda tmp: pl.plot_sweep(res, f"Case ({args.case})", tmp), out)  # fmt: skip
        write_atomic(out / "envelopes.png",
                     lambda tmp: pl.plot_envelopes(res, f"Case ({args.case})", tmp), out)  # fmt: skip
        worst = summary["worst_sample"]  # None if no sample succeeded
        if worst is not None:
            w = worst["index"]
            values = {k: np.asarray(worst[k]) for k in model.dists}
            pa, (a0, ad0) = model.actual(case.p, values), model.start(values, case.theta0)
            u = px.simulate_uncertain(case.p, pa, case.controller, case.smc, case.theta0,
                                      t1=args.t1, theta_a0=a0, thetadot_a0=ad0)  # fmt: skip
            write_atomic(out / "worst_sample_tracking.png", lambda tmp: pl.plot_tracking(
                u.t, u.e, u.edot, res.bound_e, res.bound_edot,
                title=f"worst sample #{w}: tracking errors", path=tmp), out)  # fmt: skip
    folder.finish(out)
    beta_max = summary["beta_required_max"]
    print(f"[pendax] {summary['succeeded']}/{summary['samples']} succeeded, within bounds "
          f"{summary['within_bounds_fraction']:.1%}, beta required max "
          f"{'-' if beta_max is None else f'{beta_max:.1f}'}, "
          f"{summary['samples_per_second']:.2f} samples/s on {summary['devices']} device(s); results in {out.resolve()}")  # fmt: skip
    return 0


def _load_problem(spec: str, t1: float):
    """The `TuningProblem` that `--problem FILE.py:NAME` names: `NAME(t1)` of that file."""
    import importlib.util

    from ._objectives import TuningProblem

    path, colon, name = spec.rpartition(":")
    if not colon or not path or not name.isidentifier():
        raise ValueError(f"--problem {spec}: expected FILE.py:NAME, e.g. mine.py:problem.")
    file = Path(path)
    if not file.is_file():
        raise ValueError(f"--problem {spec}: no file {file}.")
    try:
        loader = importlib.util.spec_from_file_location(f"pendax_problem_{file.stem}", file)
        module = importlib.util.module_from_spec(loader)
        loader.loader.exec_module(module)
    except Exception as err:  # the user's file: any error there is theirs to see, in one line
        raise ValueError(f"--problem {spec}: running {file} raised {type(err).__name__}: "
                         f"{err}") from None  # fmt: skip
    fn = getattr(module, name, None)
    if not callable(fn):
        raise ValueError(f"--problem {spec}: {file} defines no function {name}.")
    try:
        prob = fn(t1)
    except ValueError:
        raise
    except Exception as err:
        raise ValueError(f"--problem {spec}: {name}({t1!r}) raised {type(err).__name__}: "
                         f"{err}") from None  # fmt: skip
    if not isinstance(prob, TuningProblem):
        raise ValueError(f"--problem {spec}: {name}(t1) must return a TuningProblem (from "
                         f"pendax.make_problem), got {type(prob).__name__}.")  # fmt: skip
    return prob


def _tune(args) -> int:
    import pendax as px

    weights, _, uncertain = px.parse_objective(args.objective)
    if args.samples and not uncertain:
        raise ValueError(
            f"--samples {args.samples}: robust tuning needs an uncertain objective (robust, "
            f"track, Qu); '{args.objective}' tunes the nominal system, where it has no effect."
        )
    problem = None if args.problem is None else _load_problem(args.problem, args.t1)
    out = prepare_folder(args.out, args.force)
    summary = px.run_tuning_report(
        args.objective, args.steps, str(out), args.t1, case=args.case, optimizer=args.optimizer,
        lr=args.lr, n=args.n, eval_t1=args.eval_t1, samples=args.samples, free_alpha=args.free_alpha,
        progress=not args.quiet, problem=problem,
    )  # fmt: skip
    print(
        json.dumps({k: v for k, v in summary.items() if not isinstance(v, list | dict)}, indent=1)
    )
    print(f"[pendax] tuning report in {out.resolve()}")
    return 0


def _info(args) -> int:
    import jax
    import jax.numpy as jnp

    import pendax as px

    p = px.paper_pendulum()
    th0 = px.static_equilibrium(p)
    z = jnp.zeros(p.n)
    print("pendax: the paper's 10-body L pendulum (Sect. 3.2)")
    print(f"  m = {float(p.m[0]):.4f} kg, J = {float(p.J[0]):.6f} kg m^2, l = {float(p.l[0]):.6f} m, "
          f"b l = {float(p.b[0] * p.l[0]):.6f} m, psi = {np.degrees(float(p.psi[0])):.4f} deg")  # fmt: skip
    print("  M(0) first row:", np.round(np.asarray(px.mass_matrix(p, z))[0], 4))
    print("  F(0):", np.round(np.asarray(px.gravity_forces(p, z)), 4))
    print("  static equilibrium theta (rad):", np.round(np.asarray(th0), 5))
    print(f"  energy at rest at the equilibrium: {float(px.energy(p, th0, z)):.6f} J")
    print(f"  devices: {jax.devices()}, x64: {jax.config.jax_enable_x64}")
    return 0


def _positive(x: str) -> float:
    v = float(x)
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be positive, got {x}")
    return v


def _nonneg(x: str) -> float:
    v = float(x)
    if not (np.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be non-negative, got {x}")
    return v


def _count(x: str) -> int:
    try:
        v = int(x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {x}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {x}")
    return v


def _count0(x: str) -> int:
    return 0 if x.strip() == "0" else _count(x)


def _seed(x: str) -> int:
    try:
        v = int(x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {x}") from None
    if not 0 <= v < 2**63:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**63), got {x}")
    return v


def _uncertainty_spec(x: str) -> UncertaintySpec:
    try:
        return UncertaintySpec.parse(x)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _common(sp, out_default: str) -> None:
    sp.add_argument("--out", default=out_default, help=f"results folder (default {out_default}); "
                    "refused if it holds anything, unless --force")  # fmt: skip
    sp.add_argument("--force", action="store_true",
                    help="replace the results pendax wrote in --out before (nothing else there)")  # fmt: skip
    sp.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    sp.add_argument("--no-cache", action="store_true",
                    help="do not keep compiled programs for later runs (default: kept in "
                    "PENDAX_CACHE_DIR or ~/.cache/pendax/xla; PENDAX_NO_CACHE=1 also turns it "
                    "off)")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    from ._version import __version__

    ap = argparse.ArgumentParser(prog="pendax", description=__doc__)
    ap.add_argument("--version", action="version", version=f"pendax {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reproduce", help="reproduce Sect. 3.2 (and with --uncertain Sect. 4.2)")
    r.add_argument("--case", choices=["i", "ii", "iii", "all"], default="i",
                   help="theta_f = pi (i), 5 pi/4 (ii), 3 pi (iii), or all three")  # fmt: skip
    r.add_argument(
        "--uncertain", action="store_true", help="also the uncertain system of Sect. 4.2"
    )
    _common(r, "results")
    r.add_argument("--t1", type=_positive, default=25.0, help="final time (s), default 25")
    r.add_argument("--rtol", type=_positive, default=1e-7, help="relative tolerance (paper: 1e-7)")
    r.add_argument("--atol", type=_positive, default=1e-9, help="nominal atol (paper: 1e-9)")
    r.add_argument(
        "--atol-uncertain", type=_positive, default=1e-10, help="coupled atol (paper: 1e-10)"
    )
    r.add_argument("--delta", type=_nonneg, default=None,
                   help="A = 0 guard of the controller (default 1e-15)")  # fmt: skip
    r.add_argument(
        "--guard",
        choices=GUARDS,
        default="slide",
        help="how the A = 0 layer is treated: slide (default: the loop is handed over to the "
        "motion that stays on A = 0), tikhonov (the regularised Eq. 36 alone) or exact (A θ̈ = b "
        "kept to round-off; more steps)",
    )
    r.add_argument("--n", type=_count, default=10,
                   help="number of bodies (default 10, the paper's); from 12 on the dynamics "
                   "and the controller run in O(n)")  # fmt: skip
    r.add_argument("--start", choices=["equilibrium", "zero"], default="equilibrium",
                   help="start at rest in the stable static equilibrium (paper) or at theta = 0")  # fmt: skip
    r.add_argument("--no-figures", action="store_true", help="write no figures (nor the GIF)")
    r.add_argument("--no-gif", action="store_true", help="write no swing_up.gif")
    r.add_argument("--gif-fps", type=_count, default=8, help="GIF frames per second (default 8)")
    r.add_argument("--progress", action="store_true",
                   help="show diffrax's progress meter in an extra, untimed solve")  # fmt: skip
    r.set_defaults(func=_reproduce)
    w = sub.add_parser(
        "sweep", help="Monte-Carlo sweep over uncertain actual pendulums (Sect. 4.2 at scale)",
        description="Monte-Carlo sweep over uncertain actual pendulums (Sect. 4.2 at scale): "
        "the paper's case on n L-bodies, each sample an actual pendulum drawn from "
        "--uncertainty (default: density 7850 ± 150 kg/m^3 per body, the paper's) and run under "
        "the nominal controller and the sliding-mode add-on. Writes to --out: samples.npy, one "
        "record per sample (fields param_<field> for every uncertain field, per body; success, "
        "max_abs_e, max_abs_edot, within_bounds (False for a failed sample), max_norm_s, "
        "beta_required, peak_abs_Qu, final_error, steps, bounds_time (the time from which the "
        "Eq. (45) bounds held at every step, 0 if throughout); load with numpy.load(path, "
        "mmap_mode='r')), streamed to disk chunk by chunk so memory is bounded by the chunk "
        "whatever --samples (as samples.partial.npy while it runs: the complete samples so far, "
        "which --resume continues after a kill); summary.json (with the resolved uncertainty, "
        "the 'rerun' command and the envelopes over time: median, 90/99/100 %% bands of "
        "|e_a|(t), |edot_a|(t) and beta required(t)); histograms.png, envelopes.png and "
        "worst_sample_tracking.png.",
    )  # fmt: skip
    w.add_argument("--samples", type=_count, default=1000, help="number of actual pendulums")
    w.add_argument("--seed", type=_seed, default=0, help="sample i is drawn from fold_in(seed, i)")
    w.add_argument("--case", choices=["i", "ii", "iii"], default="i", help="the paper's case")
    w.add_argument("--n", type=_count, default=10,
                   help="number of bodies (default 10, the paper's)")  # fmt: skip
    w.add_argument("--start", choices=["equilibrium", "zero"], default="equilibrium",
                   help="start at rest in the stable static equilibrium (paper) or at theta = 0")  # fmt: skip
    w.add_argument("--guard", choices=GUARDS, default="slide",
                   help="how the controller treats the A = 0 layer (as for reproduce; default "
                   "slide)")  # fmt: skip
    w.add_argument("--delta", type=_nonneg, default=None,
                   help="A = 0 guard of the controller (default 1e-15)")  # fmt: skip
    _common(w, "results/sweep")
    w.add_argument("--t1", type=_positive, default=25.0, help="final time (s), default 25")
    w.add_argument("--rtol", type=_positive, default=1e-7,
                   help="relative tolerance of each sample's tracking-error solve (default 1e-7)")  # fmt: skip
    w.add_argument("--atol", type=_positive, default=1e-14,
                   help="absolute tolerance of the tracking-error state (default 1e-14, for "
                   "errors of ~1e-10 rad)")  # fmt: skip
    w.add_argument("--uncertainty", action="append", type=_uncertainty_spec, default=None,
                   metavar="FIELD=DIST",
                   help="draw the actual pendulums' FIELD (density, m, J, l, b, psi, c_hat, "
                   "d_hat; or the actual start theta0, thetadot0 in rad, rad/s, about the "
                   "nominal start: Remark 5, the Eq. (45) bounds then hold from some time on; "
                   "per body) from DIST: uniform:±W (nominal ± W; +-W too), uniform:±P%% "
                   "(nominal ± P %%, P < 100), uniform:LOW,HIGH, or normal:MEAN,STD (truncated at "
                   "0 for density, m, J, l, b, c_hat and d_hat, so no draw is non-physical). "
                   "Repeat for more fields, once a field; the others keep their nominal values "
                   "(the nominal density is 7850 kg/m^3, m and J scale with it). Example: "
                   "--uncertainty l=uniform:±5%% --uncertainty density=normal:7850,50")  # fmt: skip
    w.add_argument("--halfwidth", type=_positive, default=None,
                   help="density uniform in 7850 ± this (kg/m^3): short for --uncertainty "
                   "density=uniform:±W (not with --uncertainty density=...); default 150 when no "
                   "--uncertainty is given")  # fmt: skip
    w.add_argument("--chunk", type=_count, default=None,
                   help="samples per device and chunk, the unit of progress (default 64); a "
                   "sample's numbers never depend on it, nor on the sample, device or process "
                   "count")  # fmt: skip
    w.add_argument("--threads", type=_count, default=None,
                   help="64-lane groups each device runs at once (default: the cores this "
                   "process may use, shared out among its devices); never changes a number")  # fmt: skip
    w.add_argument("--no-figures", action="store_true", help="write no figures")
    w.add_argument("--resume", action="store_true",
                   help="continue the unfinished sweep in --out (killed, or stopped by a full "
                   "disk) after its last complete chunk, with the same options (refused "
                   "otherwise); ends with the uninterrupted sweep's samples.npy and summary")  # fmt: skip
    w.add_argument("--distributed", choices=["off", "auto"], default="off",
                   help="auto: join a jax.distributed cluster detected from the environment "
                   "(SLURM, ...); see --coordinator for an explicit one")  # fmt: skip
    w.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="join an explicit jax.distributed cluster at this coordinator")  # fmt: skip
    w.add_argument("--num-processes", type=_count, default=None,
                   help="processes in the cluster (with --coordinator)")  # fmt: skip
    w.add_argument("--process-id", type=int, default=None,
                   help="this process's index, 0 .. num-processes - 1 (with --coordinator)")  # fmt: skip
    w.set_defaults(func=_sweep)
    t = sub.add_parser(
        "tune", help="tune a1, a2, a12 (and k) by gradient descent through the solves"
    )
    t.add_argument("--objective", default="effort",
                   help="effort | peak | settle | terminal | singular | robust | 'term=w,term=w,...'")  # fmt: skip
    t.add_argument("--steps", type=_count, default=20, help="optimiser steps (default 20)")
    _common(t, "results/tune")
    t.add_argument("--t1", type=_positive, default=3.0, help="horizon tuned over (s)")
    t.add_argument(
        "--eval-t1", type=_positive, default=None, help="horizon of the before/after check"
    )
    t.add_argument("--case", choices=["i", "ii", "iii"], default="i", help="the paper's case")
    t.add_argument("--optimizer", choices=["adam", "lbfgs"], default="adam", help="optax optimiser")
    t.add_argument("--lr", type=_positive, default=None,
                   help="learning rate (default: the preset's, 0.05 or 0.3)")  # fmt: skip
    t.add_argument("--n", type=_count, default=10, help="number of bodies (default 10)")
    t.add_argument("--samples", type=_count0, default=0,
                   help="robust tuning over S sampled actual systems (uncertain objectives only)")  # fmt: skip
    t.add_argument("--free-alpha", action="store_true",
                   help="tune alpha below 2 a12/a2 instead of tying it")  # fmt: skip
    t.add_argument("--problem", default=None, metavar="FILE.py:NAME",
                   help="tune a pendulum of one's own: NAME(t1) in FILE.py returns a "
                   "pendax.make_problem(...) (its pendulum, start, target, controller, "
                   "uncertainty; uncertain=True for robust, track, Qu), called with --t1; "
                   "replaces --case, --n and --samples")  # fmt: skip
    t.set_defaults(func=_tune)
    i = sub.add_parser("info", help="print the paper system's parameters, M and F at rest")
    i.set_defaults(func=_info)
    return ap


def _check_args(ap, args, argv) -> None:
    """Options given twice, and option combinations that would be ignored, are errors."""
    seen = set()
    for tok in argv:
        if tok.startswith("--"):
            name = tok.split("=", 1)[0]
            if name in seen and name != "--uncertainty":  # one --uncertainty a field
                ap.error(f"{name} given more than once")
            seen.add(name)
    if args.command == "tune" and args.problem is not None:
        for opt in ("--case", "--n", "--samples"):
            if opt in seen:
                ap.error(f"{opt} and --problem exclude each other (the problem holds its own)")
    if args.command == "sweep":
        try:
            check_distinct(args.uncertainty or [])
        except ValueError as err:
            ap.error(f"--uncertainty {err}")
        fields = {sp.field: sp.token for sp in args.uncertainty or []}
        if args.halfwidth is not None and "density" in fields:
            ap.error(f"--halfwidth and --uncertainty {fields['density']} both set the density; "
                     "give one")  # fmt: skip
        if args.resume and args.force:
            ap.error("--resume and --force exclude each other (continue, or start over)")
        given = [args.num_processes is not None, args.process_id is not None]
        if args.coordinator is None and any(given):
            ap.error("--num-processes/--process-id need --coordinator")
        if args.coordinator is not None:
            if not all(given):
                ap.error("--coordinator needs --num-processes and --process-id")
            if not 0 <= args.process_id < args.num_processes:
                ap.error(
                    f"--process-id must be in [0, {args.num_processes}), got {args.process_id}"
                )
            if args.distributed == "auto":
                ap.error("--distributed auto and --coordinator exclude each other")


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = build_parser()
    args = ap.parse_args(argv)
    _check_args(ap, args, argv)
    args.command_line = " ".join(["pendax", *argv])
    args.argv = argv
    if hasattr(args, "no_cache"):
        enable_compilation_cache(off=args.no_cache)
    try:
        return args.func(args)
    except (ValueError, RuntimeError) as err:
        print(f"pendax: error: {err}", file=sys.stderr)
        if _CLUSTER["joined"]:
            # a peer is gone or will not follow: leave now, not after jax.distributed's
            # shutdown barrier times out and aborts the process
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(2)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
