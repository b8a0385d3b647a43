"""Shared helpers of the benchmark harness: timing, records, JSON, machine info, README tables.

Every figure is a *ratio* against a baseline measured in the same process run (the machine
is shared and noisy; absolute times are reported but only ratios are compared with goals).
"""

from __future__ import annotations

import datetime as _dt
import importlib
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
README = HERE / "README.md"
BEGIN, END = "<!-- BEGIN RESULTS -->", "<!-- END RESULTS -->"

#: the keys every record carries (the smoke test checks them)
REQUIRED_KEYS = (
    "benchmark",
    "figure",
    "value",
    "unit",
    "baseline",
    "baseline_value",
    "ratio",
    "goal",
    "goal_met",
    "command",
    "machine",
    "versions",
    "quick",
    "date",
)

_COMMAND = "python -m benchmarks " + " ".join(sys.argv[1:])


def set_command(cmd: str) -> None:
    global _COMMAND
    _COMMAND = cmd


# ---------------------------------------------------------------- machine / versions
def machine_info() -> dict:
    cpu = platform.processor() or "?"
    try:
        txt = Path("/proc/cpuinfo").read_text()
        m = re.search(r"^model name\s*:\s*(.+)$", txt, re.M)
        if m:
            cpu = m.group(1).strip()
    except OSError:
        pass
    mem_gib = None
    try:
        m = re.search(r"^MemTotal:\s*(\d+) kB", Path("/proc/meminfo").read_text(), re.M)
        if m:
            mem_gib = round(int(m.group(1)) / 2**20, 1)
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return dict(
        cpu=cpu,
        cores=os.cpu_count(),
        usable_cores=usable,
        memory_gib=mem_gib,
        platform=platform.platform(),
        hostname_hash=hash(platform.node()) % 10**6,
    )


def versions() -> dict:
    out = {"python": platform.python_version()}
    for mod in ("jax", "jaxlib", "diffrax", "equinox", "numpy", "scipy", "mujoco", "pendax"):
        try:
            out[mod] = getattr(importlib.import_module(mod), "__version__", "?")
        except Exception:  # noqa: BLE001 - absent is a fact to record
            out[mod] = None
    try:  # the commit measured (benchmarks run from a checkout)
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True,
                             text=True, timeout=10).stdout.strip()  # fmt: skip
        out["pendax"] = f"{out['pendax']} ({rev})" if rev else out["pendax"]
    except Exception:  # noqa: BLE001
        pass
    try:  # SUNDIALS CVODE binding of the CVODE baselines
        importlib.import_module("sksundae")
        from importlib.metadata import version

        out["scikit-sundae"] = version("scikit-sundae")
    except Exception:  # noqa: BLE001
        out["scikit-sundae"] = None
    return out


_MACHINE: dict | None = None
_VERSIONS: dict | None = None


def _env() -> tuple[dict, dict]:
    global _MACHINE, _VERSIONS
    if _MACHINE is None:
        _MACHINE, _VERSIONS = machine_info(), versions()
    return _MACHINE, _VERSIONS


