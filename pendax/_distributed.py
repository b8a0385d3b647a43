r"""Running one function over many samples on several devices and processes.

A batch is split into fixed-size chunks; each chunk is split evenly over the local devices, every
device running the same compiled single-device program (`jit(vmap(fn))` of a fixed lane count),
and under `jax.distributed` the chunks are dealt round-robin to the processes and the results
all-gathered. The last chunk is padded by repetition, so every program has the same shape and a
sample's result does not depend on the sample count, the chunk, the device count or the process
it ran on. It does depend on the lane count of the program: XLA compiles a `vmap` of another
width differently, and the stiff error dynamics amplify the round-off (measured: 5e-7 relative
in max |e_a| between widths 2 and 3). `sweep_plan` fixes the lane count from the settings and
the sample count only, never from the devices.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Hashable
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import numpy as np

__all__ = ["AUTO_LANES", "device_map", "process_chunks", "gather_chunks", "chunk_indices",
           "sweep_plan"]  # fmt: skip

AUTO_LANES = 64


def sweep_plan(samples: int, chunk_size: int | None, device_count: int) -> tuple[int, int, int]:
    """`(lanes, devices, chunks)` for `samples` items: `lanes` per device (`chunk_size` when
    given; `None` sizes it to the work: `AUTO_LANES`, or the power of two at or above `samples`
    for a smaller batch, so 8 samples run 8 lanes, not 64, and 5 to 8 samples share one
    program), the devices the batch fills (at most `device_count`), and the chunks of
    `lanes * devices` items. The lane count never depends on `device_count`."""
    if not (isinstance(samples, int | np.integer) and samples > 0):
        raise ValueError(f"samples: must be a positive integer, got {samples!r}.")
    if chunk_size is None:
        lanes = min(AUTO_LANES, 1 << (int(samples) - 1).bit_length())
    elif (
        isinstance(chunk_size, int | np.integer)
        and not isinstance(chunk_size, bool)
        and chunk_size > 0
    ):
        lanes = int(chunk_size)
    else:
        raise ValueError(
            f"chunk_size: must be a positive integer or None (sized to the work), got {chunk_size!r}."
        )
    devices = max(1, min(int(device_count), math.ceil(samples / lanes)))
    return lanes, devices, math.ceil(samples / (lanes * devices))


@functools.lru_cache(maxsize=16)
def _vmapped(fn: Callable) -> Callable:
    return eqx.filter_jit(jax.vmap(fn, in_axes=(None, 0)))


def device_map(fn: Callable, devices: tuple) -> Callable:
    """`run(shared, batch)`: `fn(shared, item)` for every item of `batch` (a pytree with a
    leading axis, a multiple of `len(devices)`).

    Every device runs the *same* single-device program — `jit(vmap(fn))` over its equal share of
    the batch, dispatched from one thread per device so that the devices run concurrently — so
    a lane's result is bit-for-bit what one device gives. (A `shard_map` over the devices is an
    SPMD program that XLA compiles and fuses apart; its round-off, amplified by adaptive step
    control, changed step counts and numbers at 1e-3 relative.) `fn` must be hashable: the
    compiled program is cached on it.
    """
    assert isinstance(fn, Hashable)
    run = _vmapped(fn)
    devices = tuple(devices)

    def call(shared, batch):
        size = jax.tree_util.tree_leaves(batch)[0].shape[0]
        per = size // len(devices)
        parts = [
            jax.tree_util.tree_map(lambda x, i=i: x[i * per : (i + 1) * per], batch)
            for i in range(len(devices))
        ]

        def on(i):
            put = lambda x: jax.device_put(x, devices[i]) if eqx.is_array(x) else x
            out = run(jax.tree_util.tree_map(put, shared), jax.tree_util.tree_map(put, parts[i]))
            return jax.block_until_ready(out)

        if len(devices) == 1:
            return on(0)

        with ThreadPoolExecutor(len(devices)) as pool:
            outs = list(pool.map(on, range(len(devices))))
        return jax.tree_util.tree_map(lambda *x: np.concatenate([np.asarray(a) for a in x]), *outs)

    return call


def process_chunks(n_chunks: int) -> list[int]:
    """The chunks this process runs: every `process_count`-th, starting at its index."""
    return list(range(jax.process_index(), n_chunks, jax.process_count()))


def chunk_indices(c: int, chunk: int, samples: int) -> np.ndarray:
    """Sample indices of chunk `c` of size `chunk`, the tail padded with the last sample."""
    return np.minimum(np.arange(c * chunk, (c + 1) * chunk), samples - 1)


def gather_chunks(mine: dict[str, np.ndarray], n_chunks: int) -> dict[str, np.ndarray]:
    """All processes' chunk results `(n_chunks, chunk)` from this process's `mine`
    `(len(process_chunks(n_chunks)), chunk)` (an all-gather under `jax.distributed`)."""
    pcount = jax.process_count()
    if pcount == 1:
        return mine
    from jax.experimental import multihost_utils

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
