"""Results that never lose work: the CLI checks its folder and options before any compute,
refuses to mix runs, writes atomically and says what produced each summary."""

import argparse
import json
import time

import numpy as np
import pytest

import pendax as px
from pendax import _outputs
from pendax._cli import build_parser, main


@pytest.fixture
def no_compute(monkeypatch):
    """Any solve fails the test: the error must come before the compute."""

    def boom(*a, **k):
        raise AssertionError("a solve ran before the input was checked")

    for name in ("simulate", "simulate_uncertain", "sweep", "run_tuning_report"):
        monkeypatch.setattr(px, name, boom)


@pytest.mark.parametrize("cmd", ["reproduce", "sweep", "tune"])
def test_out_that_is_a_file_is_refused_before_compute(tmp_path, capsys, no_compute, cmd):
    f = tmp_path / "a_file"
    f.write_text("mine")
    assert main([cmd, "--out", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("pendax: error: --out") and "not a folder" in err[-1]
    assert f.read_text() == "mine"


def test_out_that_cannot_be_written_is_refused_before_compute(capsys, no_compute):
    assert main(["reproduce", "--out", "/proc/pendax-results"]) == 2
    assert "cannot write there" in capsys.readouterr().err


def test_non_empty_out_is_refused_unless_forced(tmp_path, capsys, no_compute):
    (tmp_path / "notes.txt").write_text("a user's file")
    assert main(["sweep", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and "--force" in err
    assert (tmp_path / "notes.txt").read_text() == "a user's file"


def test_force_clears_only_what_pendax_wrote(tmp_path):
    out = tmp_path / "res"
    _outputs.prepare_folder(out)
    _outputs.write_json(out / "case_i" / "summary.json", {"old": True}, root=out)
    _outputs.write_atomic(out / "case_i" / "angles.png", lambda p: p.write_bytes(b"png"), out)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        _outputs.prepare_folder(out)
    _outputs.prepare_folder(out, force=True)
    assert sorted(p.name for p in out.rglob("*")) == ["notes.txt"]


def test_a_crashed_write_leaves_no_file(tmp_path):
    def half_then_crash(path):
        path.write_bytes(b"half a file")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        _outputs.write_atomic(tmp_path / "trajectory.npz", half_then_crash)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow  # compiles for 13-39 s (measured): not in `make test-fast`
def test_reproduce_writes_metadata_and_no_temporary_files(tmp_path):
    out = tmp_path / "r"
    argv = ["reproduce", "--t1", "0.3", "--no-figures", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    s = json.loads((out / "case_i" / "summary.json").read_text())
    meta = s["meta"]
    assert meta["pendax_version"] == px.__version__
    assert "reproduce" in meta["command"] and meta["timestamp_utc"].endswith("+00:00")
    assert meta["units"]["theta"] == "rad" and meta["units"]["Qc"] == "N m"
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    written = json.loads((out / _outputs.MANIFEST).read_text())
    assert sorted(written) == ["case_i/summary.json", "case_i/trajectory.npz"]
    assert main(argv) == 2  # the same folder again: refused
    assert main([*argv, "--force"]) == 0


@pytest.mark.parametrize(
    "argv",
    [
        ["reproduce", "--gif-fps", "0"],
        ["reproduce", "--t1", "1", "--t1", "2"],
        ["sweep", "--seed", "-1"],
        ["sweep", "--seed", str(2**64)],
        ["sweep", "--samples", "0"],
        ["sweep", "--chunk", "0"],
        ["sweep", "--process-id", "0"],
        ["sweep", "--coordinator", "127.0.0.1:1234"],
        ["sweep", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"],
        ["tune", "--steps", "0"],
    ],
)
def test_bad_options_exit_2_before_compute(argv, no_compute, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "error:" in capsys.readouterr().err


def test_tune_samples_without_a_robust_objective_is_refused(tmp_path, capsys, no_compute):
    assert main(["tune", "--samples", "4", "--objective", "effort", "--out", str(tmp_path)]) == 2
    assert "no effect" in capsys.readouterr().err


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and px.__version__ in capsys.readouterr().out


def test_every_option_has_a_help_text():
    ap = build_parser()
    subs = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    for name, sp in subs.choices.items():
        for action in sp._actions:
            if action.option_strings and action.dest != "help":
                assert action.help, f"{name} {action.option_strings}"


def test_api_validation_at_the_door():
    case = px.paper_case("i", n=3)
    bad = np.array([0.1, np.nan, 0.0])
    with pytest.raises(ValueError, match="theta0: must be finite"):
        px.simulate(case.p, case.controller, bad)
    with pytest.raises(ValueError, match="thetadot0: must be finite"):
        px.simulate(case.p, case.controller, case.theta0, np.array([np.inf, 0, 0]))
    with pytest.raises(ValueError, match="dt_save"):
        px.simulate(case.p, case.controller, case.theta0, dt_save=0.0)


def test_a_start_too_fast_for_max_steps_is_refused_before_compute():
    """The issue's case: thetadot0 = 1e8 rad/s used to run out of steps after ~4 s with a hint
    about tolerances; now a ValueError naming the state comes first (estimated 1e8 rad of
    travel against 2 rad a step). 1e2 rad/s is accepted (it integrates, in 4,007 steps)."""
    case = px.paper_case("i", n=3)
    fast = np.array([1e8, 0.0, 0.0])
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"thetadot0: max \|thetadot0\| = 1e\+08 rad/s"):
        px.simulate(case.p, case.controller, case.theta0, fast, t1=25.0)
    with pytest.raises(ValueError, match=r"thetadot_a0: .* raise max_steps"):
        px.simulate_uncertain(case.p, case.p_actual, case.controller, case.smc, case.theta0,
                              thetadot_a0=fast)  # fmt: skip
    with pytest.raises(ValueError, match="thetadot0: .* over t1 = 10 s"):
        px.simulate(case.p, None, case.theta0, fast / 1e3, t1=10.0, max_steps=1000)
    assert time.perf_counter() - t0 < 5.0  # refused before any compile
    # the bound sits far from runs that succeed: 100 rad/s needs 4,007 steps (case i, n = 10)
    from pendax._simulate import ANGLE_PER_STEP, _check_reachable

    _check_reachable(case.controller, (np.full(3, 100.0),), 25.0, 4007, "thetadot0")
    assert 100.0 / 4007 < ANGLE_PER_STEP / 50
    with pytest.raises(ValueError, match="ts:"):
        px.simulate(case.p, case.controller, case.theta0, t1=1.0, ts=[0.0, 2.0])
    ten = px.paper_case("i", n=10)
    with pytest.raises(ValueError, match="controller: its target theta_f"):
        px.simulate(case.p, ten.controller, case.theta0)
    with pytest.raises(ValueError, match="controller.N"):
        px.simulate(case.p, px.LyapunovController(case.controller.V, N=np.eye(4)), case.theta0)
    with pytest.raises(ValueError, match="seed"):
        px.sweep(case.p, case.controller, case.smc, case.theta0, px.paper_uncertainty(3), 2,
                 seed=2**64)  # fmt: skip
    with pytest.raises(ValueError, match="n = 3 bodies"):
        px.paper_uncertainty(10).sample(np.zeros(2, np.uint32), case.p, 2)
    with pytest.raises(ValueError, match="g: gravity must be positive"):
        px.paper_pendulum(3, g=0.0)
    with pytest.raises(ValueError, match="low="):
        px.UncertaintyModel({"l": px.Normal(0.5, 0.01)})


@pytest.mark.parametrize(
    "vertices, match",
    [
        ([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0]], "folds back"),  # a spike back along an edge
        ([[0, 0], [2, 0], [1, 0], [1, 1]], "folds back"),
        ([[0, 0], [1, 0], [1, 0], [0, 1]], "repeats"),
        ([[0, 0], [2, 0], [2, 2], [1, 0], [0, 2]], "touches"),  # a vertex on another edge
        ([[0, 0], [1, 0], [0, 1], [1, 1]], "crosses"),
    ],
)
def test_polygons_that_touch_or_fold_are_refused(vertices, match):
    with pytest.raises(ValueError, match=match):
        px.polygon_area_centroid_inertia(vertices)


def test_hinges_far_outside_the_body_are_refused():
    sq = [[0, 0], [1, 0], [1, 1], [0, 1]]
    with pytest.raises(ValueError, match="lower_hinge: lies"):
        px.polygon_body(sq, [0.5, 1.0], [5.0, 5.0], 0.01, 7850.0)
    body = px.polygon_body(sq, [0.5, 1.0], [0.5, 0.0], 0.01, 7850.0)  # on the edges: fine
    assert body.l == pytest.approx(1.0)
    px.polygon_body(sq, [0.5, 1.1], [0.5, 0.0], 0.01, 7850.0)  # a lug just outside: fine


@pytest.mark.slow  # compiles for 13-39 s (measured): not in `make test-fast`
def test_phases_on_stderr_quiet_silences_them_and_progress_keeps_the_timings(tmp_path, capsys):
    argv = ["reproduce", "--t1", "0.35", "--no-figures"]  # a t1 no other test compiles
    assert main([*argv, "--out", str(tmp_path / "a"), "--progress"]) == 0
    err = capsys.readouterr().err
    for phase in ("progress meter", "compile + solve", "solve again, timed"):
        assert phase in err, phase
    s = json.loads((tmp_path / "a" / "case_i" / "summary.json").read_text())
    # the timed run reuses the compiled solve: it is far shorter than the compilation
    assert s["wall_time_s"] < 0.5 * s["compile_time_s"], s
    assert main([*argv, "--out", str(tmp_path / "b"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("t1", [0.35, 0.3, 1.5, 0.07, 0.355, 25.0])
def test_default_save_grid_increases_and_ends_on_t1(t1):
    """0.35 s used to give a grid ending 0.35000000000000003, 0.35 (not increasing)."""
    from pendax._simulate import _default_ts

    ts = _default_ts(t1, 0.01)
    assert np.all(np.diff(ts) > 0) and ts[-1] == t1 and ts[0] == 0.0
