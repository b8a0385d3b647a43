r"""Running one function over many samples on several devices and processes.

A batch is split into chunks; each chunk is split evenly over the local devices, and every
device runs its share through *one* compiled single-device program, `jit(vmap(fn))` over
exactly `LANES` items, in groups (the last group padded by repetition), `host_threads` groups
at once, each called from a thread of its own (XLA:CPU runs the small operations of one such
program one after another). Under `jax.distributed` the chunks are dealt round-robin to the
processes and the results all-gathered. The program's width never changes, so a sample's
result is bit-for-bit the same whatever the sample count, the chunk size, the device count or
the process it ran on.

Why one width: XLA compiles a `vmap` of another width apart, and its CPU code for the O(n)
dynamics differs between widths (measured 7e-15 in $\ddot\theta$ between 8 and 64 lanes);
the tracking-error solve amplifies that round-off (the step control near the start and
through the A = 0 hand-over): 8 samples at 8 and at 64 lanes differed by 9e-5 in max |e_a|
and 1e-3 in max |ė_a| (paper setting, seed 3). Inside a 64-lane program a sample's numbers do
not depend on its lane (tested with the samples rotated); at 8 lanes they did (1e-3).
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import threading
from collections.abc import Callable, Hashable
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from ._cache import cached_program, programs_on

__all__ = ["LANES", "device_map", "host_threads", "resolve_threads", "process_chunks", "gather_chunks", "chunk_fill",
           "chunk_indices", "sweep_plan"]  # fmt: skip

LANES = 64
"""The width of the one compiled per-device program (items per `vmap`)."""


def sweep_plan(samples: int, chunk_size: int | None, device_count: int) -> tuple[int, int, int]:
    """`(per_device, devices, chunks)` for `samples` items: `per_device` items per device and
    chunk (`chunk_size`, default `LANES`), the devices the batch fills (at most
    `device_count`), and the chunks of `per_device * devices` items. Neither changes a
    sample's numbers (module docstring); the chunk is the unit of progress and streaming."""
    if not (isinstance(samples, int | np.integer) and samples > 0):
        raise ValueError(f"samples: must be a positive integer, got {samples!r}.")
    if chunk_size is None:
        per = LANES
    elif (
        isinstance(chunk_size, int | np.integer)
        and not isinstance(chunk_size, bool)
        and chunk_size > 0
    ):
        per = int(chunk_size)
    else:
        raise ValueError(
            f"chunk_size: must be a positive integer or None ({LANES}), got {chunk_size!r}."
        )
    devices = max(1, min(int(device_count), math.ceil(samples / per)))
    return per, devices, math.ceil(samples / (per * devices))


@functools.lru_cache(maxsize=16)
def _vmapped(fn: Callable) -> Callable:
    return eqx.filter_jit(jax.vmap(fn, in_axes=(None, 0)))


def _lanes(fn: Callable, shared, items):
    """`fn(shared, item)` for every item of `items`: the per-device program, as the program
    cache keeps it (`fn` static, described by value)."""
    return jax.vmap(fn, in_axes=(None, 0))(shared, items)


def host_threads(devices: int) -> int:
    """Programs a sweep keeps running at once on each of `devices` local devices: the cores
    this process may use, shared out among the devices (at least one each).

    XLA:CPU runs the operations of one program one after another (a 64-lane Rodas5P step is
    some 1,200 small ones), and programs called from different threads at the same time: two
    64-lane groups from two threads took 0.44-0.45 s against 0.70-0.96 s one after the other
    (case i, 25 s, 2 cores), with the same numbers bit for bit."""
    if hasattr(os, "sched_getaffinity"):
        cores = len(os.sched_getaffinity(0))
    else:  # pragma: no cover (macOS, Windows)
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, devices))


def resolve_threads(threads, devices: int) -> int:
    """`threads` checked (a positive integer), or `host_threads(devices)` for None."""
    if threads is None:
        return host_threads(devices)
    if isinstance(threads, bool) or not isinstance(threads, int | np.integer) or threads < 1:
        raise ValueError(f"threads: must be a positive integer or None, got {threads!r}.")
    return int(threads)


_LEADERS: dict = {}
_LEADERS_LOCK = threading.Lock()


