"""Compiler options chosen per backend, and when a program may carry them.

XLA's CPU backend vectorizes float32 8 lanes wide unless asked for more. On an AVX-512
CPU the spline sum (closed-form arithmetic on `(points, nodes)` pairs) ran 1.1-1.2x
faster 16 lanes wide (`flowjax bench --suite spline`), while gather-bound work (lattices,
vortex tables) and the reverse pass of `advect` ran slower. So only `flowjax.sample` asks
for it, at top level, and only for fields whose every part is arithmetic-bound
(`AbstractField._arithmetic_bound`). A CPU without 512-bit vectors uses its widest;
other backends never see the option.
"""

import jax

from .._misc import top_level

WIDE_VECTORS = {"xla_cpu_prefer_vector_width": 512}


def wide_vectors_pay(arithmetic_bound: bool) -> bool:
    """Whether a top-level program of arithmetic-bound work should be compiled with
    `WIDE_VECTORS` (on the CPU, outside every trace)."""
    return arithmetic_bound and jax.default_backend() == "cpu" and top_level()
