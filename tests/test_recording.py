"""`pendax._solver.recording.Recording`: what diffrax's `SaveAt(steps=True)` and
`SaveAt(ts=grid)` give, reduced in the solver state (the sweeps' per-sample solve)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import pendax  # noqa: F401 - float64
from pendax._solver.recording import Recording
from pendax.solvers import Rodas5P

GRID = jnp.linspace(0.0, 10.0, 41)


def _oscillator(t, y, w):
    x, v = y
    return v, -(w**2) * x - 0.1 * v + jnp.sin(t)


def _solve(w, max_steps=4096):
    """One damped, forced oscillator: `Recording` and diffrax's own saving, same steps."""
    fold = lambda acc, t, y: (acc[0] + 1, jnp.maximum(acc[1], jnp.abs(y[0])), t)
    acc0 = (jnp.asarray(0), jnp.asarray(-jnp.inf), jnp.asarray(0.0))
    kw = dict(t0=0.0, t1=10.0, dt0=1e-3, y0=(jnp.asarray(1.0), jnp.asarray(0.0)), args=w,
              stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
              max_steps=max_steps, throw=False)  # fmt: skip
    term = diffrax.ODETerm(_oscillator)
    rec = diffrax.diffeqsolve(term, Recording(Rodas5P(), fold, acc0, GRID),
                              saveat=diffrax.SaveAt(t1=True, solver_state=True), **kw)  # fmt: skip
    ref = diffrax.diffeqsolve(term, Rodas5P(), saveat=diffrax.SaveAt(subs=[
        diffrax.SubSaveAt(steps=True), diffrax.SubSaveAt(ts=GRID)]), **kw)  # fmt: skip
    return rec, ref


def _check(rec, ref):
    (count, top, last), on_grid = rec.solver_state.acc, rec.solver_state.on_grid
    steps_t, steps_y = ref.ts[0], ref.ys[0]
    done = np.isfinite(np.asarray(steps_t))
    assert int(count) == int(ref.stats["num_accepted_steps"]) == done.sum()
    assert float(top) == np.max(np.abs(np.asarray(steps_y[0])[done]))
    assert float(last) == np.asarray(steps_t)[done][-1]
    for a, b in zip(on_grid, ref.ys[1], strict=True):  # inf where not reached, as diffrax
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_array_equal(np.isinf(a), np.isinf(b))
        np.testing.assert_allclose(a[np.isfinite(b)], b[np.isfinite(b)], rtol=1e-14, atol=1e-15)


def test_recording_equals_diffrax_saving():
    rec, ref = _solve(jnp.asarray(2.0))
    assert rec.result == diffrax.RESULTS.successful
    assert int(ref.stats["num_rejected_steps"]) > 0  # a rejected step leaves nothing recorded
    np.testing.assert_array_equal(rec.ys[0], ref.ys[1][0][-1:])
    _check(rec, ref)


def test_recording_under_vmap_and_a_solve_that_runs_out_of_steps():
    """Lanes of other frequencies take other steps; the last one runs out of steps half way
    (the grid after it stays inf)."""
    ws = jnp.asarray([0.5, 1.0, 2.0, 8.0])
    recs, refs = jax.vmap(lambda w: _solve(w, max_steps=400))(ws)
    ok = np.asarray(recs.result == diffrax.RESULTS.successful)
    assert ok[:3].all() and not ok[3]
    for i in range(4):
        _check(*jax.tree.map(lambda x, i=i: x[i], (recs, refs)))
