"""Cost of gradients through the stiff solves (issue: tuning): one value-and-gradient of a tuning
objective against one forward evaluation of the same objective (same jitted solve, same gains),
and the wall time of one Adam iteration, for the nominal and the uncertain system (case i).

First compilation (issue 25): `jit(value_and_grad)` of the objective `pendax tune` builds by
default (case (i), effort over T = 3 s), traced, lowered and compiled in a fresh process (no
compilation cache), in reverse mode and in forward mode with two gains, and the same objective
without any gradient (`jit` of the value alone): the floor under both, what the solve and the
controller cost to compile before anything is differentiated."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from ._harness import interleaved_medians, record

NAME = "tuning"


_FIRST_COMPILE = """
import json, sys, time
import pendax as px
from pendax import _cache, _objectives as ob
mode = sys.argv[1]
prob = px.make_problem("i", t1=float(sys.argv[2]), mode="forward" if mode == "forward" else "reverse")
gm = px.GainMap()
z = gm.to_z({"a1": 1.0, "a2": 1.0, "a12": 0.5, "k": 10.0, "eps": 1e-4, "beta": 1e5})
w, sc = ob._full_weights(prob, {"effort": 1.0}, None)
if mode == "reverse":
    fn, args = _cache._plain(ob._vg_reverse), (z, prob, gm, w, sc, None)
elif mode == "value":  # no gradient: the objective alone
    fn, args = _cache._plain(ob._objective), (z, prob, gm, w, sc, None)
else:
    zt = {k: z[k] for k in ("a1", "a12")}
    zf = {k: v for k, v in z.items() if k not in zt}
    fn, args = _cache._plain(ob._vg_forward), (zt, zf, prob, gm, w, sc, None)
t0 = time.perf_counter()
lowered = fn.lower(*args)
t1 = time.perf_counter()
lowered.compile()
t2 = time.perf_counter()
print(json.dumps({"lower_s": t1 - t0, "compile_s": t2 - t1}))
"""


def _fresh_process(script: str, *args) -> dict:
    """The JSON line `script` prints last, run in a fresh process without any compilation
    cache."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", script, *map(str, args)], env=env, check=True,
                         capture_output=True, text=True).stdout  # fmt: skip
    return json.loads(out.strip().splitlines()[-1])


def _first_compile(mode: str, t1: float) -> dict:
    """Trace + lower and XLA compile of the tuning objective's value-and-gradient (`mode`
    "reverse" or "forward"), or of its value alone ("value"), in a fresh process without any
    compilation cache."""
    return _fresh_process(_FIRST_COMPILE, mode, t1)


_ROBUST = """
import json, sys, time
import jax
if sys.argv[1] == "vmap":  # the route before: the actual pendulums' tracking solves vmapped
    jax.lax.map = lambda f, xs, **kw: jax.vmap(f)(xs)
import pendax as px
samples, t1, mode = int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
prob = px.make_problem("i", t1=t1, uncertain=True, samples=samples, seed=1, mode=mode)
gm = px.GainMap()
z = gm.to_z({"a1": 1.0, "a2": 1.0, "a12": 0.5, "k": 10.0, "eps": 1e-4, "beta": 1e5})
vg = px.value_and_grad(prob, {"track": 1.0, "effort": 1.0}, gm)
t0 = time.perf_counter()
jax.block_until_ready(vg(z))
t_first = time.perf_counter() - t0
runs = []
for _ in range(3):
    t0 = time.perf_counter()
    (v, aux), _ = jax.block_until_ready(vg(z))
    runs.append(time.perf_counter() - t0)
print(json.dumps({"first_s": t_first, "run_s": sorted(runs)[1], "value": float(v),
                  "steps": float(aux["steps"])}))
"""


def _robust_route(route: str, samples: int, t1: float, mode: str) -> dict:
    """First and (median of 3) later value_and_grad of a robust problem in a fresh process,
    the actual pendulums' tracking solves in pendax's `lax.map` or vmapped (the route before)."""
    return _fresh_process(_ROBUST, route, samples, t1, mode)


def _robust_rows(quick: bool) -> list[dict]:
    """Robust tuning (`samples=S`): pendax's `lax.map` over the actual pendulums against the
    vmap it replaced, each route in its own fresh process, one after the other."""
    samples, t1 = 2, 0.5 if quick else 3.0
    recs = []
    for mode in ("reverse", "forward"):
        m, v = (_robust_route(route, samples, t1, mode) for route in ("map", "vmap"))
        rel = abs(m["value"] - v["value"]) / abs(v["value"])
        recs.append(record(NAME, f"robust problem (S = {samples}, track + effort, T = {t1} s), {mode} mode: value_and_grad, lax.map over the actual pendulums", m["run_s"], "s",
                           baseline="vmap over them (before)", baseline_value=v["run_s"], ratio=v["run_s"] / m["run_s"], quick=quick,
                           details=f"a fresh process each, median of 3 calls; first call (compile included) {m['first_s']:.1f} s vs {v['first_s']:.1f} s; values {rel:.1e} apart, mean steps {m['steps']:.1f} vs {v['steps']:.1f}"))  # fmt: skip
    return recs


def run(quick: bool) -> list[dict]:
    import pendax as px

    reps = 2 if quick else 9
    t1 = 0.5 if quick else 2.0
    recs = []
    t_first = 0.5 if quick else 3.0
    floor = _first_compile("value", t_first)
    floor_s = floor["lower_s"] + floor["compile_s"]
    recs.append(record(NAME, f"first jit of the objective alone (no gradient), case (i), effort over T = {t_first} s", floor_s, "s",
                       quick=quick, details=f"the floor under the two rows below: fresh process, no compilation cache: trace + lower {floor['lower_s']:.1f} s, XLA compile {floor['compile_s']:.1f} s"))  # fmt: skip
    for mode, what in (("reverse", "reverse mode, all 6 gains"),
                       ("forward", "forward mode, a1 and a12")):  # fmt: skip
        c = _first_compile(mode, t_first)
        total = c["lower_s"] + c["compile_s"]
        recs.append(record(NAME, f"first jit(value_and_grad), case (i), effort over T = {t_first} s, {what}", total, "s",
                           baseline="the objective alone (no gradient)", baseline_value=floor_s, ratio=floor_s / total,
                           goal="≤ 10 s", goal_met=total <= 10.0, quick=quick, headline=mode == "reverse",
                           details=f"fresh process, no compilation cache: trace + lower {c['lower_s']:.1f} s, XLA compile {c['compile_s']:.1f} s"))  # fmt: skip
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
        t_f, t_vg, t_vgf = interleaved_medians(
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
    return recs + _robust_rows(quick)
