"""Cost of gradients through the stiff solves (issue: tuning): one value-and-gradient of a tuning
objective against one forward evaluation of the same objective (same jitted solve, same gains),
and the wall time of one Adam iteration, for the nominal and the uncertain system (case i)."""

from __future__ import annotations

import time

import jax

from ._harness import median, record

NAME = "tuning"


def _timed(fns, reps):
    """Median wall time of each function in `fns`, the calls interleaved (f1, f2, ..., f1, ...)
    so that a load change on this shared machine hits every one alike."""
    for fn in fns:
        jax.block_until_ready(fn())  # compile
    ts = [[] for _ in fns]
    for _ in range(reps):
        for fn, t in zip(fns, ts, strict=True):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            t.append(time.perf_counter() - t0)
    return [median(t) for t in ts]


def run(quick: bool) -> list[dict]:
    import pendax as px

    reps = 2 if quick else 9
    t1 = 0.5 if quick else 2.0
    recs = []
    for label, uncertain, weights in (
        ("nominal (effort + terminal)", False, {"effort": 1.0, "terminal": 1.0}),
        ("uncertain (track + Qu)", True, {"track": 1.0, "Qu": 1.0}),
    ):
        prob = px.make_problem("i", t1=t1, uncertain=uncertain)
        gm = px.GainMap()
        z = gm.to_z({"a1": 1.0, "a2": 1.0, "a12": 0.5, "k": 10.0, "eps": 1e-4, "beta": 1e5})
        f = px.make_objective(prob, weights, gm)
        vg = px.value_and_grad(prob, weights, gm)
        names = ("a1", "a12") if not uncertain else ("k",)
        # forward mode (diffrax.ForwardMode): one tangent per tuned gain
        probf = px.make_problem("i", t1=t1, uncertain=uncertain, mode="forward")
        vgf = px.value_and_grad(probf, weights, gm, names=names)
        t_f, t_vg, t_vgf = _timed(
            [lambda f=f, z=z: f(z)[0], lambda vg=vg, z=z: vg(z)[1], lambda vgf=vgf, z=z: vgf(z)[1]],
            reps,
        )
        recs.append(record(NAME, f"value-and-gradient / forward, {label}, T = {t1} s, reverse mode, all 6 gains", t_vg / t_f, "×",
                           goal="≤ 5×", goal_met=t_vg / t_f <= 5.0, quick=quick, headline=not uncertain,
                           details=f"forward {t_f * 1e3:.1f} ms, value-and-grad {t_vg * 1e3:.1f} ms (reverse mode, RecursiveCheckpointAdjoint, one checkpoint per step; medians of interleaved calls)"))  # fmt: skip
        recs.append(record(NAME, f"value-and-gradient / forward, {label}, forward mode, {len(names)} gain(s) {', '.join(names)}",
                           t_vgf / t_f, "×", goal="≤ 5×", goal_met=t_vgf / t_f <= 5.0, quick=quick,
                           headline=not uncertain,
                           details=f"forward {t_f * 1e3:.1f} ms, value-and-grad {t_vgf * 1e3:.1f} ms (jacfwd, diffrax.ForwardMode)"))  # fmt: skip
        t0 = time.perf_counter()
        res = px.tune(prob, weights, names=names, steps=3, progress=False)
        per_it = (time.perf_counter() - t0) / max(len(res.history), 1)
        recs.append(record(NAME, f"wall time per Adam iteration, {label}", per_it, "s", quick=quick,
                           details=f"{len(res.history)} iterations incl. first-call compilation"))  # fmt: skip
    return recs