def _signature(tree) -> tuple:
    """What `eqx.filter_jit` compiles a call of `tree` for: its structure, its arrays' shapes
    and dtypes and its other leaves."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((x.shape, x.dtype) if eqx.is_array(x) else x for x in leaves)


@contextlib.contextmanager
def _compiled_once(key):
    """The first call for `key` runs alone (it compiles the program); later ones, from any
    thread, wait until it has ended. A key that cannot be hashed is not waited for."""
    try:
        hash(key)
    except TypeError:
        yield
        return
    with _LEADERS_LOCK:
        done = _LEADERS.get(key)
        leader = done is None
        if leader:
            done = _LEADERS[key] = threading.Event()
    if not leader:
        done.wait()
        yield
        return
    try:
        yield
    finally:
        done.set()


def device_map(
    fn: Callable, devices: tuple, threads: int | None = None, *, cache: bool = True
) -> Callable:
    """`run(shared, batch)`: `fn(shared, item)` for every item of `batch` (a pytree with a
    leading axis, a multiple of `len(devices)`).

    Every device runs the *same* single-device program — `jit(vmap(fn))` over `LANES` items —
    over its equal share of the batch in groups of `LANES` items (the last padded by
    repeating its last item), `threads` groups at a time on each device (default
    `host_threads`), each called from a thread of its own: an item's result is bit-for-bit
    what one device gives, whatever the batch, the devices or the threads. (A `shard_map` over
    the devices is an SPMD program that XLA compiles and fuses apart; its round-off, amplified
    by adaptive step control, changed step counts and numbers at 1e-3 relative.) Calls of
    `run` from several threads share each device's `threads` slots; the first group of a
    program (a new signature of `shared`) runs alone, so that it compiles once. `fn` must be
    hashable: the compiled program is cached on it. With the program cache on and `cache`, the
    program goes through it (`pendax._cache.cached_program`), for later processes too.
    """
    assert isinstance(fn, Hashable)
    run = _vmapped(fn)
    devices = tuple(devices)
    threads = resolve_threads(threads, len(devices))
    slots = [threading.BoundedSemaphore(threads) for _ in devices]
    pool = ThreadPoolExecutor(len(devices) * threads, thread_name_prefix="pendax-lanes")

    def group(i, shared, part, g):
        items = jax.tree_util.tree_map(lambda x: x[chunk_indices(g, LANES, x.shape[0])], part)
        with _compiled_once((fn, devices[i], _signature((shared, items)))), slots[i]:
            if cache and programs_on():
                return jax.block_until_ready(cached_program(_lanes, fn, shared, items))
            return jax.block_until_ready(run(shared, items))

    def call(shared, batch):
        size = jax.tree_util.tree_leaves(batch)[0].shape[0]
        per = size // len(devices)
        futures = []
        for i, dev in enumerate(devices):
            put = lambda x, dev=dev: jax.device_put(x, dev) if eqx.is_array(x) else x
            part = jax.tree_util.tree_map(lambda x, i=i: x[i * per : (i + 1) * per], batch)
            part, on = jax.tree_util.tree_map(put, (part, shared))
            groups = range(math.ceil(per / LANES))
            futures.append([pool.submit(group, i, on, part, g) for g in groups])
        outs = [
            jax.tree_util.tree_map(lambda *x: jnp.concatenate(x)[:per], *[f.result() for f in fs])
            for fs in futures
        ]
        if len(devices) == 1:
            return outs[0]
        return jax.tree_util.tree_map(lambda *x: np.concatenate([np.asarray(a) for a in x]), *outs)

    return call


def process_chunks(n_chunks: int) -> list[int]:
    """The chunks this process runs: every `process_count`-th, starting at its index."""
    return list(range(jax.process_index(), n_chunks, jax.process_count()))


def chunk_fill(c: int, chunk: int, samples: int) -> int:
    """How many real samples chunk `c` of size `chunk` holds (the last one may hold fewer)."""
    return min(chunk, samples - c * chunk)


def chunk_indices(c: int, chunk: int, samples: int) -> np.ndarray:
    """Sample indices of chunk `c` of size `chunk`, the tail padded with the last sample."""
    return np.minimum(np.arange(c * chunk, (c + 1) * chunk), samples - 1)


def gather_chunks(mine: dict[str, np.ndarray], n_chunks: int) -> dict[str, np.ndarray]:
    """All processes' chunk results `(n_chunks, chunk)` from this process's `mine`
    `(len(process_chunks(n_chunks)), chunk)` (an all-gather under `jax.distributed`)."""
    pcount = jax.process_count()
    if pcount == 1:
        return mine
    per_proc = int(math.ceil(n_chunks / pcount))
    have = len(next(iter(mine.values())))
    padded = {
        k: np.concatenate([v, np.repeat(v[-1:], per_proc - have, 0)]) if per_proc > have else v
        for k, v in mine.items()
    }
    gathered = multihost_utils.process_allgather(padded, tiled=False)  # (pcount, per_proc, ...)
    full = {k: np.empty((n_chunks, *v.shape[1:]), v.dtype) for k, v in padded.items()}
    for q in range(pcount):
        for j, c in enumerate(range(q, n_chunks, pcount)):
            for k in full:
                full[k][c] = np.asarray(gathered[k])[q, j]
    return full
