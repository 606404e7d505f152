"""Compiler options chosen per backend, and where they reach.

XLA's CPU backend vectorizes float32 8 lanes wide unless asked for more. On the AVX-512
CPU of the benchmarks (AMD EPYC, 2 cores), each program compiled both ways in one
process and timed interleaved (`experiments/bench_vector_width.py`, the `flowjax bench`
scenes), 16 lanes took: the spline sum 0.68-0.72 of the time, 60 RK4 frames of 10,000
particles through the spline flows 0.71-0.76 and their gradient 0.91-0.92, in every run;
the gather-bound work (lattice lookups, culled vortices, preview frames) 0.80-0.99 while
the host was idle, 0.92-1.16 while it was busy (the spline sum itself twice as slow). The
closed-form fields gain a third; the gathers lose at most a sixth, and only sometimes.

A compiler option given to one `jit` reaches only the program that `jit` compiles: not a
user's own `jit`, `vmap` or `grad` around a call into flowjax, which is where notebooks
and fits call it. So when flowjax is imported before JAX has started a backend, it asks
for the wide vectors process-wide, through `XLA_FLAGS` (`prefer_wide_vectors`), and
every program of the process gets them, the user's included. It leaves `XLA_FLAGS`
alone where it already sets `--xla_cpu_prefer_vector_width` (the user's choice) or
where `FLOWJAX_WIDE_VECTORS=0` (then flowjax never asks for them). Where a backend had
started first (the flag can no longer reach XLA), `flowjax.sample` falls back to asking
for them per call, at top level, for fields whose every part is closed-form arithmetic
(`AbstractField._arithmetic_bound`, `wide_vectors_pay`). A CPU without 512-bit vectors
uses its widest; other backends never read the flag. The values are those of 8 lanes to
within the rounding of a sum's order.
"""

import os

import jax

from .._misc import top_level

WIDE_VECTORS = {"xla_cpu_prefer_vector_width": 512}
_FLAG = "--xla_cpu_prefer_vector_width"
_OPT_OUT = "FLOWJAX_WIDE_VECTORS"

# Whether every program of the process gets the wide vectors (the flag in `XLA_FLAGS`),
# and whether `flowjax.sample` should ask for them per call instead (a backend started
# before flowjax was imported, so the flag came too late).
_process_wide = False
_per_call = False


def _backends_started() -> bool:
    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # pragma: no cover - depends on the JAX version
        return True  # the safe answer: the per-call option still applies
    return bool(backends_are_initialized())


def prefer_wide_vectors() -> None:
    """Ask XLA for 16 float32 lanes on the CPU for every program of this process, or
    failing that for `flowjax.sample`'s own programs (see the module docstring)."""
    global _process_wide, _per_call
    flags = os.environ.get("XLA_FLAGS", "")
    choice = os.environ.get(_OPT_OUT, "1").strip().lower()
    if choice not in ("0", "false", "no", "off", "1", "true", "yes", "on"):
        raise ValueError(f"flowjax: {_OPT_OUT} must be 1 or 0, got {os.environ[_OPT_OUT]!r}.")
    if _FLAG in flags:  # the user's choice (or ours, inherited by a child process)
        _process_wide, _per_call = f"{_FLAG}=512" in flags.split(), False
    elif choice in ("0", "false", "no", "off"):
        _process_wide, _per_call = False, False
    elif _backends_started():
        _process_wide, _per_call = False, True
    else:
        os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}=512".strip()
        _process_wide, _per_call = True, False


def wide_vectors_pay(arithmetic_bound: bool) -> bool:
    """Whether a top-level program of arithmetic-bound work should be compiled with
    `WIDE_VECTORS` of its own: on the CPU, outside every trace, where the process-wide
    flag came too late."""
    return arithmetic_bound and _per_call and jax.default_backend() == "cpu" and top_level()


# On import: `flowjax/__init__.py` imports this module before anything that could start
# a backend (see the docstring).
prefer_wide_vectors()
