"""Before/after on one machine in one sitting: `python -m benchmarks.compare_revisions REV`.

Checks out `REV` (a commit of this repository) in a temporary git worktree and runs the same
probe in fresh processes on it and on the current working tree, alternating `--rounds` times
(so both see the same machine load), with the same Python and packages. The probe uses only
the public API that both revisions have: the nominal and uncertain case (i) (the whole
`simulate` / `simulate_uncertain` call, diagnostics included, median of 5 after a compiling
call), sweep throughput (n = 10, 25 s, chunk 64, 128 samples, 1 device), one reverse-mode
`value_and_grad` of the tuner's uncertain problem (case i, `track` over 2 s) and forward dynamics
per state (`jit(vmap)` over 256 states) at n = 10 and n = 100. Prints a Markdown table of the
medians over rounds and the ratio after/before (< 1: faster after).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

PROBE = r"""
import json, time
import jax, jax.numpy as jnp, numpy as np
import pendax as px

def med(f, k=5):
    f()
    ts = []
    for _ in range(k):
        t0 = time.perf_counter(); jax.block_until_ready(f()); ts.append(time.perf_counter() - t0)
    return float(np.median(ts))

case = px.paper_case("i")
out = {}
out["nominal case (i), simulate call (s)"] = med(
    lambda: px.simulate(case.p, case.controller, case.theta0).V)
out["uncertain case (i), simulate_uncertain call (s)"] = med(
    lambda: px.simulate_uncertain(case.p, case.p_actual, case.controller, case.smc,
                                  case.theta0).V)
model = px.paper_uncertainty(10)
px.sweep(case.p, case.controller, case.smc, case.theta0, model, 64, seed=1, chunk_size=64)
t0 = time.perf_counter()
px.sweep(case.p, case.controller, case.smc, case.theta0, model, 128, seed=2, chunk_size=64)
out["sweep throughput, chunk 64 (samples/s)"] = 128 / (time.perf_counter() - t0)
try:  # the tuner's uncertain problem (a revision without it reads nan)
    prob, gm = px.make_problem("i", 10, 2.0, uncertain=True), px.GainMap()
    z = {k: jnp.asarray(v) for k, v in gm.to_z(dict(a1=1.0, a2=1.0, a12=0.5, k=10.0, eps=1e-4,
                                                     beta=1e5)).items()}
    vg = px.value_and_grad(prob, {"track": 1.0}, gm)
    out["uncertain case (i), T = 2 s, value_and_grad of track (s)"] = med(lambda: vg(z)[1], 3)
except (AttributeError, TypeError):
    out["uncertain case (i), T = 2 s, value_and_grad of track (s)"] = float("nan")
for n in (10, 100):
    p = px.paper_case("i", n=n).p
    rng = np.random.default_rng(n)
    th, thd = (jnp.asarray(rng.uniform(-1, 1, (256, n))) for _ in range(2))
    fd = jax.jit(jax.vmap(px.forward_dynamics, in_axes=(None, 0, 0)))
    out[f"forward dynamics per state, n = {n}, batch 256 (us)"] = med(
        lambda: fd(p, th, thd), 20) / 256 * 1e6
print("PROBE" + json.dumps(out))
"""


def _probe(tree: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    r = subprocess.run([sys.executable, "-c", PROBE], cwd=tree, env=env, capture_output=True,
                       text=True, timeout=1800)  # fmt: skip
    if r.returncode != 0:
        raise RuntimeError(f"probe failed in {tree}:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.split("PROBE")[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.compare_revisions", description=__doc__)
    ap.add_argument("before", help="the revision to compare against (e.g. a commit hash)")
    ap.add_argument("--after", default=None, help="a revision instead of the working tree")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds (default 2)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"before": Path(tmp) / "before", "after": ROOT}
        revs = {"before": a.before}
        if a.after is not None:
            trees["after"], revs["after"] = Path(tmp) / "after", a.after
        for side, rev in revs.items():
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach",
                            str(trees[side]), rev], check=True, capture_output=True)  # fmt: skip
        try:
            runs = {"before": [], "after": []}
            for k in range(a.rounds):
                for side, tree in trees.items():
                    print(f"round {k + 1}: {side}", file=sys.stderr, flush=True)
                    runs[side].append(_probe(tree))
        finally:
            for side in revs:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(trees[side])], capture_output=True)  # fmt: skip
    after = a.after[:10] if a.after else "working tree"
    print(f"| figure | before ({a.before[:10]}) | after ({after}) | after/before |")
    print("|---|---|---|---|")
    for key in runs["before"][0]:
        b = float(np.median([r[key] for r in runs["before"]]))
        f = float(np.median([r[key] for r in runs["after"]]))
        print(f"| {key} | {b:.4g} | {f:.4g} | {f / b:.2f} |")
    cmd = f"python -m benchmarks.compare_revisions {a.before}"
    cmd += f" --after {a.after}" if a.after else ""
    print(
        f"\nmedians over {a.rounds} alternating rounds (throughput: higher is better, times: "
        f"lower); command: `{cmd} --rounds {a.rounds}`"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
