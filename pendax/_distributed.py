r"""Running one function over many samples on several devices and processes.

A batch is split into fixed-size chunks; each chunk is `vmap`ped and sharded over the local
devices with `jax.shard_map` (each device runs its own lanes), and under `jax.distributed` the
chunks are dealt round-robin to the processes and the results all-gathered. Every device always
runs the same lane count (the last chunk is padded by repetition), so a sample's result does
not depend on the chunk, the device or the process it ran on.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Hashable

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec

__all__ = ["device_map", "process_chunks", "gather_chunks", "chunk_indices"]


@functools.lru_cache(maxsize=16)
def device_map(fn: Callable, devices: tuple) -> Callable:
    """`run(shared, batch)`: `fn(shared, item)` for every item of `batch` (a pytree with a
    leading axis, a multiple of `len(devices)`), `vmap`ped and sharded over `devices`; jitted.
    `fn` must be hashable (compiled programs are cached on `(fn, devices)`)."""
    assert isinstance(fn, Hashable)
    mesh = Mesh(np.array(devices), ("s",))
    batched = jax.vmap(fn, in_axes=(None, 0))
    run = jax.shard_map(
        batched,
        mesh=mesh,
        in_specs=(PartitionSpec(), PartitionSpec("s")),
        out_specs=PartitionSpec("s"),
        check_vma=False,
    )
    return eqx.filter_jit(run)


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
