"""The closed loop through A = 0, before and after the sliding guard: steps and V(t) fidelity of
the three paper cases (n = 10, 25 s) at rtol 1e-3 ... 1e-10 (atol = rtol/100) with the default
`guard="slide"` and with the earlier default, `guard="tikhonov"` (delta 1e-15), plus the exact
guard and the Tikhonov delta table at the paper's tolerances; and the coupled nominal + actual
system of Sect. 4.2 (case i, `simulate_uncertain`, the paper's add-on) over the same walk with
atol = rtol/1000 (the paper's ratio). No baseline: these are accuracy and work figures, not
speed-ups."""

from __future__ import annotations

import numpy as np

from ._harness import record

NAME = "singular"
RTOLS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10)


def _run(px, name, guard, delta, rtol, atol, t1, max_steps):
    import jax.numpy as jnp

    c = px.paper_case(name, guard=guard, **({} if delta is None else {"delta": delta}))
    # tolerances as arrays: one compilation per guard serves the whole tolerance walk
    r = px.simulate(c.p, c.controller, c.theta0, t1=t1, rtol=jnp.asarray(rtol),
                    atol=jnp.asarray(atol), max_steps=max_steps, throw=False, save_steps=True)  # fmt: skip
    solved = bool(r.solved)
    V = np.asarray(r.V)
    dist = np.asarray(r.norm_A_steps) ** 2 / (2 * np.asarray(r.V_steps)) if solved else [np.nan]
    res = float(np.max(np.abs(np.asarray(r.residual)) / V)) if solved else float("nan")
    peak = float(np.abs(np.asarray(r.Q_c)).max()) if solved else float("nan")
    return dict(
        solved=solved, success=bool(r.success), V_error=float(r.V_error) if solved else None,
        steps=int(r.stats["steps"]), rejected=int(r.stats["steps_rejected"]),
        min_dist=float(np.nanmin(dist)), residual=res, peak=peak,
    )  # fmt: skip


def _run_coupled(px, guard, rtol, atol, t1, max_steps):
    import jax.numpy as jnp

    c = px.paper_case("i", guard=guard)
    r = px.simulate_uncertain(c.p, c.p_actual, c.controller, c.smc, c.theta0, t1=t1,
                              rtol=jnp.asarray(rtol), atol=jnp.asarray(atol),
                              max_steps=max_steps, throw=False)  # fmt: skip
    solved = bool(r.solved)
    e, edot = np.abs(np.asarray(r.e)).max(), np.abs(np.asarray(r.edot)).max()
    return dict(
        solved=solved, success=bool(r.success), V_error=float(r.V_error) if solved else None,
        steps=int(r.stats["steps"]), rejected=int(r.stats["steps_rejected"]),
        max_abs_e=float(e), max_abs_edot=float(edot),
        within_eq45=bool(solved and e <= float(c.smc.bound_e) and edot <= float(c.smc.bound_edot)),
    )  # fmt: skip


def run(quick: bool) -> list[dict]:
    import pendax as px

    cases = ["i"] if quick else ["i", "ii", "iii"]
    t1 = 2.0 if quick else 25.0
    rtols = (1e-3, 1e-7) if quick else RTOLS
    recs = []
    for name in cases:
        for guard in ("slide", "tikhonov"):
            for rtol in rtols:
                m = _run(px, name, guard, None, rtol, rtol / 100, t1, 20_000)
                recs.append(record(
                    NAME, f"case ({name}), {guard}, rtol {rtol:g}/atol {rtol / 100:g}: steps",
                    m["steps"], "steps", quick=quick,
                    details=(f"solved {m['solved']}; success {m['success']}; "
                             f"max |V/(V0 e^-t) - 1| {m['V_error']}; {m['rejected']} rejected; "
                             f"max |Aθ̈ − b|/(αV) {m['residual']:.1e}; peak |Q^C| {m['peak']:.1f} N m"),
                    case=name, guard=guard, rtol=rtol, atol=rtol / 100, delta=1e-15, **m,
                ))  # fmt: skip
    for guard in ("slide", "tikhonov"):
        for rtol in rtols:
            m = _run_coupled(px, guard, rtol, rtol / 1000, t1, 50_000)
            recs.append(record(
                NAME, f"coupled case (i), {guard}, rtol {rtol:g}/atol {rtol / 1000:g}: steps",
                m["steps"], "steps", quick=quick,
                details=(f"solved {m['solved']}; success {m['success']}; "
                         f"max |V/(V0 e^-t) - 1| {m['V_error']}; {m['rejected']} rejected; "
                         f"max |e_a| {m['max_abs_e']:.2e}, max |ė_a| {m['max_abs_edot']:.2e}; "
                         f"within Eq. (45) {m['within_eq45']}"),
                case="i", coupled=True, guard=guard, rtol=rtol, atol=rtol / 1000, **m,
            ))  # fmt: skip
    configs = [(1e-12, 1e-7, 1e-9, "tikhonov"), (1e-15, 1e-7, 1e-9, "exact")] if quick else [
        (1e-12, 1e-7, 1e-9, "tikhonov"), (1e-14, 1e-7, 1e-9, "tikhonov"),
        (1e-16, 1e-7, 1e-9, "tikhonov"), (1e-18, 1e-8, 1e-12, "tikhonov"),
        (1e-15, 1e-7, 1e-9, "exact"), (1e-16, 1e-8, 1e-12, "exact"),
    ]  # fmt: skip
    for name in cases:
        for delta, rtol, atol, guard in configs:
            m = _run(
                px, name, guard, delta, rtol, atol, t1, 30_000 if guard == "tikhonov" else 150_000
            )
            recs.append(record(
                NAME, f"case ({name}), {guard}, delta {delta:g}, rtol {rtol:g}/atol {atol:g}: max |V/(V0 e^-t) - 1|",
                m["V_error"], "", quick=quick,
                details=(f"solved {m['solved']}; steps {m['steps']} ({m['rejected']} rejected); "
                         f"min |A|²/(2a₂V) {m['min_dist']:.1e}; max |Aθ̈ − b|/(αV) {m['residual']:.1e}; "
                         f"peak |Q^C| {m['peak']:.1f} N m"),
                case=name, guard=guard, rtol=rtol, atol=atol, delta=delta, **m,
            ))  # fmt: skip
    return recs


def table(recs: list[dict]) -> str:
    """Markdown: steps and V error per case and tolerance, sliding guard against Tikhonov."""
    walk = {
        (r["case"], r["guard"], r["rtol"]): r
        for r in recs
        if "steps" in r["figure"] and not r.get("coupled")
    }
    cases = sorted({k[0] for k in walk}, key=["i", "ii", "iii"].index)
    rtols = sorted({k[2] for k in walk}, reverse=True)
    head = "| rtol | " + " | ".join(f"({c}) slide | ({c}) tikhonov" for c in cases) + " |"
    rows = [head, "|---|" + "---|---|" * len(cases)]

    def cell(r):
        if not r["solved"]:
            return f"out of steps ({r['steps']:,})"
        return f"{r['steps']:,} steps, V {r['V_error']:.1e}"

    for rt in rtols:
        rows.append(f"| {rt:g} | " + " | ".join(
            f"{cell(walk[c, 'slide', rt])} | {cell(walk[c, 'tikhonov', rt])}" for c in cases
        ) + " |")  # fmt: skip
    return "\n".join(rows)
