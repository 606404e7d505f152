"""Evaluating many points in chunks, with chunk sizes chosen per backend.

A CPU kernel wants chunks whose temporaries stay in cache (a few thousand points: the
sizes below were measured on a 2-core CPU); a GPU wants as many points at once as memory
allows, since a chunked `lax.map` is a sequential loop there. `chunk_size` gives the CPU
figure on the CPU and a large one elsewhere; `map_chunks` runs a kernel over the chunks.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

# Points per chunk on other backends than the CPU: enough to fill a GPU, with the
# temporaries of one chunk still bounded (a `(chunk, q)` float32 array of 416 nodes is
# 109 MB at this size).
ACCELERATOR_CHUNK = 1 << 16


def chunk_size(cpu: int) -> int:
    """The chunk of points for a kernel measured best at `cpu` points on the CPU: that on
    the CPU, `ACCELERATOR_CHUNK` (or `cpu`, if larger) on any other backend. Decided at
    trace time, from the default backend."""
    if jax.default_backend() == "cpu":
        return cpu
    return max(cpu, ACCELERATOR_CHUNK)


def map_chunks(fn, points: Float[Array, "n 3"], chunk: int) -> Float[Array, "n 3"]:
    """`fn` over `points` in chunks of `chunk` (a `lax.map`, so memory stays bounded; the
    last chunk is padded with copies of the first point, finite so that no NaN enters a
    gradient, which are cut off again)."""
    n = points.shape[0]
    if n <= chunk:
        return fn(points)
    pad = (-n) % chunk
    padded = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))])
    return jax.lax.map(fn, padded.reshape(-1, chunk, 3)).reshape(-1, 3)[:n]
