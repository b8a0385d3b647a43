"""`pendax reproduce` writes every promised file, and its summary agrees with its data."""

import json
import os
import shlex
import subprocess
import sys

import jax
import numpy as np
import pytest

import pendax as px
from pendax import _cache
from pendax._cli import _sweep_specs, build_parser, main
from pendax._outputs import MANIFEST, prepare_folder, stream_records
from pendax._sweeps import SweepChunk

# slow: paper-scale solves or subprocesses, not in `make test-fast`; one xdist worker for the
# whole module, so its module-scoped solves are computed once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("cli")]

NOMINAL_FILES = [
    "angles.png", "errors.png", "lyapunov.png", "torques.png", "final_configuration.png",
    "singular_manifold.png", "swing_up.gif", "trajectory.npz", "summary.json",
]  # fmt: skip
UNCERTAIN_FILES = [
    "angles.png", "tracking_errors.png", "torques_Qu.png", "lyapunov.png", "trajectory.npz",
    "summary.json",
]  # fmt: skip
SUMMARY_KEYS = [
    "case", "theta_final", "t1", "rtol", "atol", "solver", "success", "steps_accepted",
    "steps_rejected", "wall_time_s", "compile_time_s", "max_abs_error_20_25", "final_abs_error",
    "V0", "V_final", "max_rel_dev_V_from_exponential", "max_constraint_residual", "peak_abs_Qc",
    "min_norm_A", "t_min_norm_A",
]  # fmt: skip
UNCERTAIN_KEYS = [
    "max_abs_e", "max_abs_edot", "bound_e", "bound_edot", "within_bounds", "max_norm_s", "beta",
    "beta_required", "peak_abs_Qu", "peak_abs_Qc", "success", "steps_accepted", "wall_time_s",
    "compile_time_s",
]  # fmt: skip


