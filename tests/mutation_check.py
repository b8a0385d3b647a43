"""Mutation check of the test suite (issue 24, "tests that can fail"): run by hand,

    .venv/bin/python tests/mutation_check.py [--only NAME ...] [--worktree] [--no-baseline]

Not collected by pytest (its name does not match `test_*.py`). For each mutation below, one
source edit of `pendax/` is applied in a temporary copy of the repository (never in this
checkout), a small set of existing tests is run there (`-x -q -p no:xdist`), and the script
reports whether at least one of them failed (the mutation is "killed"). A markdown table goes to
stdout; the exit status is 1 if a mutation survived or the baseline failed.

The copy is `git archive HEAD` (the committed tree, so other people's unfinished edits of the
working tree are not in it); `--worktree` copies the working tree's tracked and untracked,
not-ignored files instead. Its `pendax` is the one imported (PYTHONPATH; checked before any
run), not the editable install of this checkout. Each mutated file is restored in the copy after
its run, and the copy is deleted at the end, also on an error or Ctrl-C. Every mutation is a
(file, exact old text, new text) triple, and the old text must occur exactly once in the file,
so a mutation that no longer applies is an error, never a silent no-op.

First a baseline: the union of the selected tests on the unmutated copy must pass, or "killed"
would mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 900  # per pytest run; a run over it counts as killed (a hang), and says so


@dataclasses.dataclass(frozen=True)
class Mutation:
    name: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...]
    why: str = ""


MUTATIONS = (
    Mutation(
        "damping sign flipped",
        "pendax/_damping.py",
        "    return p.c_hat * w + p.d_hat * w**3\n",
        "    return -(p.c_hat * w + p.d_hat * w**3)\n",
        (
            "tests/test_dynamics.py::test_damping_matches_eqs_26_27",
            "tests/test_dynamics.py::test_power_balance_pointwise",
        ),
        "hinge torques (Eq. 24) and with them C θ̇ + D of both routes",
    ),
    Mutation(
        "Coriolis term dropped (dense route)",
        "pendax/_dynamics.py",
        "    return -(s @ thetadot**2 + damping_forces(p, thetadot) + gravity_forces(p, theta))\n",
        "    return -(damping_forces(p, thetadot) + gravity_forces(p, theta))\n",
        (
            "tests/test_dynamics.py::test_generalized_forces_and_forward_dynamics",
            "tests/test_dynamics.py::test_power_balance_pointwise",
        ),
    ),
    Mutation(
        "Coriolis term dropped (O(n) route)",
        "pendax/_chain.py",
        "    return -(sw + damping_forces(p, thetadot) + p.g * ry)\n",
        "    return -(damping_forces(p, thetadot) + p.g * ry)\n",
        ("tests/test_chain.py::test_values_match_dense_route",),
    ),
    Mutation(
        "Q^u dropped (coupled loop)",
        "pendax/_closed_loop.py",
        "forward_dynamics(self.p_actual, theta_a, thetadot_a, d.Q_c + q_u)",
        "forward_dynamics(self.p_actual, theta_a, thetadot_a, d.Q_c)",
        ("tests/test_sweeps.py::test_sweep_agrees_with_coupled_simulation",),
    ),
    Mutation(
        "Q^u dropped (tracking-error loop)",
        "pendax/_closed_loop.py",
        "forward_dynamics(self.p_actual, theta + e, thetadot + edot, d.Q_c + q_u)",
        "forward_dynamics(self.p_actual, theta + e, thetadot + edot, d.Q_c)",
        ("tests/test_sweeps.py::test_sweep_agrees_with_coupled_simulation",),
    ),
    Mutation(
        "a12 -> a1 in V",
        "pendax/_lyapunov.py",
        "0.5 * self.a2 * thetadot @ thetadot + self.a12 * thetadot @ e\n",
        "0.5 * self.a2 * thetadot @ thetadot + self.a1 * thetadot @ e\n",
        ("tests/test_control.py::test_quadratic_lyapunov_hand_derivation",),
    ),
    Mutation(
        "chain: suffix sum includes j = i (off by one)",
        "pendax/_chain.py",
        "    return jnp.concatenate([incl[1:], jnp.zeros_like(incl[:1])], axis=0)\n",
        "    return incl\n",
        ("tests/test_chain.py::test_values_match_dense_route",),
        "sum_{j>i} -> sum_{j>=i} in M v and S θ̇²",
    ),
    Mutation(
        "chain: back-substitution uses the next body's factor (off by one)",
        "pendax/_chain.py",
        "    _, x = jax.lax.scan(forward, init, (c, s, l, gx, gy, y))\n",
        "    _, x = jax.lax.scan(\n"
        "        forward, init, (c, s, l, jnp.roll(gx, -1, axis=0), jnp.roll(gy, -1, axis=0), y)\n"
        "    )\n",
        ("tests/test_chain.py::test_values_match_dense_route",),
        "U_ik from body k+1 in the forward scan of M⁻¹v",
    ),
    Mutation(
        "W-method: reuse check skipped (refresh every step)",
        "pendax/_solver/wmethod.py",
        "        refresh = state.age >= self.max_jacobian_age\n",
        "        refresh = state.age >= 0\n",
        ("tests/test_rosenbrock.py::test_w_method_counters_against_a_host_count",),
    ),
    Mutation(
        "W-method: age limit off by one",
        "pendax/_solver/wmethod.py",
        "        refresh = state.age >= self.max_jacobian_age\n",
        "        refresh = state.age > self.max_jacobian_age\n",
        ("tests/test_rosenbrock.py::test_w_method_counters_against_a_host_count",),
    ),
    Mutation(
        "rosenbrock_stats: one stage per step too few",
        "pendax/_solver/rosenbrock.py",
        "            rhs_evaluations=self.tableau.num_stages * steps,\n",
        "            rhs_evaluations=(self.tableau.num_stages - 1) * steps,\n",
        ("tests/test_rosenbrock.py::test_counting_vector_field_counts_by_hand",),
    ),
    Mutation(
        "W-method stats: one stage per step too many",
        "pendax/_solver/wmethod.py",
        "        rhs = self.tableau.num_stages * steps + 1\n",
        "        rhs = (self.tableau.num_stages + 1) * steps + 1\n",
        ("tests/test_rosenbrock.py::test_w_method_counters_against_a_host_count",),
    ),
)


class _Interrupted(Exception):
    pass


def _on_sigterm(signum, frame):
    raise _Interrupted(f"signal {signum}")


def _export(dest: Path, worktree: bool) -> None:
    """The repository's files into `dest`: HEAD's tree, or the working tree's files."""
    if not worktree:
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", "--format=tar", "HEAD"],
            check=True, capture_output=True,
        )  # fmt: skip
        subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
        return
    files = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        check=True, capture_output=True,
    ).stdout.decode().split("\0")  # fmt: skip
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def _env(copy: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(copy) + os.pathsep + str(copy / "tests")
    env["PYTHONDONTWRITEBYTECODE"] = "1"  # a mutated file may keep its size and mtime second
    for k in ("PENDAX_SUITE_CACHE", "PENDAX_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR"):
        env.pop(k, None)  # the suite makes a fresh compilation cache per session
    env.setdefault("MPLBACKEND", "Agg")
    env["COLUMNS"] = "240"  # the short test summary keeps more of the failure message
    return env


def _check_import(copy: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-c", "import pendax, sys; sys.stdout.write(pendax.__file__)"],
        cwd=copy, env=_env(copy), capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    if not Path(out).resolve().is_relative_to(copy.resolve()):
        raise RuntimeError(f"the copy imports pendax from {out}, not from {copy}")


_FAILED = re.compile(r"^(FAILED|ERROR) (\S+)(?: - (.*))?$", re.M)


def _pytest(copy: Path, tests: tuple[str, ...]) -> tuple[int, str, float, str]:
    """(return code, first failing test and why (FAILED/ERROR, message) or '', seconds,
    output tail)."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:xdist", "-p", "no:cacheprovider",
           "-o", "addopts=-rfE", *tests]  # fmt: skip
    t0 = time.perf_counter()
    try:
        r = subprocess.run(cmd, cwd=copy, env=_env(copy), capture_output=True, text=True,
                           timeout=TIMEOUT_S)  # fmt: skip
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        return -1, f"(timed out after {TIMEOUT_S} s)", time.perf_counter() - t0, out[-3000:]
    out = r.stdout + r.stderr
    m = _FAILED.search(out)
    first = ""
    if m:
        why = (m.group(3) or "").replace("|", "/")
        first = f"{m.group(2).removeprefix('tests/')} ({m.group(1)}: {why[:70]})"
    return r.returncode, first, time.perf_counter() - t0, out[-3000:]


def _apply(path: Path, m: Mutation) -> str:
    """Apply `m` to `path`; returns the original text (to restore)."""
    text = path.read_text()
    count = text.count(m.old)
    if count != 1:
        raise RuntimeError(f"{m.name}: the old text occurs {count} times in {m.file}, not once")
    path.write_text(text.replace(m.old, m.new))
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", help="run the mutations whose name contains one of these")
    ap.add_argument("--worktree", action="store_true", help="copy the working tree, not HEAD")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated run")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copy (prints it)")
    args = ap.parse_args(argv)
    muts = [m for m in MUTATIONS if not args.only or any(s in m.name for s in args.only)]
    if not muts:
        ap.error("no mutation matches --only")
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # also where started ignoring it
    tmp = Path(tempfile.mkdtemp(prefix="pendax-mutation-"))
    rows, survived, restore = [], 0, None
    try:
        copy = tmp / "repo"
        copy.mkdir()
        _export(copy, args.worktree)
        _check_import(copy)
        for m in muts:  # every mutation applies to the unmutated tree (checked before any run)
            path = copy / m.file
            restore = (path, _apply(path, m))
            path.write_text(restore[1])
            restore = None
        if not args.no_baseline:
            union = tuple(dict.fromkeys(t for m in muts for t in m.tests))
            rc, first, secs, tail = _pytest(copy, union)
            print(f"baseline: {len(union)} tests, rc {rc}, {secs:.0f} s", file=sys.stderr)
            if rc != 0:
                print(tail, file=sys.stderr)
                print(f"baseline failed ({first}): fix that first", file=sys.stderr)
                return 1
        for m in muts:
            path = copy / m.file
            restore = (path, _apply(path, m))
            try:
                rc, first, secs, tail = _pytest(copy, m.tests)
            finally:
                restore[0].write_text(restore[1])
                restore = None
            if rc in (4, 5):  # usage error / nothing collected: the test ids are wrong
                raise RuntimeError(f"{m.name}: pytest could not run {m.tests}:\n{tail}")
            killed = rc != 0
            survived += not killed
            tests = ", ".join(t.removeprefix("tests/") for t in m.tests)
            first = first if killed else "—"
            rows.append(
                (m.name, m.file, tests, "yes" if killed else "**no**", first, f"{secs:.0f} s")
            )
            print(f"{m.name}: {'killed' if killed else 'SURVIVED'} ({secs:.0f} s)", file=sys.stderr)
    except (KeyboardInterrupt, _Interrupted):
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        if restore is not None:
            restore[0].write_text(restore[1])
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    print("| mutation | file | tests run | killed | first failing test | time |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
