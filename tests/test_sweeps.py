"""Monte-Carlo sweeps: batching, determinism, device/process invariance, failures, chunking,
streaming."""

import gc
import json
import os
import socket
import subprocess
import sys
import threading
import tracemalloc
import weakref
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendax as px
from pendax import _sweep_stats, _sweeps
from pendax._nominal_drive import tabulate_drive

pytestmark = pytest.mark.slow  # paper-scale solves or subprocesses: not in `make test-fast`

HERE = Path(__file__).parent
KEYS = (
    "max_abs_e",
    "max_abs_edot",
    "max_norm_s",
    "peak_abs_Qu",
    "beta_required",
    "final_error",
    "steps",
)


@pytest.fixture(scope="module")
def small():
    case = px.paper_case("i", n=3)
    return case, px.paper_uncertainty(3)


def _run(case, model, samples, **kw):
    kw.setdefault("t1", 0.5)
    return px.sweep(
        case.p, case.controller, case.smc, case.theta0, model, samples, seed=kw.pop("seed", 3), **kw
    )


def _take(batch, i):
    import jax

    return jax.tree_util.tree_map(lambda x: x[i : i + 1], batch)


def test_batch_equals_single_samples(small):
    """A sample's numbers do not depend on the other samples of its chunk, nor on its lane:
    the same 5 samples reversed, and each sample alone, give its bits."""
    case, model = small
    vals, actuals = model.sample(px_key(3), case.p, 5)
    batch = px.sweep_pendulums(case.p, case.controller, case.smc, case.theta0, actuals, t1=0.5)
    others = jax.tree_util.tree_map(lambda x: x[::-1], actuals)  # the same samples, other lanes
    rev = px.sweep_pendulums(case.p, case.controller, case.smc, case.theta0, others, t1=0.5)
    for i in range(5):
        one = px.sweep_pendulums(case.p, case.controller, case.smc, case.theta0,
                                 _take(actuals, i), t1=0.5, chunk_size=1)  # fmt: skip
        for k in KEYS:
            np.testing.assert_array_equal(rev.stats[k][4 - i], batch.stats[k][i], err_msg=k)
            np.testing.assert_array_equal(one.stats[k][0], batch.stats[k][i], err_msg=k)


def test_sweep_agrees_with_coupled_simulation(small):
    case, model = small
    r = _run(case, model, 2, chunk_size=2, t1=1.0)
    pa = case.p.with_densities(r.params["density"][1], px.PAPER_DENSITY)
    u = px.simulate_uncertain(case.p, pa, case.controller, case.smc, case.theta0, t1=1.0)
    assert r.stats["max_abs_e"][1] == pytest.approx(float(jnp.abs(u.e).max()), rel=2e-2)
    assert r.stats["beta_required"][1] == pytest.approx(float(u.beta_required.max()), rel=2e-2)
    assert r.stats["within_bounds"].all() and r.stats["success"].all()


def test_same_seed_same_results_and_chunking(small):
    case, model = small
    a = _run(case, model, 7, chunk_size=3)  # 7 is not a multiple of 3
    b = _run(case, model, 7, chunk_size=3)
    for k in KEYS:
        np.testing.assert_array_equal(a.stats[k], b.stats[k])
    c = _run(case, model, 9, chunk_size=3)  # more samples: the first 7 are the same draws
    np.testing.assert_array_equal(a.params["density"], c.params["density"][:7])
    for k in KEYS:
        np.testing.assert_array_equal(a.stats[k], c.stats[k][:7])
    assert len(a.stats["success"]) == 7
    d = _run(case, model, 7, chunk_size=3, seed=4)
    assert not np.allclose(a.params["density"], d.params["density"])
    s = a.summary()
    assert s["samples"] == 7 and s["succeeded"] == 7 and s["within_bounds_fraction"] == 1.0


