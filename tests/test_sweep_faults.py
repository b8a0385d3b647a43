"""Sweeps that lose nothing: resumed after a kill (in the library and from the command line),
a peer process that dies, a disk that fills up, a folder removed under a running sweep."""

import json
import os
import pickle
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import pendax as px
from pendax import _sweep_folder

pytestmark = pytest.mark.slow  # subprocesses of the CLI

# what differs between an uninterrupted and a resumed sweep's summary: timings and meta
TIMINGS = ("wall_time_s", "samples_per_second", "first_round_s", "steady_samples_per_second",
           "meta")  # fmt: skip


@pytest.fixture(scope="module")
def small():
    case = px.paper_case("i", n=3)
    return case, px.paper_uncertainty(3)


def _run(case, model, samples, **kw):
    return px.sweep(case.p, case.controller, case.smc, case.theta0, model, samples, seed=3,
                    t1=0.5, **kw)  # fmt: skip


def _same_summary(a: dict, b: dict, also=()) -> None:
    for k in set(a) | set(b):
        if k not in (*TIMINGS, *also):
            assert a.get(k) == b.get(k), k


def test_a_resumed_sweep_is_the_uninterrupted_one(small):
    """`checkpoint=` hands over the running `SweepStats` after each chunk; `resume=` one of them
    (pickled, as the CLI stores it) continues after its samples, in other chunks, and ends with
    the uninterrupted sweep's records and summary, bit for bit."""
    case, model = small
    chunks, saved = [], []
    full = _run(case, model, 7, chunk_size=2, sink=chunks.append,
                checkpoint=lambda st: saved.append(pickle.dumps(st)))  # fmt: skip
    stats = [pickle.loads(b) for b in saved]
    assert [s.samples for s in stats] == [2, 4, 6, 7] and all(s.total == 7 for s in stats)
    later = []
    res = _run(case, model, 7, chunk_size=3, sink=later.append, resume=stats[1])
    assert [(c.start, len(c)) for c in later] == [(4, 3)]
    a = np.concatenate([c.records() for c in chunks])
    b = np.concatenate([*(c.records() for c in chunks[:2]), *(c.records() for c in later)])
    assert a.dtype == b.dtype
    for k in a.dtype.names:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    _same_summary(full.summary(), res.summary())
    assert stats[1].samples == 4  # the checkpoint itself is not changed
    # a finished checkpoint resumes to itself, computing nothing
    assert (
        _run(case, model, 7, sink=later.append, resume=stats[-1]).summary() == stats[-1].summary()
    )
    with pytest.raises(ValueError, match="7 samples, this one has 8"):
        _run(case, model, 8, sink=later.append, resume=stats[1])
    with pytest.raises(ValueError, match="need a sink"):
        _run(case, model, 7, resume=stats[1])


def _sweep_cmd(out, *extra):
    # the paper's pendulum and controller through t* (t1 = 3 s), small chunks to kill between
    return [sys.executable, "-m", "pendax._cli", "sweep", "--samples", "12", "--chunk", "2",
            "--t1", "3", "--seed", "5", "--no-figures", "--out", str(out), *extra]  # fmt: skip


def _wait_for(log: Path, text: str, proc, timeout=600.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if log.exists() and text in log.read_text():
            return
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode} before {text!r}: {log.read_text()}")
        time.sleep(0.2)
    raise AssertionError(f"no {text!r} after {timeout} s")


def _results(folder: Path):
    return np.load(folder / "samples.npy"), json.loads((folder / "summary.json").read_text())


