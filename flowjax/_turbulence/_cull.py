"""Spatial culling of compactly supported vortices through a uniform hash grid.

A vortex blob is exactly zero farther than its radius from its centre (Gates 1994,
section 4.5; see `VortexBlob`), so a point only needs the vortices whose centres lie
within the largest radius of it. The vortices are binned by the cell of their centre in
a uniform grid of cell size `h >= max radius`; a point then sums the vortices of the
3 x 3 x 3 cells around its own. The grid is stored as a hash table of `table_size`
buckets with `cell_capacity` slots each, so every shape is static (it works inside
`jit`, `scan` and `grad`, and never retraces as vortices move). A vortex is counted only
in the cell it belongs to (its stored cell is compared with the queried one), so hash
collisions cost time but never change the result. Vortices that do not fit in their
bucket are counted; up to `SPILL` of them are summed at every point besides the culled
sum, and beyond that the whole batch is evaluated exactly by the dense sum instead: the
result is never silently wrong.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

# The cell is a hair larger than the largest radius, so that a point strictly inside a
# support sphere is less than one cell from the centre even after the rounding of
# `x / h`: its cell and the vortex's then differ by at most one along each axis.
CELL_MARGIN = 1.0 + 1e-4
# Cell coordinates are clipped so that the hash's integer arithmetic never overflows;
# points farther than this many cells from the origin share border cells (which only
# adds candidates, never removes one).
_MAX_CELL = 1 << 20
_PRIMES = np.array([73856093, 19349663, 83492791], dtype=np.uint32)
_NEIGHBOURS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), axis=-1).reshape(27, 3)
# Points evaluated together: 128 points' candidate buckets stay in cache (4x faster than
# 1024 on a 2-core CPU).
POINT_CHUNK = 128


def default_table_size(capacity: int) -> int:
    """Buckets of the hash table: a power of two of at least four per vortex slot, so that
    distinct cells rarely share a bucket."""
    return max(64, 1 << int(np.ceil(np.log2(4 * capacity))))


def _hash(cells: Int[Array, "... 3"], table_size: int) -> Int[Array, "..."]:
    c = cells.astype(jnp.uint32) * jnp.asarray(_PRIMES)
    h = c[..., 0] ^ c[..., 1] ^ c[..., 2]
    return (h & jnp.uint32(table_size - 1)).astype(jnp.int32)


def _cells(x: Float[Array, "... 3"], h: Float[Array, ""]) -> Int[Array, "... 3"]:
    return jnp.clip(jnp.floor(x / h), -_MAX_CELL, _MAX_CELL).astype(jnp.int32)


# Vortices that do not fit in their bucket, up to this many, are summed at every point
# besides the culled sum (still exact); only beyond it is the whole batch dense.
SPILL = 32


class VortexGrid(eqx.Module):
    """The hash grid of one set of vortices (internal; built by `build_grid`)."""

    cell: Float[Array, ""]
    table: Int[Array, "T K"]
    vortex_cells: Int[Array, "c 3"]
    overflow: Int[Array, ""]
    spill: Int[Array, " S"]


def build_grid(
    position: Float[Array, "c 3"],
    radius: Float[Array, " c"],
    active: Array,
    cell_capacity: int,
    table_size: int,
) -> VortexGrid:
    """Bin the `active` vortices by the cell of their centre (sorting, no loops)."""
    c = position.shape[0]
    position = jax.lax.stop_gradient(position)
    rmax = jnp.max(jnp.where(active, jax.lax.stop_gradient(radius), 0.0))
    cell = jnp.maximum(rmax * CELL_MARGIN, jnp.finfo(position.dtype).tiny)
    cells = _cells(position, cell)
    bucket = jnp.where(active, _hash(cells, table_size), table_size)
    order = jnp.argsort(bucket, stable=True)
    sorted_bucket = bucket[order]
    start = jnp.searchsorted(sorted_bucket, sorted_bucket, side="left")
    rank = jnp.arange(c) - start
    used = sorted_bucket < table_size
    fits = used & (rank < cell_capacity)
    table = jnp.full((table_size, cell_capacity), c, jnp.int32)
    table = table.at[jnp.where(fits, sorted_bucket, table_size), jnp.where(fits, rank, 0)].set(
        order.astype(jnp.int32), mode="drop"
    )
    # Empty slots point at index `c`: an inert row appended to the vortices.
    spilled = used & ~fits
    overflow = jnp.sum(spilled, dtype=jnp.int32)
    (where,) = jnp.nonzero(spilled, size=SPILL, fill_value=c)
    spill = jnp.where(where < c, order[jnp.minimum(where, c - 1)], c).astype(jnp.int32)
    return VortexGrid(cell, table, cells, overflow, spill)


def _blob_sum(x, px, py, pz, ax, ay, az, inv_r2, w):
    # `sum_j w_j (a_j x r_j) phi(|r_j|^2 / R_j^2)`, `r_j = x - p_j`, over the last axis of
    # the vortex arrays (broadcast against the points `x` of shape (n, 3)), component by
    # component so that no axis of size 3 is minor (that layout vectorizes on CPU).
    rx = x[:, 0:1] - px
    ry = x[:, 1:2] - py
    rz = x[:, 2:3] - pz
    phi = w * jnp.maximum(1.0 - (rx * rx + ry * ry + rz * rz) * inv_r2, 0.0) ** 3
    return jnp.stack(
        [
            jnp.sum(phi * (ay * rz - az * ry), axis=-1),
            jnp.sum(phi * (az * rx - ax * rz), axis=-1),
            jnp.sum(phi * (ax * ry - ay * rx), axis=-1),
        ],
        axis=-1,
    )


def _cell_key(cells: Int[Array, "... 3"]) -> Int[Array, "..."]:
    # The cell's coordinates modulo 256, packed in 24 bits (exact as a float32). Two
    # cells with one key are 256 cells apart or more, and a vortex there contributes
    # exactly zero, so a key match never adds a wrong term; the 27 cells around a point
    # have distinct keys, so no vortex is counted twice.
    m = cells & 255
    return m[..., 0] | (m[..., 1] << 8) | (m[..., 2] << 16)


def _culled_chunk(grid: VortexGrid, x, buckets):
    table_size, k = grid.table.shape
    cells = _cells(x, grid.cell)
    near = cells[:, None, :] + jnp.asarray(_NEIGHBOURS, jnp.int32)  # (n, 27, 3)
    # One gather of whole buckets (contiguous rows), not one per candidate vortex.
    g = buckets[_hash(near, table_size)]  # (n, 27, 9, K)
    n = x.shape[0]
    cols = [g[:, :, i, :] for i in range(9)]
    same = cols[8] == _cell_key(near).astype(buckets.dtype)[:, :, None]
    w = jnp.where(same, cols[7], 0.0)
    cols = [c.reshape(n, 27 * k) for c in cols[:7]]
    return _blob_sum(x, *cols, w.reshape(n, 27 * k))


def map_chunks(fn, points: Float[Array, "n 3"], chunk: int) -> Float[Array, "n 3"]:
    """`fn` over `points` in chunks of `chunk` (a `lax.map`; the last chunk is padded with
    copies of the first point, which are cut off again)."""
    n = points.shape[0]
    if n <= chunk:
        return fn(points)
    pad = (-n) % chunk
    padded = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))])
    return jax.lax.map(fn, padded.reshape(-1, chunk, 3)).reshape(-1, 3)[:n]


def dense_velocities(points, position, axis, radius, weight) -> Float[Array, "n 3"]:
    """Every vortex at every point (the reference the culled sum equals), in chunks of
    points so that memory stays bounded."""
    cols = (*position.T, *axis.T, 1.0 / (radius * radius), weight)
    chunk = max(8, min(1024, (1 << 18) // max(1, position.shape[0])))
    return map_chunks(lambda x: _blob_sum(x, *cols), points, chunk)


def culled_velocities(
    points: Float[Array, "n 3"],
    position: Float[Array, "c 3"],
    axis: Float[Array, "c 3"],
    radius: Float[Array, " c"],
    weight: Float[Array, " c"],
    *,
    cell_capacity: int,
    table_size: int,
    active: Array | None = None,
) -> tuple[Float[Array, "n 3"], Int[Array, ""]]:
    """The sum of vortex blobs at many points, culled through a hash grid.

    `radius` must be positive for every slot and `weight` zero for slots that are not
    `active` (default: the slots of nonzero weight; pass the alive mask so that the
    gradient with respect to a zero strength is kept). Returns the velocities and the
    number of vortices that did not fit in their bucket; when that is nonzero, the
    velocities are still exact: up to `SPILL` such vortices are summed at every point
    besides the culled sum, and beyond that the whole batch is the dense sum (slower).
    """
    if active is None:
        active = weight != 0
    grid = build_grid(position, radius, active, cell_capacity, table_size)
    # The vortices' attributes packed in rows (with their cell keys, exact as floats),
    # plus one inert row for the empty slots: zero weight, unit radius, a key (0.5) that
    # matches no cell.
    dtype = position.dtype
    packed = jnp.concatenate(
        [
            position,
            axis,
            (1.0 / (radius * radius))[:, None],
            weight[:, None],
            _cell_key(grid.vortex_cells).astype(dtype)[:, None],
        ],
        axis=1,
    )
    inert = jnp.concatenate([jnp.zeros(6), jnp.ones(1), jnp.zeros(1), jnp.full(1, 0.5)])
    packed = jnp.concatenate([packed, inert[None].astype(dtype)])

    # Bucket by bucket, attribute-major: shape (table_size, 9, cell_capacity).
    buckets = jnp.swapaxes(packed[grid.table], 1, 2)

    # The vortices that did not fit (up to SPILL), summed at every point as well.
    spill = packed[grid.spill]
    spill_cols = [spill[:, i] for i in range(8)]

    def chunk(p):
        return _culled_chunk(grid, p, buckets) + _blob_sum(p, *spill_cols)

    def culled(points):
        return map_chunks(chunk, points, POINT_CHUNK)

    def dense(points):
        return dense_velocities(points, position, axis, radius, weight)

    out = jax.lax.cond(grid.overflow > SPILL, dense, culled, points)
    return out, grid.overflow
