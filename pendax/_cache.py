"""JAX's persistent compilation cache, for the command line and for library users.

A new process compiles every closed-loop solve afresh (case (i): ~9 s, against a solve of
~0.1 s). With the cache, XLA's compiled programs are kept on disk and a later process with the
same program (same shapes, options, pendax, jax and jaxlib) loads them instead of compiling;
tracing and lowering still run. The cache never changes a result: it stores the executable XLA
would have built.

The `pendax` command enables it by default in `cache_dir()`; `--no-cache` or
`PENDAX_NO_CACHE=1` turn it off. Library users call `enable_compilation_cache()` once, before
their first solve (or set JAX's own `JAX_COMPILATION_CACHE_DIR`).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

__all__ = ["cache_dir", "enable_compilation_cache"]

MIN_COMPILE_TIME_S = 0.2
"""Programs that compile faster than this are not written to the cache."""


def cache_dir() -> Path:
    """The cache folder: `PENDAX_CACHE_DIR`, else `$XDG_CACHE_HOME/pendax/xla`, else
    `~/.cache/pendax/xla`."""
    if os.environ.get("PENDAX_CACHE_DIR"):
        return Path(os.environ["PENDAX_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "pendax" / "xla"


def enable_compilation_cache(
    path: str | os.PathLike | None = None, *, off: bool = False
) -> Path | None:
    """Keep compiled programs in `path` (default `cache_dir()`) for later processes; returns
    the folder. With `off=True`, or `PENDAX_NO_CACHE` set (to anything but "" or "0"), turns
    every persistent cache off instead (JAX's own `JAX_COMPILATION_CACHE_DIR` included) and
    returns None; also None, caching nothing and failing nothing, if the folder cannot be
    created."""
    if off or os.environ.get("PENDAX_NO_CACHE", "") not in ("", "0"):
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    folder = Path(path).expanduser() if path is not None else cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return folder