def test_failed_sample_reported_with_parameters(small, monkeypatch):
    case, model = small
    r = _run(case, model, 3, chunk_size=3, max_steps=5)
    assert not r.stats["success"].any()
    s = r.summary()
    assert s["failed"] == 3 and len(s["failed_samples"]) == 3
    np.testing.assert_allclose(s["failed_samples"][1]["density"], r.params["density"][1])
    # a failed sample is out of bounds and never the worst sample
    assert not r.stats["within_bounds"].any() and s["within_bounds_fraction"] == 0.0
    assert s["worst_sample"] is None and s["beta_required_max"] is None
    monkeypatch.setattr(_sweep_stats, "FAILED_KEPT", 2)  # the list is bounded: the first ones
    assert [f["index"] for f in r.summary()["failed_samples"]] == [0, 1]


def _raw(e, edot, success, bounds_time=None, on_nominal=True):
    """A chunk's raw per-sample results (`_sweeps._chunk`'s input) with these maxima (and the
    last time the bounds were exceeded: 0, or 0.3 s where a maximum exceeds one)."""
    k = len(e)
    over = (np.asarray(e) > 1e-6) | (np.asarray(edot) > 1e-6)
    bt = np.where(over, 0.3, 0.0) if bounds_time is None else np.asarray(bounds_time, float)
    return {**{s: np.ones(k) for s in _sweeps.MAXIMA}, "max_abs_e": np.asarray(e, float),
            "max_abs_edot": np.asarray(edot, float), "success": np.asarray(success),
            "final_error": np.zeros(k), "steps": np.full(k, 10), "bounds_time": bt,
            "on_nominal": np.full(k, on_nominal), "param_l": np.arange(k, dtype=float)[:, None]
            * [1.0, 2.0]}  # fmt: skip


def test_summary_agrees_with_its_samples(small):
    """Two chunks built directly: a failed sample whose maxima (over the steps it took) are
    small is out of bounds, listed among the failures and not the worst sample (the worst of the
    successful ones is); `within_bounds_fraction` is the mean of the flags, in memory and
    streamed. (Before: the failure was flagged within bounds, reported as the worst sample, and
    the fraction disagreed with the flags.)"""
    case, _ = small
    be, bd = float(case.smc.bound_e), float(case.smc.bound_edot)
    raws = [_raw([1e-9, 3e-9, 2e-9], [1e-8, 1e-8, 1e-8], [True, False, True]),
            _raw([4e-9, 2 * be, -np.inf], [1e-8, 1e-8, -np.inf], [True, True, False])]  # fmt: skip
    times = np.linspace(0.0, 1.0, 5)
    chunks = [_sweeps._chunk(c, 3, 6, 0, raw, times) for c, raw in enumerate(raws)]
    flags = np.concatenate([c.stats["within_bounds"] for c in chunks])
    np.testing.assert_array_equal(flags, [True, False, True, True, False, False])
    stats = _sweeps.SweepStats(be, bd, float(case.smc.beta), float(case.smc.eps))
    for c in chunks:
        stats.add(c)
    cat = lambda name: {k: np.concatenate([getattr(c, name)[k] for c in chunks])
                        for k in getattr(chunks[0], name)}  # fmt: skip
    mem = _sweeps.SweepResult(
        be, bd, 1e5, 1e-4, 1.0, 1, 1, params=cat("params"), stats=cat("stats")
    )
    for s in (stats.summary(), mem.summary()):
        assert s["within_bounds_fraction"] == flags.mean() == 0.5
        assert s["failed"] == 2 and [f["index"] for f in s["failed_samples"]] == [1, 5]
        assert s["worst_sample"]["index"] == 4 and s["worst_sample"]["success"]
        assert s["worst_sample"]["l"] == [1.0, 2.0]
    assert mem.within_bounds_fraction == stats.within_bounds_fraction == 0.5
    only_failed = _sweeps.SweepStats(be, bd, 1e5, 1e-4)
    only_failed.add(_sweeps._chunk(0, 2, 2, 0, _raw([1e-9, 1e-9], [1e-9, 1e-9], [False] * 2),
                                   times))  # fmt: skip
    assert only_failed.summary()["worst_sample"] is None
    assert only_failed.summary()["within_bounds_fraction"] == 0.0


