"""`pendax reproduce` writes every promised file, and its summary agrees with its data."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from pendax._cli import main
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
    leaves no samples.npy nor a temporary; --force replaces only what pendax wrote."""
    out = tmp_path / "sweep"
    argv = ["sweep", "--chunk", "3", "--t1", "1.0", "--out", str(out), "--quiet"]
    assert main([*argv, "--samples", "5"]) == 0
    files = ["samples.npy", "summary.json", "histograms.png", "worst_sample_tracking.png"]
    for f in files:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert sorted(p.name for p in out.iterdir()) == sorted([*files, MANIFEST])
    assert sorted(json.loads((out / MANIFEST).read_text())) == sorted(files)
    s = json.loads((out / "summary.json").read_text())
    for k in ("samples", "succeeded", "failed", "within_bounds_fraction", "max_abs_e_quantiles",
              "max_abs_edot_quantiles", "worst_sample", "beta_required_max", "wall_time_s",
              "samples_per_second", "devices"):  # fmt: skip
        assert k in s, k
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

    def crash(self):
        held = json.loads((out / MANIFEST).read_text())
        assert [n for n in held if n.startswith(".samples.tmp")], held  # --force would clear it
        raise RuntimeError("simulated crash")

    (out / "notes.txt").write_text("mine")
    with monkeypatch.context() as m:
        m.setattr(SweepChunk, "records", crash)
        assert main([*argv, "--samples", "5", "--force", "--no-figures"]) == 2
    assert "simulated crash" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "notes.txt"]
    assert json.loads((out / MANIFEST).read_text()) == []
    assert main([*argv, "--force", "--no-figures", "--samples", "2"]) == 0
    assert np.load(out / "samples.npy").shape == (2,) and (out / "notes.txt").read_text() == "mine"
    # a killed run leaves its temporary, listed in the manifest: --force clears it
    with pytest.raises(RuntimeError, match="1 of 3 rows"):
        with stream_records(out / "more.npy", 3, out) as append:
            append(np.zeros(1))
            (left,) = out.glob(".more.tmp*")
            prepare_folder(out, force=True)
            assert not left.exists() and sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    with pytest.raises(SystemExit) as err:
        main(["sweep", "--samples", "0", "--out", str(out)])
    assert err.value.code == 2


def test_the_compilation_cache_serves_a_second_run_and_changes_nothing(tmp_path):
    """`pendax reproduce` keeps its compiled programs in PENDAX_CACHE_DIR: `--no-cache` writes
    none, a first run writes them, a second adds none (every program came from the cache), and
    all three summaries hold the same numbers."""
    cache = tmp_path / "xla"
    env = {**os.environ, "PENDAX_CACHE_DIR": str(cache)}

    def run(out, *extra):
        cmd = [sys.executable, "-m", "pendax._cli", "reproduce", "--case", "i", "--t1", "1.0",
               "--no-figures", "--quiet", "--out", str(tmp_path / out), *extra]  # fmt: skip
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr[-2000:]
        s = json.loads((tmp_path / out / "case_i" / "summary.json").read_text())
        return {k: v for k, v in s.items() if k != "meta" and not k.endswith("time_s")}

    off = run("off", "--no-cache")
    assert not cache.exists() or not any(cache.iterdir())
    first = run("first")
    written = sorted(p.name for p in cache.iterdir())
    assert written
    second = run("second")
    assert sorted(p.name for p in cache.iterdir()) == written
    assert first == off and second == off
