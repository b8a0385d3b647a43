"""Compilation once, not every run: JAX's persistent compilation cache and pendax's program
cache, for the command line and for library users.

A new process compiles every closed-loop solve afresh (case (i): ~9 s, against a solve of
~0.1 s). With the cache on:

- XLA's compiled programs are kept on disk (JAX's persistent cache), and a later process with
  the same program loads them instead of compiling;
- the solves of `simulate` and `simulate_uncertain`, the tuner's value-and-gradient
  (`value_and_grad`) and a sweep's per-device program (`pendax._distributed.device_map`) are
  also kept traced and lowered, as serialized `jax.export` programs in
  `programs/` inside the cache folder (`cached_program`), so a later process skips tracing and
  lowering too.

A program is keyed by everything that makes it: the function, the structure, shapes and
dtypes of its arguments, every static (non-array) part of them described by value (functions
by module, name and, for local ones, code and closure), pendax's source files, the versions
of jax, jaxlib, diffrax, equinox, lineax and optimistix, the backend and the x64 flag.
Anything that cannot be described so (an object of a user's own module, say) is not cached:
the call runs as plain `eqx.filter_jit` instead. The key knows pendax by its source files, not
by what a process patches at run time: turn the cache off in a process that replaces pendax's
functions. XLA's cache never changes a result. An exported solve holds diffrax's argument
checks as NaN selects instead of host callbacks (`_runtime_checks_as_nan`), which XLA may round
differently in the last bits: bit for bit in case (i) at n = 10, 9e-13 rad apart at n = 3.

The `pendax` command enables both by default in `cache_dir()`; `--no-cache` or
`PENDAX_NO_CACHE=1` turn them off. Library users call `enable_compilation_cache()` once,
before their first solve (JAX's own `JAX_COMPILATION_CACHE_DIR` enables XLA's part alone).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import sys
import threading
import types
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

try:  # where `eqx.error_if` reads its mode (`EQX_ON_ERROR`) at trace time
    from equinox import _errors as _eqx_errors
except ImportError:  # pragma: no cover - another equinox layout: no program cache
    _eqx_errors = None

__all__ = ["cache_dir", "enable_compilation_cache", "program_counts"]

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
    """Keep compiled programs, and the exported solves (`cached_program`), in `path`
    (default `cache_dir()`) for later processes; returns the folder. With `off=True`, or
    `PENDAX_NO_CACHE` set (to anything but "" or "0"), turns every persistent cache off
    instead (JAX's own `JAX_COMPILATION_CACHE_DIR` included) and returns None; also None,
    caching nothing and failing nothing, if the folder cannot be created."""
    if off or os.environ.get("PENDAX_NO_CACHE", "") not in ("", "0"):
        jax.config.update("jax_enable_compilation_cache", False)
        _STATE["programs"] = None
        return None
    folder = Path(path).expanduser() if path is not None else cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    _STATE["programs"] = folder / "programs"
    return folder


# -- the program cache -----------------------------------------------------------------------

_STATE: dict[str, Any] = {"programs": None}
_CALLS: dict[str, Callable] = {}
_UNEXPORTABLE: set[str] = set()
_LOCK = threading.RLock()
_COUNTS = {"loaded": 0, "exported": 0, "uncached": 0}

#: the modules whose functions and objects a program key may describe by name
_KEYED_MODULES = (
    "pendax",
    "diffrax",
    "equinox",
    "lineax",
    "optimistix",
    "jax",
    "jaxlib",
    "numpy",
    "builtins",
)


def programs_on() -> bool:
    """Whether the program cache is on in this process (`enable_compilation_cache`)."""
    return _STATE["programs"] is not None


def program_counts(since: dict[str, int] | None = None) -> dict[str, int]:
    """This process's program-cache traffic: solves `loaded` from the cache folder, `exported`
    into it, and `uncached` (cache off, or a program that cannot be keyed or exported); less
    the counts `since` (an earlier `program_counts()`), if given."""
    return {k: v - (since or {}).get(k, 0) for k, v in _COUNTS.items()}


class _Unkeyable(Exception):
    pass


def _name(x) -> str:
    module = getattr(x, "__module__", None) or ""
    if module.split(".")[0] not in _KEYED_MODULES:
        raise _Unkeyable(f"{module}.{getattr(x, '__qualname__', x)}")
    return f"{module}.{x.__qualname__}"


def _describe(x, depth: int = 0) -> str:
    """`x` (a static part of a program's arguments) by value, the same in every process."""
    if depth > 64:
        raise _Unkeyable("too deep")
    d = depth + 1
    if x is None or isinstance(x, (bool, int, float, complex, str, bytes)):
        return f"{type(x).__name__}:{x!r}"
    if isinstance(x, (tuple, list)):
        return f"{type(x).__name__}(" + ",".join(_describe(y, d) for y in x) + ")"
    if isinstance(x, dict):
        return (
            "dict(" + ",".join(f"{_describe(k, d)}:{_describe(v, d)}" for k, v in x.items()) + ")"
        )
    if isinstance(x, (np.ndarray, np.generic)):
        digest = hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
        return f"np:{x.dtype}{x.shape}:{digest}"
    if isinstance(x, type):
        return _name(x)
    if isinstance(x, jax.tree_util.PyTreeDef):
        return _describe_treedef(x, d)
    if isinstance(x, functools.partial):
        return f"partial({_describe(x.func, d)},{_describe(x.args, d)},{_describe(x.keywords, d)})"
    if isinstance(x, types.MethodType):
        return f"method({_describe(x.__func__, d)},{_describe(x.__self__, d)})"
    if isinstance(x, types.FunctionType):
        if "<locals>" not in x.__qualname__ and "<lambda>" not in x.__qualname__:
            return _name(x)
        code = x.__code__
        cells = ",".join(_describe(c.cell_contents, d) for c in x.__closure__ or ())
        return (f"local({_name(x)},{hashlib.sha256(code.co_code).hexdigest()},"
                f"{_describe(code.co_consts, d)},{_describe(code.co_names, d)},{cells})")  # fmt: skip
    if callable(x) and hasattr(x, "__qualname__"):  # a builtin, a jitted or wrapped function
        if "<locals>" in x.__qualname__ or "<lambda>" in x.__qualname__:
            raise _Unkeyable(x.__qualname__)
        return _name(x)
    fields = getattr(x, "__dict__", None)
    if fields is None:  # an opaque object of a keyed module (e.g. a dtype): its repr
        r = repr(x)
        if " at 0x" in r:
            raise _Unkeyable(r)
        return f"{_name(type(x))}{r}"
    items = ",".join(f"{k}={_describe(v, d)}" for k, v in sorted(fields.items()))
    return f"{_name(type(x))}{{{items}}}"


def _describe_treedef(td, depth: int = 0) -> str:
    node = td.node_data()
    kids = ",".join(_describe_treedef(c, depth + 1) for c in td.children())
    if node is None:
        return "*" if td.num_leaves == 1 and not td.children() else f"leaf{td.num_nodes}"
    kind, aux = node
    return f"{_name(kind)}[{_describe(aux, depth + 1)}]({kids})"


@functools.cache
def _environment() -> str:
    """pendax's sources and the versions, backend and flags a program depends on."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    versions = []
    for dist in ("jax", "jaxlib", "diffrax", "equinox", "lineax", "optimistix"):
        try:
            versions.append(f"{dist}={version(dist)}")
        except PackageNotFoundError:
            versions.append(f"{dist}=?")
    flags = f"{jax.default_backend()},x64={jax.config.jax_enable_x64},py={sys.version_info[:2]}"
    return f"{h.hexdigest()}|{','.join(versions)}|{flags}"


def _key(fun: Callable, args: tuple) -> tuple[str, list, Any, Any]:
    dyn, static = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree.flatten(dyn)
    parts = [
        _environment(),
        _name(fun),
        _describe_treedef(treedef),
        ",".join(f"{x.dtype}{tuple(x.shape)}" for x in leaves),
        _describe_treedef(jax.tree.structure(static)),
        _describe(jax.tree.leaves(static)),
    ]
    return hashlib.sha256("|".join(parts).encode()).hexdigest(), leaves, treedef, static


@contextlib.contextmanager
def _runtime_checks_as_nan():
    """Trace `eqx.error_if` checks as NaN outputs instead of host callbacks, which
    `jax.export` cannot serialize. The only checks in pendax's solves are diffrax's checks of
    the save times and of dt0's sign (traced inputs there), which `simulate` has made before
    the solve, and a user weight N's check, which `simulate` keeps out of the cache."""
    mode = _eqx_errors.EQX_ON_ERROR
    _eqx_errors.EQX_ON_ERROR = "nan"
    try:
        yield
    finally:
        _eqx_errors.EQX_ON_ERROR = mode


def _export(fun: Callable, leaves: list, treedef, static, path: Path):
    def flat(*xs):
        return fun(*eqx.combine(jax.tree.unflatten(treedef, list(xs)), static))

    specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
    # JAX's trace caches hold `eqx.error_if`'s checks as traced before: emptied first so that
    # this trace makes them anew (as NaNs), and after so that no later trace reuses those
    jax.clear_caches()
    try:
        with _runtime_checks_as_nan():
            exported = jax.export.export(jax.jit(flat))(*specs)
        blob = exported.serialize()
    finally:
        jax.clear_caches()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(blob)
    os.replace(tmp, path)
    return exported


@functools.cache
def _plain(fun: Callable) -> Callable:
    return eqx.filter_jit(fun)


def _uncached(fun: Callable, args: tuple):
    _COUNTS["uncached"] += 1
    return _plain(fun)(*args)


def cached_program(fun: Callable, *args, cache: bool = True):
    """`eqx.filter_jit(fun)(*args)`, through the program cache where it is on (module
    docstring): the call of a program exported by an earlier process is loaded, a new one is
    exported for later processes (which empties JAX's in-memory trace caches: this process's
    other programs trace again, and compile from XLA's cache). `fun` is a module-level
    function of pendax whose outputs are tuples, lists and dicts of arrays; `cache=False`
    runs it plainly."""
    folder = _STATE["programs"]
    if folder is None or not cache or _eqx_errors is None:
        return _uncached(fun, args)
    try:
        key, leaves, treedef, static = _key(fun, args)
    except _Unkeyable:
        return _uncached(fun, args)
    with _LOCK:  # one thread loads or exports a program; the others wait for it
        call = _CALLS.get(key) or _load_or_export(fun, leaves, treedef, static, folder, key)
    if call is None:
        return _uncached(fun, args)
    return call(*map(_committed, leaves))


def _load_or_export(fun, leaves, treedef, static, folder: Path, key: str):
    """The call of the program `key`, loaded from `folder` or exported into it (None where it
    cannot be exported)."""
    if key in _UNEXPORTABLE:
        return None
    path = folder / f"{key}.jaxexport"
    exported = None
    if path.exists():
        try:
            exported = jax.export.deserialize(bytearray(path.read_bytes()))
            _COUNTS["loaded"] += 1
        except Exception:  # a damaged or foreign file: export it again
            exported = None
    if exported is None:
        try:
            exported = _export(fun, leaves, treedef, static, path)
        except Exception:  # e.g. a host callback (a progress meter): not cached
            _UNEXPORTABLE.add(key)
            return None
        _COUNTS["exported"] += 1
    call = _CALLS[key] = jax.jit(exported.call)
    return call


def _committed(x):
    """`x` committed to its device: `jax.jit` of an exported call compiles apart for committed
    and uncommitted arguments (the tuner's first call and its later ones: 25 s each)."""
    x = jnp.asarray(x)
    return jax.device_put(x, next(iter(x.devices())))
