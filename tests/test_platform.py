"""The platform pendax relies on: batched LAPACK factorisations that run side by side.

jaxlib 0.10.2 hung on a jitted program holding two *independent* batched factorisations (its
CPU LAPACK kernels split a batch over XLA's thread pool and waited on it); pendax used plain-XLA
loops, `lax.map` and a string switch on the solver to avoid them. jax >= 0.12 fixed it and
pendax now uses LAPACK everywhere, batched by `vmap`. These programs run in subprocesses with a
timeout, so a hang fails the test instead of stalling the suite.
"""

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
    print("DONE", float(out))
    """
)

_VMAPPED_SWEEP = textwrap.dedent(
    """
    import pendax as px
    case = px.paper_case("i", n=3)
    res = px.sweep(case.p, case.controller, case.smc, case.theta0, px.paper_uncertainty(3), 16,
                   seed=1, t1=0.5, chunk_size=8)
    assert res.stats["success"].all() and res.stats["within_bounds"].all()
    print("DONE", res.stats["steps"].tolist())
    """
)


def _run(script: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=timeout
    )


def test_two_independent_batched_factorisations_run_to_completion():
    r = _run(_TWO_FACTORISATIONS, timeout=300)
    assert r.returncode == 0 and "DONE" in r.stdout, r.stderr[-2000:]


def test_vmapped_sweep_with_lapack_factorisations_runs_to_completion():
    r = _run(_VMAPPED_SWEEP, timeout=600)
    assert r.returncode == 0 and "DONE" in r.stdout, r.stderr[-2000:]


def _lapack_calls(fn, *args) -> set[str]:
    hlo = jax.jit(fn).lower(*args).as_text()
    return {name for name in ("potrf", "getrf", "syevd") if name in hlo}


def test_batched_paths_use_lapack():
    """The vmapped closed loop and Rosenbrock step factorise with LAPACK (no plain-XLA loops):
    Cholesky for M (the dense route; the O(n) route has no factorisation), LU for the stage
    matrix, eigh for Eq. (53)."""
    case = px.paper_case("i", n=3)
    C = case.controller
    dense = px.LyapunovController(C.V, C.N, C.delta, C.guard, method="dense")
    loop = px.CoupledLoop(case.p, case.p_actual, dense, case.smc)
    rng = np.random.default_rng(0)
    ys = tuple(jnp.asarray(rng.uniform(-1, 1, (8, 3))) for _ in range(4))
    obs = jax.vmap(lambda *y: loop.observe(0.0, y, None)["beta_required"])
    assert _lapack_calls(obs, *ys) == {"potrf", "syevd"}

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