@pytest.fixture(scope="module")
def outdir(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    rc = main(["reproduce", "--t1", "1.5", "--uncertain", "--out", str(out), "--gif-fps", "2"])
    assert rc == 0
    return out


def test_nominal_files_and_summary(outdir):
    d = outdir / "case_i"
    for f in NOMINAL_FILES:
        assert (d / f).is_file() and (d / f).stat().st_size > 0, f
    s = json.loads((d / "summary.json").read_text())
    assert all(k in s for k in SUMMARY_KEYS)
    z = np.load(d / "trajectory.npz")
    for k in ("t", "theta", "thetadot", "Qc", "V"):
        assert k in z
    t = z["t"]
    np.testing.assert_allclose(np.diff(t)[:-1], 0.01, rtol=1e-9)
    assert s["success"] and s["t1"] == pytest.approx(t[-1])
    assert s["V0"] == pytest.approx(float(z["V"][0]), rel=1e-14)
    assert s["V_final"] == pytest.approx(float(z["V"][-1]), rel=1e-14)
    np.testing.assert_allclose(s["final_abs_error"], np.abs(z["theta"][-1] - np.pi), rtol=1e-14)
    np.testing.assert_allclose(s["peak_abs_Qc"], np.abs(z["Qc"]).max(0), rtol=1e-14)
    dev = np.max(np.abs(z["V"] / (z["V"][0] * np.exp(-t)) - 1))
    assert s["max_rel_dev_V_from_exponential"] == pytest.approx(dev, rel=1e-12)
    # the loop reaches A = 0 (|A|^2/(2 a2 V) <= 1e-6) at t* = 0.651 s (docs/paper-notes.md)
    assert 0.64 <= s["t_reach_manifold"] <= 0.66
    assert s["guard"] == "slide" and s["delta"] == 1e-15


def test_uncertain_files_and_summary(outdir):
    d = outdir / "case_i_uncertain"
    for f in UNCERTAIN_FILES:
        assert (d / f).is_file() and (d / f).stat().st_size > 0, f
    s = json.loads((d / "summary.json").read_text())
    assert all(k in s for k in UNCERTAIN_KEYS)
    z = np.load(d / "trajectory.npz")
    for k in ("t", "theta", "thetadot", "theta_a", "thetadot_a", "e", "edot", "Qc", "Qu"):
        assert k in z
    np.testing.assert_allclose(s["max_abs_e"], np.abs(z["e"]).max(0), rtol=1e-14)
    # e is formed during the solve from the unrounded states: one ulp of theta (~3 rad) apart
    np.testing.assert_allclose(z["e"], z["theta_a"] - z["theta"], rtol=0, atol=4 * 2.0**-52 * 8)
    assert s["within_bounds"] and max(s["max_abs_e"]) <= s["bound_e"]
    assert s["beta_required"] < s["beta"]
    assert 84.0 / 3 < s["beta_required"] < 84.0 * 3  # measured 84 (case i), beta = 1e5
    # the run's own program-cache traffic (one coupled solve, exported or loaded, called twice),
    # not the process's so far (which holds the nominal run's as well)
    pc = s["meta"]["program_cache"]
    assert pc["loaded"] + pc["exported"] == 1 and pc["uncached"] == 0, pc


@pytest.mark.parametrize(
    "argv",
    [
        ["reproduce", "--case", "iv"],
        ["reproduce", "--rtol", "-1"],
        ["reproduce", "--t1", "0"],
        ["reproduce", "--guard", "clip"],
        ["frobnicate"],
    ],
)
def test_bad_arguments_exit_nonzero(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code != 0
    assert "error" in capsys.readouterr().err


def test_sweep_writes_the_report(tmp_path, capsys, monkeypatch):
    """`pendax sweep` streams one record per sample to `samples.npy`, which loads back (memory-
    mapped) and matches the summary; a folder it wrote is refused without --force; a crash
    leaves no samples.npy but the complete samples in samples.partial.npy (listed in the
    manifest) and its resume files; --force replaces only what pendax wrote."""
    out = tmp_path / "sweep"
    argv = ["sweep", "--chunk", "3", "--t1", "1.0", "--out", str(out), "--quiet"]
    assert main([*argv, "--samples", "5"]) == 0
    files = ["samples.npy", "summary.json", "histograms.png", "envelopes.png",
             "worst_sample_tracking.png"]  # fmt: skip
    for f in files:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert sorted(p.name for p in out.iterdir()) == sorted([*files, MANIFEST])
    assert sorted(json.loads((out / MANIFEST).read_text())) == sorted(files)
    s = json.loads((out / "summary.json").read_text())
    for k in ("samples", "succeeded", "failed", "within_bounds_fraction", "max_abs_e_quantiles",
              "max_abs_edot_quantiles", "worst_sample", "beta_required_max", "wall_time_s",
              "samples_per_second", "first_round_s", "steady_samples_per_second",
              "devices"):  # fmt: skip
        assert k in s, k
    # two rounds of chunks (3 + 2 samples): the first holds the nominal solve and the compile,
    # the steady rate is the second's (not compared with the overall rate: with the suite's kept
    # compilation cache the first round compiles nothing and the two are within noise)
    assert 0 < s["first_round_s"] < s["wall_time_s"]
    steady = 2 / (s["wall_time_s"] - s["first_round_s"])
    assert s["steady_samples_per_second"] == pytest.approx(steady, rel=1e-12)
    assert s["samples_per_second"] == pytest.approx(5 / s["wall_time_s"], rel=1e-12)
    z = np.load(out / "samples.npy", mmap_mode="r")
    assert isinstance(z, np.memmap) and z.shape == (5,)
    assert s["samples"] == 5 and s["succeeded"] == int(z["success"].sum()) == 5
    assert z["param_density"].shape == (5, 10)
    assert np.all(np.abs(z["param_density"] - 7850.0) <= 150.0)
    score = np.maximum(z["max_abs_e"] / s["bound_e"], z["max_abs_edot"] / s["bound_edot"])
    w = int(np.argmax(score))
    assert s["worst_sample"]["index"] == w
    assert s["worst_sample"]["density"] == z["param_density"][w].tolist()
    assert s["beta_required_max"] == z["beta_required"].max()
    assert s["max_norm_s_max"] == z["max_norm_s"].max()
    assert s["within_bounds_fraction"] == z["within_bounds"].mean()
    assert s["max_abs_e_quantiles"]["q100"] == z["max_abs_e"].max()
    exact = np.quantile(z["max_abs_e"], 0.5)
    assert exact * (1 - 1e-12) <= s["max_abs_e_quantiles"]["q50"] <= exact * 10**0.01
    capsys.readouterr()
    assert main([*argv, "--samples", "5"]) == 2  # results there: refused before any compute
    assert "not empty" in capsys.readouterr().err

    calls = []

    def crash(self):
        calls.append(len(self))
        held = json.loads((out / MANIFEST).read_text())
        assert "samples.partial.npy" in held, held  # --force would clear it
        if len(calls) == 2:
            raise RuntimeError("simulated crash")
        return records(self)

    records = SweepChunk.records
    (out / "notes.txt").write_text("mine")
    with monkeypatch.context() as m:
        m.setattr(SweepChunk, "records", crash)
        assert main([*argv, "--samples", "5", "--force", "--no-figures"]) == 2
    assert "simulated crash" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [
            MANIFEST,
            "notes.txt",
            "samples.partial.npy",
            ".sweep-checkpoint.pkl",
            ".sweep-resume.json",
        ]
    )
    assert np.load(out / "samples.partial.npy").shape == (3,)  # the first chunk, complete
    assert main([*argv, "--force", "--no-figures", "--samples", "2"]) == 0
    assert np.load(out / "samples.npy").shape == (2,) and (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [MANIFEST, "notes.txt", "samples.npy", "summary.json"]
    )
    # a killed run leaves its partial file, listed in the manifest: --force clears it
    with pytest.raises(RuntimeError, match="1 of 3 rows"):
        with stream_records(out / "more.npy", 3, out) as append:
            append(np.zeros(1))
            assert np.load(out / "more.partial.npy").shape == (1,)
    prepare_folder(out, force=True)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    with pytest.raises(SystemExit) as err:
        main(["sweep", "--samples", "0", "--out", str(out)])
    assert err.value.code == 2


def test_the_compilation_cache_serves_a_second_run_and_changes_nothing(tmp_path):
    """`pendax reproduce` keeps its compiled programs in PENDAX_CACHE_DIR: `--no-cache` writes
    none, a first run writes them (XLA's executables and the exported solve), a second adds
    none and traces no solve (it loads the exported one), and all three runs hold the same
    numbers, the trajectories bit for bit."""
    cache = tmp_path / "xla"
    env = {**os.environ, "PENDAX_CACHE_DIR": str(cache)}

    def run(out, *extra):
        cmd = [sys.executable, "-m", "pendax._cli", "reproduce", "--case", "i", "--t1", "1.0",
               "--no-figures", "--quiet", "--out", str(tmp_path / out), *extra]  # fmt: skip
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr[-2000:]
        s = json.loads((tmp_path / out / "case_i" / "summary.json").read_text())
        arrays = np.load(tmp_path / out / "case_i" / "trajectory.npz")
        numbers = {k: v for k, v in s.items() if k != "meta" and not k.endswith("time_s")}
        return numbers, {k: arrays[k] for k in arrays.files}, s["meta"]["program_cache"]

    def files():
        return sorted(str(p.relative_to(cache)) for p in cache.rglob("*") if p.is_file())

    off, off_arrays, off_programs = run("off", "--no-cache")
    assert not cache.exists() or not any(cache.iterdir())
    assert off_programs == {"loaded": 0, "exported": 0, "uncached": 2}  # compile + timed run
    first, first_arrays, first_programs = run("first")
    written = files()
    assert written and any(f.startswith("programs/") for f in written)
    assert first_programs["exported"] == 1 and first_programs["loaded"] == 0
    second, second_arrays, second_programs = run("second")
    added = sorted(set(files()) - set(written))
    # a small program that compiled just under MIN_COMPILE_TIME_S (0.2 s) in the first run can
    # pass it in the second on a loaded machine (jit_decay_error did, in a full first run of the
    # suite): only such XLA entries may be added, never the solve's or an exported program
    assert set(written) <= set(files()), "the second run removed cache entries"
    assert not any(f.startswith(("programs/", "jit__solve", "jit_call")) for f in added), added
    assert second_programs == {"loaded": 1, "exported": 0, "uncached": 0}  # traced by no one
    assert first == off and second == off
    for k, v in off_arrays.items():  # bit for bit
        assert np.array_equal(first_arrays[k], v) and np.array_equal(second_arrays[k], v), k


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--uncertainty", "mass=uniform:±5%"], "argument --uncertainty: 'mass=uniform:±5%': "
         "unknown field 'mass'"),
        (["--uncertainty", "l=uniform:±100%"], "a relative width must be below 100 %"),
        (["--uncertainty", "l=normal:0.57,-0.01"], "the std must be positive, got -0.01"),
        (["--uncertainty", "l=uniform:0.6,0.5"], "needs LOW < HIGH"),
        (["--uncertainty", "density=uniform:-10,8000"], "density is positive (> 0), but LOW"),
        (["--uncertainty", "l=normal:0,0.01"], "l is positive (> 0), but the mean is 0"),
        (["--uncertainty", "l=±5%", "--uncertainty", "l=±1%"], "l is given twice"),
        (["--halfwidth", "100", "--uncertainty", "density=±5%"],
         "--halfwidth and --uncertainty density=±5% both set the density; give one"),
        (["--n", "0"], "argument --n: must be a positive integer"),
        (["--rtol", "0"], "argument --rtol: must be positive"),
        (["--guard", "clip"], "argument --guard: invalid choice"),
        (["--start", "up"], "argument --start: invalid choice"),
    ],
)  # fmt: skip
def test_bad_sweep_options_are_refused_before_any_compute(argv, message, capsys, tmp_path):
    """argparse errors (exit 2, one error line naming the token); no results folder made."""
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--samples", "2", "--out", str(out), *argv])
    assert exc.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and message in lines[0], lines
    assert not out.exists()


