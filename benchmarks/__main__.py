"""`python -m benchmarks [--quick] [--only NAME[,NAME]] [--results DIR]`: run the benchmarks,
write benchmarks/results/<name>.json (quick: benchmarks/results/quick/; or DIR) and, for full
runs into the default folder, regenerate the tables in benchmarks/README.md."""

from __future__ import annotations

import argparse
import importlib
import sys
import time
import traceback

from . import _harness as H

MODULES = {
    "nominal": "bench_nominal",
    "uncertain": "bench_uncertain",
    "kernel": "bench_kernel",
    "sweep": "bench_sweep",
    "singular": "bench_singular",
    "tuning": "bench_tuning",
    "scaling": "bench_scaling",
    "platform": "bench_platform",
    "solvers": "bench_solvers",
    "compile": "bench_compile",
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="short horizons (t1 = 2 s), 1–2 repeats; results go to results/quick/ "
        "and the README tables are not touched",
    )
    ap.add_argument("--only", default=None, help=f"comma-separated subset of {', '.join(MODULES)}")
    ap.add_argument("--no-readme", action="store_true", help="do not regenerate README tables")
    ap.add_argument("--results", default=None, help="write the JSON files here instead")
    a = ap.parse_args(argv)
    H.set_command(
        "python -m benchmarks"
        + (" --quick" if a.quick else "")
        + (f" --only {a.only}" if a.only else "")
    )
    names = list(MODULES) if a.only is None else [s.strip() for s in a.only.split(",") if s]
    bad = [n for n in names if n not in MODULES]
    if bad:
        ap.error(f"unknown benchmark(s) {bad}; choose from {list(MODULES)}")
    failed = []
    t_all = time.perf_counter()
    for name in names:
        t0 = time.perf_counter()
        print(f"== {name} ({'quick' if a.quick else 'full'})", flush=True)
        try:
            mod = importlib.import_module(f".{MODULES[name]}", __package__)
            recs = mod.run(a.quick)
        except Exception as exc:  # noqa: BLE001 - record the failure, run the others
            traceback.print_exc()
            failed.append(name)
            recs = [
                H.record(
                    name,
                    f"{name} benchmark crashed",
                    None,
                    "",
                    quick=a.quick,
                    success=False,
                    details=f"{type(exc).__name__}: {exc}",
                )
            ]
        path = H.write_results(name, recs, a.quick, a.results)
        for r in recs:
            ratio = "" if r["ratio"] is None else f"  ratio {H.fmt_ratio(r['ratio'])}"
            goal = (
                ""
                if not r["goal"]
                else f"  goal {r['goal']}: "
                + ("—" if r["goal_met"] is None else ("met" if r["goal_met"] else "MISSED"))
            )
            print(f"  {r['figure']}: {H.fmt(r['value'])} {r['unit']}{ratio}{goal}", flush=True)
        print(f"   -> {path} ({time.perf_counter() - t0:.1f} s)", flush=True)
    if not a.quick and not a.no_readme and a.results is None:
        if H.regenerate_readme():
            print(f"README tables regenerated: {H.README}")
    print(f"total {time.perf_counter() - t_all:.1f} s" + (f"; FAILED: {failed}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
