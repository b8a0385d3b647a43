"""Work-precision curves compared at equal error (`bench_solvers.py`): the non-dominated
(error, time) points of a solver, the time it needs for a given error by log-log interpolation
along them, and the best pendax time at each non-dominated baseline point."""

from __future__ import annotations

import math


def _frontier(points: list[dict]) -> list[tuple[float, float]]:
    """Non-dominated (error, time) points of successful runs, error ascending."""
    pts = sorted((max(p["error"], 1e-300), p["time_s"]) for p in points if p.get("success"))
    out = []
    for e, t in pts:
        if not out or t < out[-1][1]:
            out.append((e, t))
    return out


def _time_at(front: list[tuple[float, float]], err: float) -> float | None:
    """Time to reach error `err` along a frontier (log-log interpolation); above its largest
    error the time of that point; None below its smallest error."""
    if not front or err < front[0][0]:
        return None
    if err >= front[-1][0]:
        return front[-1][1]
    for (e0, t0), (e1, t1) in zip(front, front[1:], strict=False):
        if e0 <= err <= e1:
            w = math.log(err / e0) / math.log(e1 / e0) if e1 > e0 else 0.0
            return math.exp((1 - w) * math.log(t0) + w * math.log(t1))
    return None


def compare(px_curves: dict, base_curves: dict, min_error: float = 0.0) -> list[dict]:
    """At each non-dominated baseline point: the best pendax time at its error.

    `px_curves`, `base_curves`: {solver label: [points]}; points with an error below
    `min_error` (not resolved by the reference) are left out on both sides. Returns one dict
    per baseline point (baseline solver, rtol, error, time, best pendax solver and time,
    ratio = base/pendax)."""

    def resolved(pts):
        return [p for p in pts if p.get("success") and p["error"] >= min_error]

    fronts = {k: _frontier(resolved(v)) for k, v in px_curves.items()}
    base = [(p["error"], p["time_s"], k, p["rtol"]) for k, v in base_curves.items()
            for p in resolved(v)]  # fmt: skip
    out = []
    for e, t, k, r in base:
        if any(e2 <= e and t2 <= t and (e2, t2) != (e, t) for e2, t2, _, _ in base):
            continue
        best = min(((tt, s) for s, f in fronts.items() if (tt := _time_at(f, e)) is not None),
                   default=None)  # fmt: skip
        out.append(dict(baseline=k, rtol=r, error=e, time_s=t,
                        pendax=None if best is None else best[1],
                        pendax_time_s=None if best is None else best[0],
                        ratio=None if best is None else t / best[0]))  # fmt: skip
    return sorted(out, key=lambda c: -c["error"])