def test_one_failed_sample_and_the_callback_counts_samples(small):
    """A real sweep with one sample that fails (a NaN damping: every step rejected up to
    max_steps): it alone is out of bounds and failed, the worst sample is a successful one, and
    `callback` reports samples (2 then 3 of 3 in chunks of 2), not chunks (was 1 then 2 of 2)."""
    case, model = small
    vals, acts = model.sample(px_key(3), case.p, 3)
    acts = eqx.tree_at(lambda q: q.c_hat, acts, acts.c_hat.at[1].set(jnp.nan))
    calls = []
    r = px.sweep_pendulums(case.p, case.controller, case.smc, case.theta0, acts, params=vals,
                           t1=0.5, chunk_size=2, callback=lambda *a: calls.append(a[:2]))  # fmt: skip
    assert calls == [(2, 3), (3, 3)]
    np.testing.assert_array_equal(r.stats["success"], [True, False, True])
    np.testing.assert_array_equal(r.stats["within_bounds"], [True, False, True])
    s = r.summary()
    assert s["within_bounds_fraction"] == r.stats["within_bounds"].mean() == 2 / 3
    assert [f["index"] for f in s["failed_samples"]] == [1]
    score = np.maximum(
        r.stats["max_abs_e"] / s["bound_e"], r.stats["max_abs_edot"] / s["bound_edot"]
    )
    assert s["worst_sample"]["index"] == (0 if score[0] >= score[2] else 2)
    assert _sweeps.SweepStats.of(r).summary()["worst_sample"] == s["worst_sample"]


# what a summary holds apart from the timing and the quantiles (exact in memory, binned streamed)
_NOT_COMPARED = ("wall_time_s", "samples_per_second", "first_round_s",
                 "steady_samples_per_second", "quantiles", "max_abs_e_quantiles",
                 "max_abs_edot_quantiles", "envelopes")  # fmt: skip


def test_streamed_chunks_equal_the_in_memory_results(small):
    """`sink=` gets every chunk in sample order, bit for bit the in-memory per-sample results,
    and the streamed reductions give the in-memory summary (quantiles within one log bin)."""
    case, model = small
    mem = _run(case, model, 7, chunk_size=3)
    chunks = []
    st = _run(case, model, 7, chunk_size=3, sink=chunks.append)
    assert isinstance(st, _sweeps.SweepStats)
    assert [(c.start, len(c)) for c in chunks] == [(0, 3), (3, 3), (6, 1)]
    np.testing.assert_array_equal(np.concatenate([c.indices for c in chunks]), np.arange(7))
    rec = np.concatenate([c.records() for c in chunks])
    cols = {"param_density": mem.params["density"], **mem.stats}
    assert rec.dtype.names == tuple(cols)
    for k, v in cols.items():
        assert rec[k].dtype == v.dtype, k
        np.testing.assert_array_equal(rec[k], v, err_msg=k)
    a, b = st.summary(), mem.summary()
    assert {k: v for k, v in a.items() if k not in _NOT_COMPARED} == {
        k: v for k, v in b.items() if k not in _NOT_COMPARED
    }
    for key in ("max_abs_e_quantiles", "max_abs_edot_quantiles"):
        assert a[key]["q100"] == b[key]["q100"]
        for q, exact in b[key].items():
            assert exact * (1 - 1e-12) <= a[key][q] <= exact * 10**0.01 * (1 + 1e-12), (key, q)
    # the envelopes over time: the streamed bands within one log bin (20 a decade) above the
    # exact ones, the maxima exact
    ea, eb = a["envelopes"], b["envelopes"]
    assert ea["t"] == eb["t"] and len(ea["t"]) == _sweeps.ENVELOPE_POINTS and ea["t"][-1] == 0.5
    for key in _sweep_stats.ENVELOPES:
        assert ea[key]["q100"] == eb[key]["q100"], key
        for q, exact in eb[key].items():
            x, y = np.asarray(exact), np.asarray(ea[key][q])
            assert np.all((x * (1 - 1e-12) <= y) & (y <= x * 10**0.05 * (1 + 1e-12))), (key, q)
    with pytest.raises(ValueError, match="sink"):
        _run(case, model, 7, chunk_size=3, sink="samples.npy")


