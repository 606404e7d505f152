"""Shared fixtures: fresh PRNG keys, float64 for one test, and the hypothesis profiles."""

import atexit
import contextlib
import os
import shutil
import tempfile
import warnings

import hypothesis
import jax
import jax.experimental
import jax.random as jr
import pytest

# When a property test fails, hypothesis's pytest plugin imports its patch writer, which
# imports libcst, which subclasses the deprecated `mypy_extensions.TypedDict`. Under
# `filterwarnings = ["error"]` that DeprecationWarning turns every hypothesis failure into
# an INTERNALERROR that hides the falsifying example. Import it once here, ignoring just
# that warning, so the later import is a no-op.
with warnings.catch_warnings():
    warnings.filterwarnings(
        "ignore", message="mypy_extensions.TypedDict is deprecated", category=DeprecationWarning
    )
    try:
        import hypothesis.extra._patching  # noqa: F401
    except ImportError:  # libcst is not installed: nothing to import, nothing to warn
        pass

# Keep property tests cheap on small CI machines (2 cores): few examples, no per-example
# deadline (the first example of each test pays for jit compilation). Function-scoped
# fixtures (`x64`, `getkey`) are set up once per test, not once per example, which is
# exactly what these tests want, so that health check is off.
hypothesis.settings.register_profile(
    "ci",
    max_examples=20,
    deadline=None,
    suppress_health_check=[hypothesis.HealthCheck.function_scoped_fixture],
)
hypothesis.settings.register_profile(
    "dev",
    max_examples=200,
    deadline=None,
    suppress_health_check=[hypothesis.HealthCheck.function_scoped_fixture],
)
hypothesis.settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# Compile mode. The default suite compiles some five thousand small programs that each run
# once or twice, so XLA's backend compiler is most of its time. It compiles them with XLA's
# cheap settings (no LLVM optimization pipeline, no expensive passes, the older CPU fusion
# emitters), which change neither the operations nor their floating-point semantics: the
# checks are of the numerics, not of the machine code (a check that passed only with the
# optimized code would be a bug in the code, as the rasterizer's exact depth comparison
# was). `FLOWJAX_TEST_COMPILE=default` compiles as users' programs are compiled; CI runs
# the main job (`flowjax demo`) that way. Set before JAX starts its CPU backend.
FAST_XLA_FLAGS = (
    "--xla_backend_optimization_level=0",
    "--xla_llvm_disable_expensive_passes=true",
    "--xla_cpu_use_fusion_emitters=false",
)
COMPILE_MODE = os.environ.setdefault("FLOWJAX_TEST_COMPILE", "fast")
if COMPILE_MODE not in ("fast", "default"):
    raise ValueError(f"FLOWJAX_TEST_COMPILE must be 'fast' or 'default', got {COMPILE_MODE!r}")
if COMPILE_MODE == "fast":
    os.environ["XLA_FLAGS"] = " ".join((os.environ.get("XLA_FLAGS", ""), *FAST_XLA_FLAGS)).strip()


def pytest_report_header(config):
    return f"flowjax: XLA compile mode {COMPILE_MODE!r} (FLOWJAX_TEST_COMPILE)"


# The command line keeps compiled programs in a per-user folder (flowjax/_compilation.py).
# The tests use one of their own, fresh for each run and shared by the xdist workers (they
# inherit this process's environment): nothing is written to the user's cache, and the
# many runs of the same example scene compile once.
if "FLOWJAX_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="flowjax-test-cache-")
    os.environ["FLOWJAX_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)


@pytest.fixture
def getkey():
    """A function returning a fresh `jax.random` key on each call (deterministic per test)."""
    key = jr.PRNGKey(5678)

    def _getkey():
        nonlocal key
        key, subkey = jr.split(key)
        return subkey

    return _getkey


def _x64_context():
    # `jax.experimental.enable_x64` was removed in recent JAX; `jax.enable_x64` is the
    # thread-local config context manager that replaced it.
    experimental = getattr(jax.experimental, "enable_x64", None)
    if experimental is not None:
        return experimental()
    if callable(getattr(jax, "enable_x64", None)):
        return jax.enable_x64(True)
    return _x64_by_config()


@contextlib.contextmanager
def _x64_by_config():
    previous = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)


@pytest.fixture
def x64():
    """Enable float64 for the duration of one test, restoring the previous setting after.

    Build fields *inside* the test (after this fixture is active), so their parameters
    are float64 too.
    """
    with _x64_context():
        yield


# Every jitted program keeps its machine code mapped until JAX's caches let it go, and
# the kernel limits a process's memory mappings (`vm.max_map_count`, 65530 by default):
# a whole suite's programs in one process ran into it, and XLA then crashed while
# compiling. Clearing the caches after every module cost the suite a third of its compile
# time (the small programs of eager operations were compiled again in every module), so
# they are cleared only when a worker's mappings pass half the limit.
_MAPS = "/proc/self/maps"
_MAX_MAPS = "/proc/sys/vm/max_map_count"


def _mapping_budget() -> int | None:
    try:
        with open(_MAX_MAPS) as f:
            return int(f.read()) // 2
    except (OSError, ValueError):  # not Linux: no such limit to stay under
        return None


_BUDGET = _mapping_budget()


def _mappings() -> int:
    with open(_MAPS, "rb") as f:
        return sum(1 for _ in f)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    yield
    if _BUDGET is not None and _mappings() > _BUDGET:
        jax.clear_caches()