def _assert_same(a, b, also=()) -> None:
    (ra, sa), (rb, sb) = a, b
    assert ra.dtype == rb.dtype and len(ra) == len(rb) == 12
    for k in ra.dtype.names:
        np.testing.assert_array_equal(ra[k], rb[k], err_msg=k)
    _same_summary(sa, sb, also)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "whole"
    r = subprocess.run(_sweep_cmd(out, "--quiet"), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    return _results(out)


def _resume(out, *extra):
    r = subprocess.run(_sweep_cmd(out, "--resume", "--quiet", *extra), capture_output=True,
                       text=True, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    return r


def test_a_killed_cli_sweep_resumes_to_the_uninterrupted_results(tmp_path, uninterrupted):
    """`pendax sweep` killed with SIGKILL after 6 of 12 samples leaves `samples.partial.npy` (a
    valid file of the complete samples) and its checkpoint; `--resume` ends with the
    uninterrupted `samples.npy` and summary, bit for bit (timings aside). Killed again and left
    as a kill in the middle of a write leaves it (half a record appended, a half-written
    checkpoint temporary), it resumes all the same. A resume with other options is refused in
    one line, a plain rerun is told to resume, and a finished sweep has nothing to resume."""
    out, log = tmp_path / "killed", tmp_path / "log.txt"
    with open(log, "w") as fh:
        proc = subprocess.Popen(_sweep_cmd(out), stderr=fh, stdout=subprocess.DEVNULL)
    _wait_for(log, "6/12 samples", proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(60)
    part = np.load(out / "samples.partial.npy")
    assert 6 <= len(part) < 12 and part["success"].all()
    np.testing.assert_array_equal(part["max_abs_e"], uninterrupted[0]["max_abs_e"][: len(part)])
    # other options, or no --resume: refused before any compute, nothing touched
    bad = subprocess.run(_sweep_cmd(out, "--resume", "--rtol", "1e-6"), capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    assert bad.returncode == 2 and "rtol = 1e-07, this command 1e-06" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    plain = subprocess.run(_sweep_cmd(out), capture_output=True, text=True, timeout=300)
    assert plain.returncode == 2 and "unfinished sweep; continue it with --resume" in plain.stderr
    assert len(np.load(out / "samples.partial.npy")) == len(part)
    # a kill in the middle of writing: a torn record after the complete ones, a torn checkpoint
    with open(out / "samples.partial.npy", "ab") as fh:
        fh.write(b"\x01" * 37)
    (out / f".{_sweep_folder.CHECKPOINT.lstrip('.')}.tmp999").write_bytes(b"\x78\x01torn")
    _resume(out)
    _assert_same(_results(out), uninterrupted)
    # the per-device program, kept traced by an earlier run (`_cache.cached_program`), loaded
    assert _results(out)[1]["meta"]["program_cache"] == {"loaded": 1, "exported": 0,
                                                         "uncached": 0}  # fmt: skip
    names = sorted(p.name for p in out.iterdir() if not p.name.startswith(".sweep-checkpoint"))
    assert "samples.partial.npy" not in names and _sweep_folder.RESUME not in names
    done = subprocess.run(_sweep_cmd(out, "--resume"), capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "complete; nothing to resume" in done.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two(out, port, i, log):
    cmd = [*_sweep_cmd(out), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
           "--process-id", str(i)]  # fmt: skip
    return subprocess.Popen(cmd, stderr=log, stdout=subprocess.DEVNULL)


def test_a_two_process_sweep_whose_peer_dies_ends_with_a_clear_error(tmp_path, uninterrupted):
    """Two `pendax sweep` processes; process 1 is killed once process 0 has logged samples: the
    survivor ends at once (the all-gather fails, exit 2, one `pendax: error` line naming what
    happened), not after jax.distributed's heartbeat timeout nor in an abort; both restarted
    with --resume end with the one-process results, bit for bit."""
    out = tmp_path / "two"
    logs = [tmp_path / f"p{i}.txt" for i in range(2)]
    port = _free_port()
    handles = [open(f, "w") for f in logs]
    procs = [_two(out, port, i, handles[i]) for i in range(2)]
    try:
        _wait_for(logs[0], "4/6 samples", procs[0])  # process 0's share is 6 of the 12
        procs[1].send_signal(signal.SIGKILL)
        t = time.monotonic()
        rc = procs[0].wait(120)
        waited = time.monotonic() - t
    finally:
        for p in procs:
            p.kill() if p.poll() is None else None
        for h in handles:
            h.close()
    err = logs[0].read_text()
    assert rc == 2, err[-3000:]
    assert waited < 30, waited  # the heartbeat timeout is 100 s
    (line,) = [x for x in err.splitlines() if x.startswith("pendax: error:")]
    assert "another process of the sweep stopped" in line and "--resume" in line
    assert len(np.load(out / "samples.partial.npy")) >= 4
    port = _free_port()
    logs = [tmp_path / f"q{i}.txt" for i in range(2)]
    handles = [open(f, "w") for f in logs]
    procs = [subprocess.Popen([*_sweep_cmd(out, "--resume"), "--coordinator", f"127.0.0.1:{port}",
                               "--num-processes", "2", "--process-id", str(i)],
                              stderr=handles[i], stdout=subprocess.DEVNULL) for i in range(2)]  # fmt: skip
    for p, f, h in zip(procs, logs, handles, strict=True):
        assert p.wait(900) == 0, f.read_text()[-3000:]
        h.close()
    _assert_same(_results(out), uninterrupted, also=("processes",))


def test_a_full_disk_ends_with_a_clear_error_and_keeps_the_complete_samples(
    tmp_path, uninterrupted
):
    """Writes past a file-size limit fail as on a full disk (EFBIG; Python ignores SIGXFSZ):
    the sweep ends with one line naming the file, the complete samples it kept (readable) and
    the command that resumes it; resumed without the limit, it ends with the uninterrupted
    results."""
    out = tmp_path / "full"
    limit = 16 * 1024  # the settings (1 kB) and records fit; the first checkpoint (35 kB) does not

    def cap():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = subprocess.run(_sweep_cmd(out, "--no-cache"), capture_output=True, text=True,
                       timeout=900, preexec_fn=cap)  # fmt: skip
    assert r.returncode == 2, r.stderr[-3000:]
    (line,) = [x for x in r.stderr.splitlines() if x.startswith("pendax: error:")]
    assert "File too large" in line and "samples.partial.npy" in line and "--resume" in line
    held = np.load(out / "samples.partial.npy")
    np.testing.assert_array_equal(held["steps"], uninterrupted[0]["steps"][: len(held)])
    _resume(out)
    _assert_same(_results(out), uninterrupted)


def test_a_folder_removed_under_a_running_sweep_ends_with_a_clear_error(tmp_path):
    out, log = tmp_path / "gone", tmp_path / "log.txt"
    with open(log, "w") as fh:
        proc = subprocess.Popen(_sweep_cmd(out), stderr=fh, stdout=subprocess.DEVNULL)
    _wait_for(log, "2/12 samples", proc)
    shutil.rmtree(out)
    assert proc.wait(600) == 2
    (line,) = [x for x in log.read_text().splitlines() if x.startswith("pendax: error:")]
    assert f"the results folder {out} is gone" in line
    assert not out.exists()


def test_the_checkpoint_is_small(small, tmp_path):
    """The checkpoint written after every chunk (5.3 MB of histograms and envelopes) is
    compressed to tens of kB (measured 35 kB): cheap to write each chunk. (The full-disk test
    counts on it exceeding 16 kB.)"""
    case, model = small
    st = _run(case, model, 3, sink=lambda c: None)
    _sweep_folder.save_checkpoint(tmp_path, st)
    size = os.path.getsize(tmp_path / _sweep_folder.CHECKPOINT)
    assert 16 * 1024 < size < 100 * 1024, size
