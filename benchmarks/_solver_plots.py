"""The figures of the work-precision benchmark (`bench_solvers.py`): per problem, time and
RHS + Jacobian evaluations against the error, one curve per solver."""

from __future__ import annotations

import re
from pathlib import Path

from ._solver_runs import Case

_STYLE = {"pendax": "-", "diffrax": "--", "numpy": ":"}


def plot_case(case: Case, curves: dict, groups: dict, path: Path) -> Path:
    """Two log-log panels: time and RHS + Jacobian evaluations against the error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    markers = "osD^vP*Xh<>"
    for i, (label, pts) in enumerate(curves.items()):
        ok = [p for p in pts if p.get("success")]
        if not ok:
            continue
        style = dict(ls=_STYLE[groups[label]], marker=markers[i % len(markers)], ms=4, label=label)
        e = [max(p["error"], 1e-16) for p in ok]
        if any(p.get("evals_estimated") for p in ok):
            style["label"] += " (evals partly estimated)"
        axes[0].loglog(e, [p["time_s"] for p in ok], **style)
        ev = [(max(p["error"], 1e-16), p["evals"]) for p in ok if p.get("evals")]
        if ev:
            axes[1].loglog(*zip(*ev, strict=True), **style)
    for ax, ylab in zip(axes, ("wall time [s]", "RHS + Jacobian evaluations"), strict=True):
        ax.set_xlabel(f"error vs reference ({case.error_label})")
        ax.set_ylabel(ylab)
        ax.invert_xaxis()
        ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=7, frameon=False)
    rtols = [p["rtol"] for v in curves.values() for p in v]
    fig.suptitle(f"{case.title}: rtol {max(rtols):.0e} … {min(rtols):.0e}")
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").lower()
