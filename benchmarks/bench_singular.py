"""What the A = 0 guard costs: V(t) fidelity, steps and torque peaks of the three paper cases
for several `delta` and both guards (Tikhonov and exact, `pendax/_control.py`), at the paper's
tolerances and at tight ones, with the constraint residual max |Aθ̈ − b|/(αV). No baseline: these are accuracy figures, not speed-ups."""

from __future__ import annotations

import numpy as np

from ._harness import record

NAME = "singular"


def run(quick: bool) -> list[dict]:
    import pendax as px

    cases = ["i"] if quick else ["i", "ii", "iii"]
    t1 = 2.0 if quick else 25.0
    tk, ex = "tikhonov", "exact"
    configs = [(1e-12, 1e-7, 1e-9, tk), (1e-15, 1e-7, 1e-9, tk), (1e-15, 1e-7, 1e-9, ex)] if quick else [
        (1e-12, 1e-7, 1e-9, tk), (1e-14, 1e-7, 1e-9, tk), (1e-15, 1e-7, 1e-9, tk), (1e-16, 1e-7, 1e-9, tk),
        (1e-18, 1e-7, 1e-9, tk), (1e-16, 1e-8, 1e-12, tk), (1e-18, 1e-8, 1e-12, tk),
        (1e-15, 1e-7, 1e-9, ex), (1e-16, 1e-8, 1e-12, ex), (1e-18, 1e-8, 1e-12, ex),
    ]  # fmt: skip
    recs = []
    for name in cases:
        for delta, rtol, atol, guard in configs:
            c = px.paper_case(name, delta=delta, guard=guard)
            r = px.simulate(c.p, c.controller, c.theta0, t1=t1, rtol=rtol, atol=atol,
                            max_steps=30_000 if guard == tk else 150_000, throw=False,
                            save_steps=True)  # fmt: skip
            t = np.asarray(r.t)
            V = np.asarray(r.V)
            ok = bool(r.success)
            dev = float(np.max(np.abs(V / (V[0] * np.exp(-t)) - 1))) if ok else None
            dev20 = float(np.max(np.abs(V / (V[0] * np.exp(-t)) - 1)[t <= 20.0])) if ok else None
            dist = (
                np.asarray(r.norm_A_steps) ** 2 / (2 * np.asarray(r.V_steps))
                if ok
                else np.array([np.nan])
            )
            res = float(np.max(np.abs(np.asarray(r.residual)) / V)) if ok else float("nan")
            recs.append(record(
                NAME, f"case ({name}), {guard}, delta {delta:g}, rtol {rtol:g}/atol {atol:g}: max |V/(V0 e^-t) - 1|",
                dev, "", quick=quick,
                details=(f"success {ok}; steps {r.stats['steps']} ({r.stats['steps_rejected']} rejected); "
                         f"t ≤ 20 s: {dev20 if dev20 is None else f'{dev20:.1e}'}; "
                         f"min |A|²/(2a₂V) {np.nanmin(dist):.1e}; max |Aθ̈ − b|/(αV) {res:.1e}; "
                         f"peak |Q^C| {float(np.abs(np.asarray(r.Q_c)).max()) if ok else float('nan'):.1f} N m"),
                success=ok, steps=r.stats["steps"], dev_t20=dev20, delta=delta, rtol=rtol, atol=atol,
                guard=guard, max_rel_residual=res,
            ))  # fmt: skip
    return recs
