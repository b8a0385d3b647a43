"""Test configuration: float64 (through `import pendax`) and strict dtype promotion, as in
diffrax's own tests, so that no implicit promotion hides in pendax."""

import gc
import importlib.util
import os
import shutil
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")

# One compilation cache per test session, shared by the xdist workers, the CLI subprocesses
# and the notebook kernels (they inherit the environment): a program the suite runs in several
# processes compiles once. Fresh (a temporary folder, removed at the end) unless
# PENDAX_SUITE_CACHE names a folder, as `make test` and `make test-fast` do (.cache/suite-xla,
# kept between runs: a program whose code did not change is loaded, not compiled again; XLA's
# key is the program itself, pendax's exported solves are keyed by pendax's sources).
_OWN_CACHE = "PENDAX_SUITE_CACHE" not in os.environ
if _OWN_CACHE:  # the first process of the session (the xdist controller, or the only one)
    os.environ["PENDAX_SUITE_CACHE"] = tempfile.mkdtemp(prefix="pendax-suite-xla-")
os.makedirs(os.environ["PENDAX_SUITE_CACHE"], exist_ok=True)
# bounded: JAX drops the least recently used programs beyond 4 GiB (its eviction needs
# `filelock`, a test dependency; without it JAX would turn the cache off)
if importlib.util.find_spec("filelock") is not None:
    os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(4 << 30))
os.environ["PENDAX_CACHE_DIR"] = os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[
    "PENDAX_SUITE_CACHE"
]
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
os.environ.pop("PENDAX_NO_CACHE", None)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from helpers import random_pendulum  # noqa: E402,F401  (kept importable from conftest)

import pendax  # noqa: E402,F401  (enables x64)
from pendax import _cache  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["PENDAX_SUITE_CACHE"], ignore_errors=True)


def _map_limit() -> int | None:
    try:
        return int(open("/proc/sys/vm/max_map_count").read())
    except (OSError, ValueError):
        return None


_MAP_LIMIT = _map_limit()


@pytest.fixture(autouse=True)
def _bounded_memory_maps():
    """Drop JAX's compiled programs when this process holds half of Linux's memory maps.

    Every XLA:CPU executable keeps a dozen or more mappings, and jit caches keep every
    executable: one xdist worker running half the suite reached the kernel's limit
    (`vm.max_map_count`, 65,530 by default), where LLVM's next allocation for code fails and
    aborts the worker (SIGABRT inside `backend_compile_and_load`, a different test each run).
    107 tests of one process held 14,700 maps. Clearing re-traces later programs; their
    compilation comes back from the suite's persistent cache."""
    yield
    if _MAP_LIMIT is not None:
        with open("/proc/self/maps", "rb") as f:
            held = sum(1 for _ in f)
        if held > _MAP_LIMIT // 2:
            jax.clear_caches()
            gc.collect()


@pytest.fixture(autouse=True)
def _no_program_cache_left_on():
    """A test that runs the CLI in this process (`pendax._cli.main`) turns the program cache
    on (`enable_compilation_cache`); later tests of the worker get it off again, so that a
    solve traced under a test's monkeypatch is never exported for other processes."""
    yield
    _cache._STATE["programs"] = None


@pytest.fixture
def rng():
    return np.random.default_rng(20150801)


assert jax.config.jax_enable_x64