def test_streamed_sweep_keeps_nothing_per_sample(small):
    """With a sink, memory is bounded by the chunk: no chunk outlives its sink call, and 16x the
    samples (4096 vs 256, chunks of 64) peak at the same Python-side memory (tracemalloc, NumPy
    arrays included; cyclic garbage collected at every chunk), where keeping the per-sample
    results costs >= 82 B a sample (the in-memory path: ~200 B). Each size runs twice and its
    lower peak counts: with the chunks computed ahead on threads, a peak holds one more chunk or
    not by timing (one 256-sample sweep's peak moved by 65 kB between runs, more than the 37 kB
    that 256 vs 2048 allowed; 4096 allows 79 kB, measured 5-13 kB apart)."""
    case, model = small
    kw = dict(chunk_size=64, t1=0.05)
    _run(case, model, 64, **kw)  # compiles
    refs, peak = [], {256: [], 4096: []}

    def sink(chunk):
        gc.collect()  # fast: the heap before the sweep is frozen
        assert not refs or refs[-1]() is None  # the previous chunk is gone
        refs.append(weakref.ref(chunk))

    gc.collect()
    gc.freeze()
    try:
        for n in (256, 4096, 256, 4096):
            tracemalloc.start()
            st = _run(case, model, n, sink=sink, **kw)
            peak[n].append(tracemalloc.get_traced_memory()[1])
            tracemalloc.stop()
            assert st.samples == st.succeeded == n
            refs.clear()
    finally:
        gc.unfreeze()
    low = {n: min(v) for n, v in peak.items()}
    assert low[4096] - low[256] < 0.25 * 82 * (4096 - 256), peak