def test_an_uncertainty_reaching_a_non_physical_value_is_refused(capsys, tmp_path):
    """A width about the nominal value is checked against the nominal pendulum (after argparse,
    before any folder or compute): one line, exit status 2."""
    out = tmp_path / "never"
    assert main(["sweep", "--n", "3", "--out", str(out), "--uncertainty", "l=uniform:±0.6"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pendax: error: --uncertainty 'l=uniform:±0.6': l is positive (> 0), but "
                   "nominal - width is -0.0299123 (body 1)."]  # fmt: skip
    assert not out.exists()


def test_halfwidth_is_the_density_shortcut():
    ap = build_parser()
    tokens = lambda *a: [sp.token for sp in _sweep_specs(ap.parse_args(["sweep", *a]))[0]]
    assert tokens() == ["density=uniform:±150.0"]  # the paper's, when nothing is given
    assert tokens("--halfwidth", "100") == ["density=uniform:±100.0"]
    assert tokens("--halfwidth", "100", "--uncertainty", "l=±1%") == [
        "density=uniform:±100.0", "l=±1%"
    ]  # fmt: skip
    assert tokens("--uncertainty", "l=±1%") == ["l=±1%"]  # the density stays nominal
    assert _sweep_specs(ap.parse_args(["sweep", "--uncertainty", "l=±1%"]))[1] is None


def test_sweep_any_uncertainty_from_the_command_line(tmp_path, capsys, monkeypatch):
    """`pendax sweep --n 3 --uncertainty ...` (three fields, one normal), start at zero, its own
    rtol, atol, guard and delta (docs/sweeps.md: as for `reproduce`): samples.npy holds every
    sampled field inside its range, the engine got the options,
    and the summary alone reruns the sweep: its resolved model draws the samples' bits, and its
    `rerun` command writes the same samples.npy."""
    calls = []
    real = px.sweep
    monkeypatch.setattr(px, "sweep", lambda *a, **k: calls.append((a, k)) or real(*a, **k))
    out = tmp_path / "sweep"
    argv = ["sweep", "--samples", "4", "--t1", "1", "--n", "3", "--seed", "5", "--start", "zero",
            "--rtol", "1e-6", "--atol", "1e-13", "--guard", "tikhonov", "--delta", "1e-14",
            "--uncertainty", "l=uniform:±5%", "--uncertainty",
            "density=normal:7850,50", "--uncertainty", "c_hat=uniform:0.005,0.02", "--out",
            str(out), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    ((args, kw),) = calls
    np.testing.assert_array_equal(args[3], np.zeros(3))  # theta0 of --start zero
    assert kw["rtol"] == 1e-6 and kw["atol"] == 1e-13 and kw["t1"] == 1.0
    assert args[1].guard == "tikhonov" and float(args[1].delta) == 1e-14
    z = np.load(out / "samples.npy")
    s = json.loads((out / "summary.json").read_text())
    assert [k for k in z.dtype.names if k.startswith("param_")] == [
        "param_c_hat", "param_density", "param_l"
    ]  # fmt: skip
    l0 = np.asarray(px.paper_pendulum(3).l)
    assert z["param_l"].shape == (4, 3)
    assert np.all((z["param_l"] >= 0.95 * l0) & (z["param_l"] <= 1.05 * l0))
    assert np.all((z["param_c_hat"] >= 0.005) & (z["param_c_hat"] <= 0.02))
    assert np.all(z["param_density"] > 0) and np.all(np.abs(z["param_density"] - 7850) < 500)
    assert s["n"] == 3 and s["start"] == "zero" and s["rtol"] == 1e-6 and s["atol"] == 1e-13
    assert s["guard"] == "tikhonov" and s["delta"] == 1e-14
    assert s["density_halfwidth"] is None
    assert s["uncertainty_options"] == ["l=uniform:±5%", "density=normal:7850,50",
                                        "c_hat=uniform:0.005,0.02"]  # fmt: skip
    u = s["uncertainty"]["dists"]
    assert u["density"] == {"distribution": "normal", "mean": 7850.0, "std": 50.0,
                            "low": np.finfo(float).tiny, "high": None}  # fmt: skip
    assert u["l"]["low"] == (l0 - l0 * 5 / 100).tolist() and u["c_hat"]["high"] == 0.02
    assert s["within_bounds_fraction"] == z["within_bounds"].mean()
    model = px.UncertaintyModel.from_json(s["uncertainty"])
    vals, _ = model.sample(jax.random.PRNGKey(s["seed"]), px.paper_pendulum(s["n"]), s["samples"])
    for k, v in vals.items():
        np.testing.assert_array_equal(z[f"param_{k}"], v, err_msg=k)
    assert (out / "worst_sample_tracking.png").stat().st_size > 0
    rerun = shlex.split(s["rerun"])
    assert rerun[:2] == ["pendax", "sweep"]
    assert main([*rerun[1:], "--out", str(tmp_path / "rerun"), "--no-figures", "--quiet"]) == 0
    again = np.load(tmp_path / "rerun" / "samples.npy")
    assert again.dtype == z.dtype
    for k in z.dtype.names:
        np.testing.assert_array_equal(again[k], z[k], err_msg=k)


def test_pendax_tune_with_its_defaults_lowers_the_objective_at_every_iteration(tmp_path):
    """The README's tuning example, as a user runs it: `pendax tune --steps 5` (effort over
    3 s, case (i), Adam, the tuner's rtol 1e-9 and approach limit), through the A = 0
    hand-over at t* = 0.65 s.
    Issue 21: no iteration may raise the objective by more than 0.1 %. A later run (a new
    process: this one's loaded programs forgotten) loads the value-and-gradient program that
    the first one kept in the cache, traced, and takes the same iterations bit for bit."""
    out = tmp_path / "tune"
    assert main(["tune", "--steps", "5", "--quiet", "--out", str(out)]) == 0
    history = json.loads((out / "history.json").read_text())
    J = [h["objective"] for h in history]
    assert len(J) == 6
    assert all(b <= a * (1 + 1e-3) for a, b in zip(J, J[1:], strict=False)), J
    assert J[-1] < J[0]
    # the README prints (2026-12-24): 2 -> 1.88815 -> 1.78431 -> 1.68835 -> 1.60006 -> 1.51918
    np.testing.assert_allclose(J, [2.0, 1.88815, 1.78431, 1.68835, 1.60006, 1.51918], rtol=1e-4)
    _cache._CALLS.clear()
    before = _cache.program_counts()
    assert main(["tune", "--steps", "1", "--quiet", "--out", str(tmp_path / "again")]) == 0
    counts = _cache.program_counts(before)
    assert counts["loaded"] >= 1 and counts["exported"] == 0, counts  # the objective: not traced
    again = json.loads((tmp_path / "again" / "history.json").read_text())
    strip = lambda h: {k: v for k, v in h.items() if k != "time_s"}
    assert [strip(h) for h in again] == [strip(h) for h in history[:2]]
