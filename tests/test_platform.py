"""The platform pendax relies on: batched LAPACK factorisations that run side by side.

jaxlib 0.10.2 hung on a jitted program holding two *independent* batched factorisations (its
CPU LAPACK kernels split a batch over XLA's thread pool and waited on it); pendax used plain-XLA
loops, `lax.map` and a string switch on the solver to avoid them. jax >= 0.12 fixed it and
pendax now uses LAPACK everywhere, batched by `vmap`. These programs run in subprocesses with a
timeout, so a hang fails the test instead of stalling the suite.
"""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendax as px

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `pytest` (not `python -m pytest`) does not add the root
    sys.path.insert(0, str(ROOT))
from benchmarks import bench_platform  # noqa: E402

pytestmark = pytest.mark.slow  # paper-scale solves or subprocesses: not in `make test-fast`

_TWO_FACTORISATIONS = textwrap.dedent(
    """
    import jax, jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)

    @jax.jit
    def f(a, b, r):
        la, lb = jnp.linalg.cholesky(a), jnp.linalg.cholesky(b)
        return la.sum() + lb.sum() + jnp.linalg.solve(a, r[..., None]).sum() + jnp.linalg.solve(b, r[..., None]).sum()

    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(k1, (256, 20, 20))
    y = jax.random.normal(k2, (256, 20, 20))
    eye = jnp.eye(20)
    a, b = x @ x.mT + 20 * eye, y @ y.mT + 20 * eye
    r = jax.random.normal(k3, (256, 20))
    for _ in range(2000):
        out = f(a, b, r)
    out.block_until_ready()
    import numpy as np
    A, B, R = (np.asarray(v) for v in (a, b, r))
    ref = (np.linalg.cholesky(A).sum() + np.linalg.cholesky(B).sum()
           + np.linalg.solve(A, R[..., None]).sum() + np.linalg.solve(B, R[..., None]).sum())
    print("DONE", repr(float(out)), repr(float(ref)))
    """
)

_VMAPPED_SWEEP = textwrap.dedent(
    """
    import json
    import diffrax, jax, jax.numpy as jnp, numpy as np
    import pendax as px
    case = px.paper_case("i", n=3)
    model = px.paper_uncertainty(3)
    res = px.sweep(case.p, case.controller, case.smc, case.theta0, model, 16,
                   seed=1, t1=0.5, chunk_size=8)
    assert res.stats["success"].all() and res.stats["within_bounds"].all()
    # the same samples drawn directly, and three of them solved alone (no vmap, no batched
    # factorisation) through the public loop: the tracking-error solve of the sweep
    vals, actuals = model.sample(jax.random.PRNGKey(1), case.p, 16)
    nominal = px.solve_nominal_dense(case.p, case.controller, case.theta0, 0.5, 1e-10, 1e-12)

    @jax.jit
    def alone(p_a):
        loop = px.TrackingErrorLoop(nominal, case.p, p_a, case.controller, case.smc)
        z = jnp.zeros(3)
        sol = px.solve_loop(loop, (z, z), 0.5, rtol=1e-7, atol=1e-14, dt0=1e-6,
                            max_steps=20_000, saveat=diffrax.SaveAt(
                                steps=True, fn=lambda t, y, args: jnp.max(jnp.abs(y[0]))))
        return jnp.max(jnp.where(jnp.isfinite(sol.ts), sol.ys, -jnp.inf)), sol.stats["num_steps"]

    picks = [0, 7, 15]
    single = [alone(jax.tree.map(lambda x: x[i], actuals)) for i in picks]
    print("DONE", json.dumps(dict(
        density_diff=float(np.abs(np.asarray(vals["density"]) - res.params["density"]).max()),
        max_abs_e=[float(res.stats["max_abs_e"][i]) for i in picks],
        steps=[int(res.stats["steps"][i]) for i in picks],
        max_abs_e_alone=[float(e) for e, _ in single], steps_alone=[int(s) for _, s in single])))
    """
)


def _run(script: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=timeout
    )


def _done(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 0 and "DONE" in r.stdout, r.stderr[-2000:]
    return r.stdout.split("DONE", 1)[1].strip()


def test_two_independent_batched_factorisations_run_to_completion():
    """The program finishes, and with NumPy's value (the sums of the batched Cholesky factors
    and of the batched solves)."""
    out, ref = (float(x) for x in _done(_run(_TWO_FACTORISATIONS, timeout=300)).split())
    # measured: equal (61416.60866148614 both): sums of 2 x 256 x 230 terms at round-off, so
    # a factor is left for other LAPACK builds
    assert out == pytest.approx(ref, rel=1e-12, abs=0), (out, ref)


def test_vmapped_sweep_with_lapack_factorisations_runs_to_completion():
    """The vmapped sweep finishes, and each sample's numbers are those of the same sample
    solved alone (no vmap, no batched factorisation)."""
    got = json.loads(_done(_run(_VMAPPED_SWEEP, timeout=600)))
    assert got["density_diff"] == 0.0  # the sweep's draws are model.sample's
    # measured: the same steps (37, 37, 35) and max |e_a| (2.4e-11 ... 3.7e-11 rad) within
    # 1.3e-11 relative: round-off between batched and unbatched LAPACK, so a factor of ~80 is
    # left; a step count may move by one where round-off tips an accept/reject
    np.testing.assert_allclose(got["max_abs_e"], got["max_abs_e_alone"], rtol=1e-9, atol=0)
    assert np.abs(np.subtract(got["steps"], got["steps_alone"])).max() <= 1, got


def _lapack_calls(fn, *args) -> set[str]:
    hlo = jax.jit(fn).lower(*args).as_text()
    return {name for name in ("potrf", "getrf", "syevd", "sytrd") if name in hlo}


def test_batched_paths_use_lapack():
    """The vmapped closed loop and Rosenbrock step factorise with LAPACK (no plain-XLA loops):
    Cholesky for M (the dense route; the O(n) route has no factorisation), LU for the stage
    matrix; Eq. (53)'s largest eigenvalue takes none (the O(n) recursion on M - λI: no
    tridiagonal reduction, no eigh)."""
    case = px.paper_case("i", n=3)
    C = case.controller
    dense = px.LyapunovController(C.V, C.N, C.delta, C.guard, method="dense")
    loop = px.CoupledLoop(case.p, case.p_actual, dense, case.smc)
    rng = np.random.default_rng(0)
    ys = tuple(jnp.asarray(rng.uniform(-1, 1, (8, 3))) for _ in range(4))
    obs = jax.vmap(lambda *y: loop.observe(0.0, y, None)["beta_required"])
    assert _lapack_calls(obs, *ys) == {"potrf"}

    solver = px.Rodas5P()
    term = diffrax.ODETerm(loop)

    def step(*y):
        return solver.step(term, 0.0, 1e-3, y, None, None, False)[0]

    assert "getrf" in _lapack_calls(jax.vmap(step), *ys)


def test_the_platform_check_passes_on_the_pinned_jaxlib():
    """`python -m benchmarks --only platform` (quick), the check the docs tell users to run on
    their jaxlib: on the pinned release both elementwise kernels beat a 10x10 cho_solve
    (measured about 3.1x and 3.6x; jaxlib 0.12.1 gives 0.08x and 0.25x)."""
    recs = bench_platform.run(quick=True)
    ratios = {r["figure"]: r["ratio"] for r in recs if r["ratio"] is not None}
    assert len(ratios) == 2, ratios
    assert all(1.0 <= v <= 30.0 for v in ratios.values()), ratios
    assert recs[-1]["value"] is True  # "fast elementwise kernels"