def _worker(out, *extra, env=None):
    return subprocess.run(
        [sys.executable, str(HERE / "sweep_worker.py"), str(out), *map(str, extra)],
        env={**os.environ, **(env or {})}, capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_results_do_not_depend_on_devices_or_processes(tmp_path):
    one = tmp_path / "one.npz"
    two_dev = tmp_path / "two_dev.npz"
    two_proc = tmp_path / "two_proc.npz"
    r = _worker(one, env={})
    assert r.returncode == 0, r.stderr[-2000:]
    r = _worker(two_dev, env={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    assert r.returncode == 0, r.stderr[-2000:]
    port = _free_port()
    procs = [
        subprocess.Popen(
            [sys.executable, str(HERE / "sweep_worker.py"), str(two_proc), str(i), "2", str(port)],
            env=dict(os.environ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for i in range(2)
    ]
    for pr in procs:
        _, err = pr.communicate(timeout=600)
        assert pr.returncode == 0, err[-2000:]
    a, b, c = (np.load(f) for f in (one, two_dev, two_proc))
    assert int(a["devices"]) == 1 and int(b["devices"]) == 2 and int(c["processes"]) == 2
    # every device runs the same compiled single-device program: bit-identical
    for k in ("success", "within_bounds", "p_density", *KEYS):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        np.testing.assert_array_equal(a[k], c[k], err_msg=k)


def test_every_sweep_runs_one_program_width(small, monkeypatch):
    """Whatever the sample count and `chunk_size`, every call runs the one program of `LANES`
    lanes (the last group padded), so the bits do not depend on either; the result and its
    summary record the width."""
    from pendax import _distributed
    from pendax._distributed import LANES, sweep_plan

    case, model = small
    widths = []
    real = _distributed._vmapped(_sweeps._TrackOne(20_000))

    def spy(shared, batch):
        widths.append(jax.tree_util.tree_leaves(batch)[0].shape[0])
        return real(shared, batch)

    monkeypatch.setattr(_distributed, "_vmapped", lambda fn: spy)
    runs = {c: _run(case, model, 3, chunk_size=c) for c in (None, 1, 2, 64)}
    assert set(widths) == {LANES} and len(widths) == 1 + 3 + 2 + 1
    assert all(r.lanes == LANES and r.summary()["lanes"] == LANES for r in runs.values())
    big = _run(case, model, LANES + 3)  # two groups: the samples of the second in other lanes
    for r in runs.values():
        for k in ("success", "within_bounds", *KEYS):
            np.testing.assert_array_equal(r.stats[k], runs[None].stats[k], err_msg=k)
            np.testing.assert_array_equal(big.stats[k][:3], r.stats[k], err_msg=k)
    # (samples, chunk_size, device count) -> (per device, devices, chunks)
    plans = {(1, None, 1): (64, 1, 1), (5, None, 4): (64, 1, 1), (64, None, 2): (64, 1, 1),
             (65, None, 2): (64, 2, 1), (200, None, 2): (64, 2, 2), (7, 3, 2): (3, 2, 2),
             (7, 3, 8): (3, 3, 1)}  # fmt: skip
    assert {k: sweep_plan(*k) for k in plans} == plans
    for bad in (0, -1, True, 2.5, "8"):
        with pytest.raises(ValueError, match="chunk_size"):
            sweep_plan(8, bad, 1)
    with pytest.raises(ValueError, match="samples"):
        sweep_plan(0, None, 1)


def test_groups_run_on_threads_at_once_and_change_no_number(small, monkeypatch):
    """A device runs `threads` 64-lane groups at once (XLA:CPU runs one program's operations
    one after another, so this is what puts a sweep on the machine's cores), each program's
    first group alone (it compiles), and no number depends on it: 3 chunks of 64 at threads
    1, 2 and 3, bit for bit. A bad `threads` is refused before any compute."""
    from pendax import _distributed
    from pendax._distributed import LANES

    case, model = small
    real = _distributed._vmapped(_sweeps._TrackOne(20_000))
    lock, events, gate = threading.Lock(), [], {}

    def spy(shared, batch):
        with lock:
            events.append("in")
            first = gate.get("left", 0) > 0
            gate["left"] = gate.get("left", 0) - first
        if first:  # the first `threads` calls pass once all of them are inside at the same time
            gate["barrier"].wait()
        out = jax.block_until_ready(real(shared, batch))
        with lock:
            events.append("out")
        return out

    monkeypatch.setattr(_distributed, "_vmapped", lambda fn: spy)
    runs = {1: _run(case, model, 3 * LANES, chunk_size=LANES, threads=1)}
    assert events == ["in", "out"] * 3  # one after another
    monkeypatch.setattr(_distributed, "_LEADERS", {})  # as in a fresh process
    events.clear()
    runs["first"] = _run(case, model, 3 * LANES, chunk_size=LANES, threads=3)
    assert events[:2] == ["in", "out"] and events.count("in") == 3  # the first call alone
    for threads in (2, 3):
        events.clear()
        gate.update(barrier=threading.Barrier(threads, timeout=120), left=threads)
        runs[threads] = _run(case, model, 3 * LANES, chunk_size=LANES, threads=threads)
        # the barrier let the first `threads` calls through only once all were inside
        assert events[:threads] == ["in"] * threads and events.count("in") == 3
    for threads in ("first", 2, 3):
        for k in ("success", "within_bounds", *KEYS):
            np.testing.assert_array_equal(runs[threads].stats[k], runs[1].stats[k], err_msg=k)
        for k in runs[1].series:
            np.testing.assert_array_equal(runs[threads].series[k], runs[1].series[k], err_msg=k)
    for bad in (0, -2, True, 1.5):
        with pytest.raises(ValueError, match="threads"):
            _run(case, model, 3, threads=bad)


def _cli_sweep(out, env, samples=80):
    cmd = [sys.executable, "-m", "pendax._cli", "sweep", "--samples", str(samples), "--seed", "3",
           "--case", "i", "--no-figures", "--quiet", "--out", str(out)]  # fmt: skip
    return subprocess.run(cmd, env={**os.environ, **env}, capture_output=True, text=True,
                          timeout=900)  # fmt: skip


def test_cli_sweep_does_not_depend_on_the_device_count_in_the_paper_setting(tmp_path):
    """The paper's system (n = 10, 25 s), the CLI and its default chunk (64 per device): 80
    samples on one device (two chunks) and on two forced host devices (one chunk split in two)
    give bit-identical per-sample results. (With an SPMD `shard_map` over the devices, step
    counts differed by up to 36 and max |e_a| by 2.8e-3 relative.)"""
    r1 = _cli_sweep(tmp_path / "one", {})
    assert r1.returncode == 0, r1.stderr[-2000:]
    r2 = _cli_sweep(tmp_path / "two", {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    assert r2.returncode == 0, r2.stderr[-2000:]
    a, b = (np.load(tmp_path / d / "samples.npy") for d in ("one", "two"))
    s1, s2 = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("one", "two"))
    assert s2["devices"] == 2 and s1["devices"] == 1 and s1["lanes"] == s2["lanes"] == 64
    assert a.dtype == b.dtype and "steps" in a.dtype.names and len(a) == 80
    # the README's sweep example: every sample succeeds within the Eq. (45) bounds
    assert a["success"].all() and a["within_bounds"].all()
    for k in a.dtype.names:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # 8 samples in chunks of 8 (the same program, other calls) and one group at a time (the
    # 80-sample run kept `host_threads` at once, 2 on a 2-core machine): their bits in it
    # (with the old per-width programs, 8 against 64 lanes: max |e_a| 9e-5 apart, |ė_a| 1e-3)
    r3 = subprocess.run(
        [sys.executable, "-m", "pendax._cli", "sweep", "--samples", "8", "--chunk", "8", "--seed",
         "3", "--case", "i", "--no-figures", "--quiet", "--threads", "1", "--out",
         str(tmp_path / "eight")],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert r3.returncode == 0, r3.stderr[-2000:]
    c = np.load(tmp_path / "eight" / "samples.npy")
    assert c.dtype == a.dtype and len(c) == 8
    for k in a.dtype.names:
        np.testing.assert_array_equal(c[k], a[k][:8], err_msg=k)


def test_cli_sweep_runs_as_two_processes_from_the_command_line(tmp_path):
    """`pendax sweep --coordinator ... --num-processes 2 --process-id I` (the README's
    two-process example on one machine) gives the one-process results, bit for bit; 3 chunks,
    so the second round has a chunk for process 0 only."""
    base = ["--samples", "6", "--chunk", "2", "--t1", "0.5", "--seed", "11", "--no-figures",
            "--quiet"]  # fmt: skip
    cmd = [sys.executable, "-m", "pendax._cli", "sweep", *base]
    one = subprocess.run([*cmd, "--out", str(tmp_path / "one")], capture_output=True, text=True,
                         timeout=900)  # fmt: skip
    assert one.returncode == 0, one.stderr[-2000:]
    port = _free_port()
    procs = [
        subprocess.Popen(
            [
                *cmd,
                "--out",
                str(tmp_path / "two"),
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for i in range(2)
    ]
    for pr in procs:
        _, err = pr.communicate(timeout=900)
        assert pr.returncode == 0, err[-2000:]
    a, b = (np.load(tmp_path / d / "samples.npy") for d in ("one", "two"))
    assert json.loads((tmp_path / "two" / "summary.json").read_text())["processes"] == 2
    assert a.dtype == b.dtype and len(a) == 6
    for k in a.dtype.names:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_bad_input(small):
    case, model = small
    with pytest.raises(ValueError, match="samples"):
        _run(case, model, 0)
    with pytest.raises(ValueError, match="chunk_size"):
        _run(case, model, 2, chunk_size=0)
    with pytest.raises(ValueError, match="low < high"):
        px.Uniform(8000.0, 7000.0)
    with pytest.raises(ValueError, match="std"):
        px.Normal(7850.0, -1.0)
    with pytest.raises(ValueError, match="low < mean < high"):
        px.Normal(7850.0, 10.0, low=7900.0, high=8000.0)
    with pytest.raises(ValueError, match="unknown parameter"):
        px.UncertaintyModel({"mass": px.Uniform(1.0, 2.0)})
    with pytest.raises(ValueError, match="positive"):
        px.UncertaintyModel({"l": px.Uniform(-1.0, 2.0)})


def test_other_parameters_and_normal(small):
    case, _ = small
    model = px.UncertaintyModel({
        "l": px.Normal(case.p.l, 0.01 * case.p.l, 0.9 * case.p.l, 1.1 * case.p.l),
        "density": px.Uniform(7700.0, 8000.0),
    })  # fmt: skip
    vals, batch = model.sample(px_key(0), case.p, 50)
    assert vals["l"].shape == (50, 3)
    assert np.all(vals["l"] >= 0.9 * np.asarray(case.p.l)) and np.all(
        vals["l"] <= 1.1 * np.asarray(case.p.l)
    )
    np.testing.assert_allclose(batch.l, vals["l"])
    np.testing.assert_allclose(batch.m, np.asarray(case.p.m) * vals["density"] / 7850.0, rtol=1e-14)
    # sample i depends only on (key, i)
    vals10, _ = model.sample(px_key(0), case.p, 10)
    np.testing.assert_array_equal(vals10["l"], vals["l"][:10])


def px_key(i):
    import jax

    return jax.random.PRNGKey(i)


_MEMORY_SCRIPT = """
import resource, sys
import pendax as px

case = px.paper_case("i", n=3)
res = px.sweep(case.p, case.controller, case.smc, case.theta0, px.paper_uncertainty(3), int(sys.argv[1]),
               seed=0, t1=0.3, chunk_size=4, max_steps=20_000)
assert res.stats["success"].all()
print("MAXRSS", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def test_peak_memory_does_not_grow_with_samples():
    """Chunking bounds memory: 256 samples peak at the same resident size as 8 (same chunk).
    Each sample's per-step buffer is 20,000 x 5 float64 = 0.8 MB: unchunked, 256 samples would
    add ~200 MB to a ~0.7 GB process."""
    rss = {}
    for n in (8, 256):
        r = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, str(n)], capture_output=True, text=True,
                           timeout=600, env=dict(os.environ))  # fmt: skip
        assert r.returncode == 0, r.stderr[-2000:]
        rss[n] = int(r.stdout.split("MAXRSS")[-1])
    assert rss[256] <= 1.1 * rss[8], rss


def test_a_sample_does_not_depend_on_its_lane_in_the_paper_setting():
    """The paper's system (n = 10, 25 s, through the A = 0 hand-over): 8 samples, and the same
    samples rotated by 5 lanes, give bit-identical numbers (the tracking-error solve amplifies
    round-off, so any lane-dependent code would show: at 8-lane programs it moved max |e_a| by
    1e-3)."""
    case = px.paper_case("i")
    _, acts = px.paper_uncertainty(case.p.n).sample(px_key(3), case.p, 8)
    rot = jax.tree_util.tree_map(lambda x: jnp.roll(x, 5, axis=0), acts)
    a, b = (
        px.sweep_pendulums(case.p, case.controller, case.smc, case.theta0, x) for x in (acts, rot)
    )
    assert a.stats["success"].all()
    for k in KEYS:
        np.testing.assert_array_equal(np.roll(b.stats[k], -5), a.stats[k], err_msg=k)


def test_recording_gives_diffrax_saveat_numbers_in_the_paper_setting():
    """The sweep's per-sample solve (`Recording`: maxima and bounds_time folded at accepted
    steps, the envelope grid read off each step's dense output) against the readable route
    through `diffrax.SubSaveAt(steps=..., ts=...)` (`benchmarks._saveat_sweep`), on the
    paper's system through t* (n = 10, 25 s), 64 lanes, half of them started off the nominal
    state (Remark 5: bounds_time > 0): every per-sample statistic bit for bit, the envelopes
    to round-off (measured: 1.8e-13 relative in β, its largest eigenvalue taken otherwise)."""
    from benchmarks._saveat_sweep import SaveAtTrackOne
    from pendax._distributed import device_map

    case = px.paper_case("i")
    p, n = case.p, case.p.n
    nominal = px.solve_nominal_dense(p, case.controller, case.theta0, 25.0, 1e-10, 1e-12)
    _, acts = px.paper_uncertainty(n).sample(px_key(11), p, 64)
    e0 = jnp.where(jnp.arange(64)[:, None] % 2 == 0, 0.0, 3e-5) * jnp.ones((64, n))
    tol = tuple(jnp.asarray(x, jnp.float64) for x in (25.0, 1e-7, 1e-14))
    drive = tabulate_drive(nominal, p, case.controller)
    theta_f = case.controller.V.theta_f * jnp.ones(n)
    shared = (nominal, drive, p, case.controller, case.smc, theta_f, tol)
    batch = (acts, e0, jnp.zeros((64, n)))
    dev = tuple(jax.local_devices()[:1])
    new = device_map(_sweeps._TrackOne(20_000), dev)(shared, batch)
    ref = device_map(SaveAtTrackOne(20_000), dev)(shared, batch)
    assert np.asarray(new["success"]).all()
    assert 0 < np.count_nonzero(np.asarray(new["bounds_time"])) <= 32
    for k in ref:
        if k.startswith("series_"):
            np.testing.assert_allclose(new[k], ref[k], rtol=1e-12, atol=0, err_msg=k)
        else:
            np.testing.assert_array_equal(new[k], ref[k], err_msg=k)


def test_the_sweeps_pages_harder_uncertainty_in_its_setting():
    """docs/sweeps.md, 'Harder uncertainty' (the sweeps notebook's hardest model: density
    7850 ± 50 %, lengths ± 20 %; 16 samples, seed 1, case (i), 25 s). Measured: β required at
    most 1.77e4 (below the paper's 1e5); at β = 1e4 the certificate covers 9 of 16 samples and
    all 16 stay within the Eq. (45) bounds; max |e_a| = 8.56e-4 / β from β = 1e5 down to 10;
    every sample within the bounds at β = 100, 2 at 30, none at 10; no solve fails."""
    case = px.paper_case("i")
    hard = px.UncertaintyModel(
        {"density": px.Uniform(3925.0, 11775.0), "l": px.Uniform(case.p.l * 0.8, case.p.l * 1.2)}
    )
    seen = {}
    for beta in (1e5, 1e4, 100.0, 30.0, 10.0):
        smc = px.SlidingModeController(k=10.0, eps=1e-4, beta=beta)
        st = px.sweep(case.p, case.controller, smc, case.theta0, hard, 16, seed=1, t1=25.0,
                      progress=False).stats  # fmt: skip
        assert st["success"].all(), beta
        met = st["beta_required"] <= beta
        assert st["within_bounds"][met].all(), beta  # Eq. (53) is sufficient
        seen[beta] = (met.mean(), st["within_bounds"].mean())  # certified, within bounds
        assert st["max_abs_e"].max() * beta == pytest.approx(8.56e-4, rel=0.1), beta
        if beta == 1e5:
            assert st["beta_required"].max() == pytest.approx(1.77e4, rel=0.1)
    assert seen[1e5] == (1.0, 1.0)
    assert 0.25 < seen[1e4][0] < 0.85 and seen[1e4][1] == 1.0, seen[1e4]
    assert seen[100.0][1] == 1.0 and 0 < seen[30.0][1] < 0.5 and seen[10.0][1] == 0.0, seen