# ---------------------------------------------------------------- timing
def median(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return statistics.median(xs) if xs else float("nan")


def time_calls(fn: Callable[[], Any], repeats: int, block: Callable[[Any], Any] | None = None):
    """Wall times (s) of `repeats` calls of fn(); `block` (e.g. jax.block_until_ready) is
    applied to the result inside the timed region."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = fn()
        if block is not None:
            block(r)
        ts.append(time.perf_counter() - t0)
    return ts


def interleaved_medians(fns: list[Callable[[], Any]], repeats: int) -> list[float]:
    """Median wall time (s) of each function in `fns` after one untimed call each (compile),
    the calls interleaved (f1, f2, ..., f1, ...) so that a load change on this shared machine
    hits every one alike; each result is `jax.block_until_ready`-ed inside the timed region."""
    import jax

    for fn in fns:
        jax.block_until_ready(fn())
    ts = [[] for _ in fns]
    for _ in range(repeats):
        for fn, t in zip(fns, ts, strict=True):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            t.append(time.perf_counter() - t0)
    return [median(t) for t in ts]


def simulation_runs(call: Callable[[], Any], repeats: int):
    """A pendax simulation timed the pendax way: the first call (compile + run) apart, then up
    to `repeats` runs (stopping at a failed one). Returns (first_call_s, last result,
    [result.wall_time_s, ...])."""
    t0 = time.perf_counter()
    r = call()
    first = time.perf_counter() - t0
    walls = []
    for _ in range(max(1, repeats)):
        r = call()
        walls.append(r.wall_time_s)
        if not r.success:
            break
    return first, r, walls


def per_call(fn: Callable[[], Any], block: Callable[[Any], Any], min_time=0.2, batches=5):
    """Median over `batches` of the mean time per call of a loop lasting ≥ min_time/batches.
    The result of every call is blocked on (so this includes dispatch)."""
    block(fn())
    t0 = time.perf_counter()
    block(fn())
    one = max(time.perf_counter() - t0, 1e-7)
    inner = max(1, int(min_time / batches / one))
    res = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(inner):
            block(fn())
        res.append((time.perf_counter() - t0) / inner)
    return median(res), inner * batches


# ---------------------------------------------------------------- records
def _clean(x):
    """JSON-safe: numpy scalars/arrays and JAX arrays (e.g. a result's `stats`) -> Python,
    NaN/inf -> None."""
    try:
        import numpy as np

        if hasattr(x, "__jax_array__") or type(x).__module__.startswith("jax"):
            x = np.asarray(x)
        if isinstance(x, np.generic):
            x = x.item()
        elif isinstance(x, np.ndarray):
            x = x.tolist()
    except ImportError:
        pass
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def record(
    benchmark: str,
    figure: str,
    value,
    unit: str,
    *,
    baseline: str | None = None,
    baseline_value=None,
    ratio=None,
    goal: str | None = None,
    goal_met: bool | None = None,
    quick: bool = False,
    headline: bool = False,
    **extra,
) -> dict:
    """One figure.  `ratio` is always oriented so that > 1 means pendax is better."""
    machine, vers = _env()
    r = dict(
        benchmark=benchmark,
        figure=figure,
        value=value,
        unit=unit,
        baseline=baseline,
        baseline_value=baseline_value,
        ratio=ratio,
        goal=goal,
        goal_met=goal_met,
        headline=headline,
        command=_COMMAND,
        machine=machine,
        versions=vers,
        quick=quick,
        date=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    )
    r.update(extra)
    return _clean(r)


def write_results(name: str, records: list[dict], quick: bool, out: Path | None = None) -> Path:
    """Write `records` to `<out>/<name>.json` (default: results/, or results/quick/ for --quick)."""
    out = Path(out) if out is not None else (RESULTS / "quick") if quick else RESULTS
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    path.write_text(json.dumps(_clean(records), indent=1, allow_nan=False) + "\n")
    return path


def load_results(quick: bool = False) -> dict[str, list[dict]]:
    d = (RESULTS / "quick") if quick else RESULTS
    out = {}
    for f in sorted(d.glob("*.json")):
        try:
            out[f.stem] = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            continue
    return out


# ---------------------------------------------------------------- formatting
def fmt(x, unit: str = "") -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, str):
        return x
    if isinstance(x, int):
        return f"{x:,}"
    if isinstance(x, float):
        if x == 0:
            return "0"
        a = abs(x)
        if a >= 1e5 or a < 1e-3:
            return f"{x:.3g}"
        if a >= 100:
            return f"{x:,.0f}"
        if a >= 10:
            return f"{x:.1f}"
        return f"{x:.3g}"
    return str(x)


def fmt_ratio(r) -> str:
    return "—" if r is None else f"{fmt(float(r))}×"


def _row(r: dict, goal: str, last: str) -> str:
    """One markdown table row: figure, value, baseline, ratio, `goal`, `last`."""
    base = "—" if r["baseline"] is None else f"{r['baseline']}: {fmt(r['baseline_value'])}"
    cells = (r["figure"], f"{fmt(r['value'])} {r['unit']}", base, fmt_ratio(r["ratio"]), goal, last)
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


def _met(m) -> str:
    return "—" if m is None else ("**met**" if m else "**missed**")


def _cell(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


ORDER = (
    "platform", "nominal", "uncertain", "sweep", "kernel", "scaling", "solvers", "tuning", "singular",
    "compile",
)  # fmt: skip
TITLES = {
    "platform": "Platform: is this jaxlib one of the slow releases? (elementwise kernels vs cho_solve)",
    "nominal": "Nominal closed loop, case (i), rtol 1e-7 / atol 1e-9",
    "uncertain": "Uncertain coupled system, case (i), rtol 1e-7 / atol 1e-10",
    "kernel": "Kernel: forward dynamics, closed-loop RHS, Jacobian (n = 10)",
    "sweep": "Monte-Carlo sweep throughput, case (i), density 7850 ± 150",
    "singular": "The A = 0 guard: V(t) fidelity and constraint residual against guard, delta, tolerances",
    "tuning": "Gradients through the stiff solves (tuning)",
    "scaling": "Scaling in the number of bodies n",
    "solvers": "Solver work-precision at equal error (rtol 1e-3 … 1e-10)",
    "compile": "Compilation: first and second runs, new settings without recompiling",
}


def tables_markdown(results: dict[str, list[dict]]) -> str:
    lines = []
    all_recs = [r for k in ORDER for r in results.get(k, [])]
    all_recs += [r for k, v in results.items() if k not in ORDER for r in v]
    if not all_recs:
        return "_No results yet: run `python -m benchmarks`._"
    m = all_recs[0]["machine"]
    v = all_recs[0]["versions"]
    dates = sorted({r["date"][:10] for r in all_recs})
    lines.append(
        f"Measured {', '.join(dates)} on {m['cpu']} ({m['cores']} cores, {m['memory_gib']} GiB), "
        "a **shared, noisy machine** (other developers' jobs ran at the same time): compare the "
        "ratios, which are taken within one process run, not the absolute times. Versions: "
        + ", ".join(f"{k} {val}" for k, val in v.items() if val)
        + "."
    )
    lines.append("")
    lines.append("### Summary")
    lines.append("")
    lines.append("| headline figure | pendax | baseline | ratio (>1: pendax better) | goal | |")
    lines.append("|---|---|---|---|---|---|")
    for r in all_recs:
        if r.get("headline"):
            lines.append(_row(r, r["goal"] or "—", _met(r["goal_met"])))
    for key in list(ORDER) + [k for k in results if k not in ORDER]:
        recs = results.get(key)
        if not recs:
            continue
        lines += ["", f"### {TITLES.get(key, key)}", ""]
        lines.append("| figure | value | baseline | ratio | goal | details |")
        lines.append("|---|---|---|---|---|---|")
        for r in recs:
            goal = "—" if not r["goal"] else f"{r['goal']} ({_met(r['goal_met'])})"
            lines.append(_row(r, goal, r.get("details", "")))
    cmds = sorted({r["command"] for r in all_recs})
    lines += ["", "Commands: " + "; ".join(f"`{c}`" for c in cmds) + "."]
    return "\n".join(lines)


def _replace_between(path: Path, begin: str, end: str, text: str) -> bool:
    if not path.exists():
        return False
    txt = path.read_text()
    if begin not in txt or end not in txt:
        return False
    head, rest = txt.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(head + begin + "\n" + text + "\n" + end + tail)
    return True


ROOT_README = HERE.parent / "README.md"
THROUGHPUT = "<!-- BEGIN THROUGHPUT -->", "<!-- END THROUGHPUT -->"
THROUGHPUT_FIGURE = "pendax sweep, chunk 64 (1 device)"


def throughput_line(results: dict[str, list[dict]]) -> str:
    """The README's sweep throughput, from benchmark `sweep` (`THROUGHPUT_FIGURE`)."""
    rec = next((r for r in results.get("sweep", []) if r["figure"] == THROUGHPUT_FIGURE), None)
    if rec is None:
        return "Throughput: run `python -m benchmarks --only sweep`."
    m, v = rec["machine"], rec["versions"]
    return (
        f"Sweep throughput: {rec['value']:.0f} samples/s, {rec['samples']} samples of case (i) "
        f"over 25 s in {rec['wall_s']:.1f} s in chunks of 64, the nominal solve included, on one "
        f"device of {m['cores']} cores (benchmark `sweep`, {rec['date'][:10]}, {v['pendax']}, "
        f"jaxlib {v['jaxlib']}; [benchmarks](benchmarks/README.md))."
    )


def regenerate_readme(results: dict[str, list[dict]] | None = None, path: Path = README) -> bool:
    """Replace the text between the markers with tables of the full-mode results (and, for
    the default `path`, the top-level README's throughput line with `throughput_line`)."""
    results = load_results(quick=False) if results is None else results
    if path == README:
        _replace_between(ROOT_README, *THROUGHPUT, throughput_line(results))
    return _replace_between(path, BEGIN, END, tables_markdown(results))
