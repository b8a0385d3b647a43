"""The program cache (`pendax._cache.cached_program`): a key that tells programs apart by every
static part, an exported solve that gives the uncached route's numbers bit for bit, and the
plain route for whatever cannot be keyed or exported."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import pendax as px
from pendax import _cache


def _key(fun, *args):
    return _cache._key(fun, args)[0]


_double = px.simulate  # a pendax function as the key's label (the key never calls it)


def _make_scaler(c):
    def scale(x):
        return c * x

    scale.__module__ = "pendax.as_if"  # a local function of pendax's (the key names no other)
    return scale


def test_the_key_tells_static_parts_apart_and_is_stable():
    x = jnp.ones(3)
    slide = px.LyapunovController(px.QuadraticLyapunov(np.pi / 2, n=3))
    tikhonov = px.LyapunovController(px.QuadraticLyapunov(np.pi / 2, n=3), guard="tikhonov")
    assert _key(_double, slide, px.energy) == _key(_double, slide, px.energy)  # same program
    assert _key(_double, slide, px.energy) != _key(_double, tikhonov, px.energy)  # static field
    assert _key(_double, slide, px.energy) != _key(_double, slide, px.kinetic_energy)  # function
    assert _key(_double, x, px.energy) != _key(_double, jnp.ones(4), px.energy)  # a shape
    assert _key(_double, x, px.energy) != _key(_double, x.astype(jnp.int64), px.energy)  # dtype
    # local functions by their code and closure, never by their address
    assert _key(_double, x, _make_scaler(2.0)) == _key(_double, x, _make_scaler(2.0))
    assert _key(_double, x, _make_scaler(2.0)) != _key(_double, x, _make_scaler(3.0))
    # the values of arrays are inputs, not part of the key
    assert _key(_double, x, px.energy) == _key(_double, 2 * x, px.energy)


class _Own(eqx.Module):  # a user's class: its module is not one the key may name
    how: object = eqx.field(static=True)


def _apply(x, own):
    return own.how(x)


def test_what_cannot_be_keyed_runs_plainly(tmp_path, monkeypatch):
    monkeypatch.setitem(_cache._STATE, "programs", tmp_path)
    with pytest.raises(_cache._Unkeyable):
        _cache._key(_apply, (jnp.arange(3.0), _Own(jnp.sin)))
    before = _cache.program_counts()["uncached"]
    out = _cache.cached_program(_apply, jnp.arange(3.0), _Own(jnp.sin))
    assert _cache.program_counts()["uncached"] == before + 1
    assert not list(tmp_path.iterdir())
    np.testing.assert_array_equal(out, jnp.sin(jnp.arange(3.0)))


@pytest.mark.slow  # compiles for 13-39 s (measured): not in `make test-fast`
def test_an_exported_solve_is_the_uncached_solve(tmp_path, monkeypatch):
    """Case (i) at n = 3 through t* and the hand-over: exported by this
    process, loaded again from the file (as a later process does) and plain. Exported and
    loaded are one program (bit for bit); the plain one holds diffrax's input checks as host
    callbacks, which XLA rounds around differently: the same steps, their times 1e-5 apart
    (relative; the error estimate's round-off), 8.9e-13 rad apart in θ and 5e-10 (relative) in
    Q^C at t*, where the singular layer amplifies it; the CLI's case (i) at n = 10 is bit for
    bit (tests/test_cli.py)."""
    case = px.paper_case("i", n=3)
    kw = dict(t1=3.0, save_steps=True)
    plain = px.simulate(case.p, case.controller, case.theta0, **kw)
    monkeypatch.setitem(_cache._STATE, "programs", tmp_path)
    monkeypatch.setattr(_cache, "_CALLS", {})
    counts = _cache.program_counts()
    exported = px.simulate(case.p, case.controller, case.theta0, **kw)
    assert _cache.program_counts()["exported"] == counts["exported"] + 1
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1
    monkeypatch.setattr(_cache, "_CALLS", {})  # forget it in memory: load it from the file
    loaded = px.simulate(case.p, case.controller, case.theta0, **kw)
    assert _cache.program_counts()["loaded"] == counts["loaded"] + 1
    for name in ("t", "theta", "thetadot", "Q_c", "V", "norm_A", "slide", "t_steps"):
        ref = np.asarray(getattr(exported, name))
        np.testing.assert_array_equal(np.asarray(getattr(loaded, name)), ref, err_msg=name)
    for name in ("theta", "thetadot", "Q_c", "V"):  # the steps' times differ by ~1e-5 relative
        np.testing.assert_allclose(
            np.asarray(getattr(exported, name)), np.asarray(getattr(plain, name)), rtol=5e-9,
            atol=1e-11, err_msg=name,
        )  # fmt: skip
    assert {k: int(v) for k, v in loaded.stats.items()} == {
        k: int(v) for k, v in plain.stats.items()
    }
    assert bool(loaded.success) and loaded.result == plain.result


def test_a_failed_solve_from_the_cache_still_raises_with_its_reason(tmp_path, monkeypatch):
    case = px.paper_case("i", n=3)
    monkeypatch.setitem(_cache._STATE, "programs", tmp_path)
    monkeypatch.setattr(_cache, "_CALLS", {})
    with pytest.raises(px.SimulationError, match="max_steps"):
        px.simulate(case.p, case.controller, case.theta0, t1=3.0, max_steps=20)
    r = px.simulate(case.p, case.controller, case.theta0, t1=3.0, max_steps=20, throw=False)
    assert not bool(r.success)


@pytest.mark.slow  # compiles a sweep program (n = 3)
def test_a_sweep_with_a_weight_n_runs_uncached(tmp_path, monkeypatch):
    """A controller with a weight N (whose SPD check an exported program would hold as a NaN)
    keeps the sweep's per-device program out of the program cache, as it keeps `simulate`'s
    solve and the tuner's value-and-gradient (one rule: `_control.exportable`)."""
    case = px.paper_case("i", n=3)
    weighted = px.LyapunovController(case.controller.V, N=jnp.eye(3))
    monkeypatch.setitem(_cache._STATE, "programs", tmp_path)
    monkeypatch.setattr(_cache, "_CALLS", {})
    before = _cache.program_counts()
    res = px.sweep(case.p, weighted, case.smc, case.theta0, px.paper_uncertainty(3), 2, seed=1,
                   t1=0.05)  # fmt: skip
    assert res.summary()["succeeded"] == 2
    assert _cache.program_counts(before)["exported"] == 0 and not list(tmp_path.iterdir())
