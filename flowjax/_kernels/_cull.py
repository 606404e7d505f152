"""Spatial culling of compactly supported vortices through a table of overlapped cells.

A vortex blob is exactly zero farther than its radius from its centre (Gates 1994,
section 4.5; see `VortexBlob`), so a point only needs the vortices whose support sphere
reaches it. Space is cut into uniform cells of side `h = max radius / s` (`s` cells per
largest radius, static). Every vortex is listed in each cell that its support sphere
overlaps (an exact sphere-box test with a small conservative margin), and the listing is
ordered by cell, so a cell's vortices lie next to each other together with their
attributes. The listing is counted, not sorted (`_list_entries`): the vortices are
sorted by the cell where their stencil starts (one key per vortex, not per pair), and
because both numberings of the cells (in a box, or hashed) are linear in the cell's
coordinates, the pairs of one stencil offset that share a bucket all come from one such
group, so a running count per bucket over the stencil's offsets gives every pair its
slot. A point then reads, from each attribute's column of the table, ONE contiguous
window of entries starting at its own cell's first entry and sums those vortices: no
neighbour cells, no indirection, and the cost per point is set by the vortices listed
in its cell, whatever the number of vortices far away.

Cells are found through a table of `table_size` buckets, so every shape is static (it
works inside `jit`, `scan` and `grad`, and never retraces as vortices move), and the
grid is unbounded. When the box of cells the vortices overlap has at most `table_size`
cells (the usual case), each cell is numbered inside that box: one cell per bucket, so a
bucket lists exactly the vortices of its cell. Otherwise (vortices spread far apart) the
cells are hashed into the buckets by a linear hash (`_linear_multipliers`). Each entry
stores a key of its cell, so a point skips the entries of other cells that share its
bucket: collisions cost slots, never correctness. Vortices that do not fit in some cell
they overlap (more than `cell_capacity` entries in its bucket) are taken out of the
table and, up to `SPILL` of them, summed at every point besides the culled sum; beyond
that the whole batch is evaluated exactly by the dense sum instead: the result is never
silently wrong.

`cell_capacity` is set by the most crowded cell, but most cells list fewer vortices, and
many points have none near them. So the points are grouped, before they are summed, by
the window their bucket needs (`window_widths`: the capacity and shorter ones, from 16
entries up): a stable counting sort of the points by window, the points of empty buckets
left out (their sum is exactly zero). Each chunk of grouped points reads the window of
its most crowded point, and the values go back to the points' order. The result is the
same sum whichever chunk a point lands in: a longer window only adds entries of other
cells, which contribute exactly zero.
"""

import functools as ft

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._misc import filter_jit
from ._chunks import chunk_size, map_chunks

# The cells are a hair larger than `max radius / s`, so that a support sphere spans at
# most `2 s + 1` cells along each axis even after rounding: the stencil of candidate cells
# of a vortex has a static size.
CELL_MARGIN = 1.0 + 1e-4
# Cell coordinates are clipped so that the hash's integer arithmetic never overflows;
# points and vortices farther than this many cells from the origin share border cells
# (which only adds candidates: a candidate cell at the clip is listed untested).
_MAX_CELL = 1 << 20
# Points evaluated together on the CPU: 2048 points' windows stay in cache (on a 2-core
# CPU, 512 to 16384 measured the same to within the noise; with rows of attributes, 512
# or 8192 were 1.5x slower). Other backends take larger chunks (`chunk_size`).
POINT_CHUNK = 2048
# Vortices that do not fit in the table, up to this many, are summed at every point
# besides the culled sum (still exact); only beyond it is the whole batch dense.
SPILL = 32
# Attributes per table entry: position (3), weight * axis (3), 1 / radius^2, cell key.
_ROW = 8


def default_cells_per_radius(capacity: int) -> int:
    """Cells per largest radius: 2 (a stencil of 5^3 candidate cells per vortex, about
    half the entries per cell of 1 cell per radius for dense populations) up to 512
    slots, 1 (3^3) beyond: there the build of 125 candidates per vortex costs more than
    the shorter windows save (100,000 points filling a box at the density of 256
    vortices of radius 0.1-0.25 per unit volume, `sample` with 2 cells against 1 per
    radius: 1.05x the time at 512 slots, 1.23x at 1,024, 1.62x at 2,048, measured)."""
    return 2 if capacity <= 512 else 1


def _pair_bits(capacity: int, s: int) -> int:
    return max(1, int(np.ceil(np.log2(capacity * (2 * s + 1) ** 3))))


# The largest table (the hash's bucket index is an int32).
MAX_TABLE_SIZE = 1 << 30


def packed_table_size(capacity: int, s: int) -> int:
    """The largest table whose bucket index and (vortex, stencil cell) pair index share
    one 32-bit integer: the cap of `default_table_size` (the build sorted that key
    once; counted now, it took the same time from 4,096 to 262,144 buckets for 4,096
    vortices, measured, so the cap keeps the tables, and their compiled programs, as
    they were)."""
    return 1 << (31 - _pair_bits(capacity, s))


def default_table_size(capacity: int, s: int | None = None) -> int:
    """Buckets of the hash table: a power of two of at least twice the candidate pairs
    (so that distinct cells rarely share a bucket: with a quarter as many, two crowded
    cells of 256 vortices shared one and filled 40 slots where 30 sufficed, measured),
    at least 1024; capped at the packed-key size while that holds at least an eighth of
    the candidate pairs (most candidates miss their sphere: 4,096 vortices filled at
    most 18 slots of a table of 16,384 buckets for 110,592 candidates)."""
    s = default_cells_per_radius(capacity) if s is None else s
    pairs = capacity * (2 * s + 1) ** 3
    want = min(MAX_TABLE_SIZE, max(1024, 1 << int(np.ceil(np.log2(max(1, 2 * pairs))))))
    packed = packed_table_size(capacity, s)
    return min(want, packed) if packed >= pairs // 8 else want


def _linear_multipliers(size: int) -> np.ndarray:
    # `(1, e, e^2)`, `e` the odd integer nearest the cube root of `size`: the hash of a
    # cell is linear in its coordinates, and the cells of any cube of 0.7 e cells on a
    # side have distinct buckets (tested; 14 cells for 4,096 buckets, 25 for 16,384, 98
    # for 2^20, measured), so the cells of one neighbourhood never collide.
    e = int(round(size ** (1.0 / 3.0))) | 1
    return np.array([1, e, e * e], np.uint32)


def _hash(cells: Int[Array, "... 3"], table_size: int) -> Int[Array, "..."]:
    k = cells.astype(jnp.uint32) * jnp.asarray(_linear_multipliers(table_size))
    return ((k[..., 0] + k[..., 1] + k[..., 2]) & jnp.uint32(table_size - 1)).astype(jnp.int32)


# The most cells along an axis of a box of cells indexed directly (`_cell_box`).
_MAX_BOX_EXTENT = 1 << 10


def _cell_box(lo, active, s: int, size: int, xp=jnp):
    """The box of cells that the active vortices' stencils span (`lo` the first cell of
    each stencil), its extent, and whether its cells fit in a table of `size` buckets:
    then the cells are numbered directly inside the box (no two cells share a bucket,
    so a bucket lists exactly the vortices of its cell), else hashed."""
    far = _MAX_CELL
    first = xp.min(xp.where(active[:, None], lo, far), axis=0)
    last = xp.max(xp.where(active[:, None], lo + 2 * s, -far), axis=0)
    span = last - first + 1
    extent = xp.clip(span, 1, _MAX_BOX_EXTENT)
    direct = xp.all(span <= _MAX_BOX_EXTENT) & (extent[0] * extent[1] * extent[2] <= size)
    return first.astype(xp.int32), extent.astype(xp.int32), direct


def _bucket(cells, first, extent, direct, size: int):
    # The bucket of each cell: its number inside the box (`size`, an empty bucket, for
    # a cell outside it) when the box is `direct`, else its hash.
    d = cells - first
    ok = (d >= 0) & (d < extent)
    inside = ok[..., 0] & ok[..., 1] & ok[..., 2]
    number = (d[..., 0] * extent[1] + d[..., 1]) * extent[2] + d[..., 2]
    return jnp.where(direct, jnp.where(inside, number, size), _hash(cells, size))


def _cells(x: Float[Array, "... 3"], h: Float[Array, ""]) -> Int[Array, "... 3"]:
    return jnp.clip(jnp.floor(x / h), -_MAX_CELL, _MAX_CELL).astype(jnp.int32)


def _cell_key(cells: Int[Array, "... 3"]) -> Int[Array, "..."]:
    # The cell's coordinates modulo 256, packed in 24 bits (exact as a float32). Two
    # cells with one key are 256 cells apart or more; a vortex listed in one of them is
    # then more than its radius from every point of the other and contributes exactly
    # zero there, so a key match never adds a wrong term and no vortex is counted twice.
    m = cells & 255
    return m[..., 0] | (m[..., 1] << 8) | (m[..., 2] << 16)


def _stencil(s: int) -> np.ndarray:
    r = np.arange(2 * s + 1)
    return np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)


# `cell_capacity` chosen from a population (`fitting_cell_capacity`): a power of two, so
# that populations of similar crowding share their compiled programs, from the 32 that
# holds the usual populations up to this many entries per point.
DEFAULT_CELL_CAPACITY = 32
MAX_CELL_CAPACITY = 1 << 12


def table_occupancy(
    position,
    radius,
    active,
    *,
    cell_capacity: int,
    table_size: int | None = None,
    cells_per_radius: int | None = None,
) -> tuple[int, int]:
    """How crowded the table of these vortices is, computed on the host in NumPy as
    `build_table` lists them: `(most, spilled)`, the most entries one bucket holds and
    the number of vortices that would not fit in a table of `cell_capacity` entries per
    bucket (more than `SPILL` of them: the dense sum is used).

    `position` `(..., c, 3)`, `radius` and `active` `(..., c)`: leading axes (frames) are
    reduced, the largest of each over them.
    """
    position = np.asarray(position)
    radius = np.broadcast_to(np.asarray(radius), position.shape[:-1])
    active = np.broadcast_to(np.asarray(active, bool), position.shape[:-1])
    if position.ndim > 2:
        counts = [
            table_occupancy(
                p,
                r,
                a,
                cell_capacity=cell_capacity,
                table_size=table_size,
                cells_per_radius=cells_per_radius,
            )
            for p, r, a in zip(
                position.reshape(-1, *position.shape[-2:]),
                radius.reshape(-1, radius.shape[-1]),
                active.reshape(-1, active.shape[-1]),
            )
        ]
        return max(c[0] for c in counts), max(c[1] for c in counts)
    c = position.shape[0]
    dtype = position.dtype if np.issubdtype(position.dtype, np.floating) else np.float32
    s = default_cells_per_radius(c) if cells_per_radius is None else cells_per_radius
    size = default_table_size(c, s) if table_size is None else table_size
    if not np.any(active):
        return 0, 0
    p, r = position.astype(dtype), radius.astype(dtype)
    # As in `build_table` (its reach, cells and sphere-box test, in the same precision).
    eps = np.finfo(dtype).eps
    reach = r * dtype.type(1.0 + 1e-5) + 16 * eps * np.max(np.abs(p), axis=-1)
    rmax = np.max(np.where(active, reach, 0.0))
    h = dtype.type(max(rmax * dtype.type(CELL_MARGIN) / s, np.finfo(dtype).tiny))
    lo = np.clip(np.floor((p - reach[:, None]) / h), -_MAX_CELL, _MAX_CELL).astype(np.int32)
    cand = lo[:, None, :] + _stencil(s).astype(np.int32)
    box = cand.astype(dtype) * h
    gap = np.maximum(0.0, np.maximum(box - p[:, None, :], p[:, None, :] - (box + h)))
    clipped = np.any(np.abs(cand) >= _MAX_CELL, axis=-1)
    touch = (np.sum(gap * gap, axis=-1) < ((reach + 1e-3 * h) ** 2)[:, None]) | clipped
    touch &= active[:, None]
    first, extent, direct = _cell_box(lo, active, s, size, xp=np)
    if direct:
        d = (cand - first).astype(np.int64)
        bucket = (d[..., 0] * extent[1] + d[..., 1]) * extent[2] + d[..., 2]
    else:
        with np.errstate(over="ignore"):
            k = cand.astype(np.uint32) * _linear_multipliers(size)
        bucket = ((k[..., 0] + k[..., 1] + k[..., 2]) & np.uint32(size - 1)).astype(np.int64)
    # In `build_table`'s order: by bucket, then stencil cell (decreasing), then the
    # vortex's group (the bucket of its first cell) and index.
    offset = np.broadcast_to(np.arange(cand.shape[1]), touch.shape)
    vortex = np.broadcast_to(np.arange(c)[:, None], touch.shape)
    group = np.broadcast_to(bucket[:, :1], touch.shape)
    keys = [k[touch] for k in (vortex, group, -offset, bucket)]
    order = np.lexsort(keys)
    bucket, vortex = keys[3][order], keys[0][order]
    first = np.r_[True, bucket[1:] != bucket[:-1]]
    i = np.arange(bucket.size)
    rank = i - np.maximum.accumulate(np.where(first, i, 0))
    most = int(rank.max()) + 1 if rank.size else 0
    spilled = np.unique(vortex[rank >= cell_capacity]).size
    return most, int(spilled)


def fitting_cell_capacity(most: int, spare: bool = False) -> int:
    """The `cell_capacity` for a population whose most crowded bucket holds `most`
    entries: the smallest power of two from `DEFAULT_CELL_CAPACITY` on that holds them,
    with an eighth to spare if `spare` (for vortices that move and grow between the
    frames a population was sized at), at most `MAX_CELL_CAPACITY`."""
    need = most + max(2, most // 8) if spare else most
    k = DEFAULT_CELL_CAPACITY
    while k < need and k < MAX_CELL_CAPACITY:
        k *= 2
    return k


class VortexTable(eqx.Module):
    """The overlapped-cell table of one set of vortices (internal; built by `build_table`).

    The entries of bucket `b` start at column `start[b]` of `columns`, one column of
    `_ROW` attributes (one row per attribute) per (vortex, overlapped cell) pair, sorted
    by bucket and followed by `cell_capacity` inert entries so that every window read is
    in bounds (an empty bucket starts at them).
    """

    cell: Float[Array, ""]
    first: Int[Array, "3"]
    extent: Int[Array, "3"]
    direct: Bool[Array, ""]
    start: Int[Array, " T+1"]
    count: Int[Array, " T+1"]
    columns: Float[Array, "8 m+K"]
    spill: Float[Array, "S 8"]
    overflow: Int[Array, ""]
    # The vortices themselves, for the exact dense fallback.
    vortices: tuple[Array, Array, Array, Array]
    cell_capacity: int = eqx.field(static=True)
    table_size: int = eqx.field(static=True)


def _packed(position, axis, radius, weight) -> Float[Array, "c 8"]:
    return jnp.concatenate(
        [position, axis, (1.0 / (radius * radius))[:, None], weight[:, None]], axis=1
    )


def _group_and_shift(lo, first_cell, extent, direct, size: int, stencil: np.ndarray):
    # Both numberings of the cells are linear: the bucket of cell `lo + o` of a vortex's
    # stencil is `group + shift[o]` (numbered inside the box, which the stencils never
    # leave) or that modulo `size` (hashed), `group` the bucket of its first cell `lo`.
    st = jnp.asarray(stencil)
    d = lo - first_cell
    number = (d[:, 0] * extent[1] + d[:, 1]) * extent[2] + d[:, 2]
    shift = (st[:, 0] * extent[1] + st[:, 1]) * extent[2] + st[:, 2]
    a = jnp.asarray(_linear_multipliers(size))
    mask = jnp.uint32(size - 1)
    h = lo.astype(jnp.uint32) * a
    k = st.astype(jnp.uint32) * a
    hashed = ((h[:, 0] + h[:, 1] + h[:, 2]) & mask).astype(jnp.int32)
    hashed_shift = ((k[:, 0] + k[:, 1] + k[:, 2]) & mask).astype(jnp.int32)
    return jnp.where(direct, number, hashed), jnp.where(direct, shift, hashed_shift)


def _list_entries(lo, touch, first_cell, extent, direct, size: int, capacity: int, stencil):
    # Every touching (vortex, stencil cell) pair listed by bucket, without sorting the
    # pairs: the vortices are sorted by the bucket of their first cell (their group),
    # and the stencil's cells are visited in decreasing order, each visit adding its
    # pairs to a running count per bucket. All pairs of one visit that share a bucket
    # come from one group (the numbering is linear), so a pair's rank in its bucket is
    # the count before the visit plus the touching pairs of its group ahead of it. Within
    # every bucket the entries then follow one order of the vortices (by group, then
    # index; in decreasing stencil order where hashing wraps), so the vortices that do
    # not fit in a crowded cell are the same ones in every cell they overlap.
    # Returns, per slot of the table (`c * M + capacity`: every pair, then inert slots),
    # its vortex (`c`, the inert one, in free slots) and its cell's key (0.5, matching no
    # cell); the first slot and the number of entries of each bucket; and which vortices
    # do not fit (more than `capacity` entries ahead of them in some bucket).
    c, m_per = touch.shape
    m = c * m_per
    group, shift = _group_and_shift(lo, first_cell, extent, direct, size, stencil)
    i = jnp.arange(c, dtype=jnp.int32)
    gbits, cbits = int(size).bit_length(), max(1, (c - 1).bit_length())
    if gbits + cbits <= 32:  # one 32-bit key (group, index): a single-operand sort
        key = jnp.sort((group.astype(jnp.uint32) << cbits) | i.astype(jnp.uint32))
        sorted_group = (key >> cbits).astype(jnp.int32)
        order = (key & jnp.uint32((1 << cbits) - 1)).astype(jnp.int32)
    else:
        sorted_group, order = jax.lax.sort((group, i), num_keys=1, is_stable=True)
    t = touch[order].T.astype(jnp.int32)  # (M, c): stencil cell, vortex in group order
    # The touching pairs of each vortex's group from it on (itself included), per cell.
    last = jnp.append(sorted_group[1:] != sorted_group[:-1], True)
    after = jax.lax.cummin(jnp.where(last, i + 1, c), reverse=True)
    ahead = jax.lax.associative_scan(jnp.add, t, axis=1) - t
    ahead = jnp.concatenate([ahead, ahead[:, -1:] + t[:, -1:]], axis=1)
    behind = jnp.take_along_axis(ahead, jnp.broadcast_to(after, t.shape), axis=1) - ahead[:, :c]
    bucket = sorted_group[None, :] + shift[:, None]
    bucket = jnp.where(direct, bucket, bucket & (size - 1))

    def visit(count, pairs):
        # The count is read after it is added to (read before, XLA copies the whole
        # count at every visit: 10x slower for 65,536 buckets, measured).
        b, add = pairs
        count = count.at[b].add(add)
        return count, count[b]

    count, filled = jax.lax.scan(visit, jnp.zeros(size + 1, jnp.int32), (bucket, t), reverse=True)
    rank = filled - behind
    start = jax.lax.associative_scan(jnp.add, count) - count
    touching = t > 0
    # The pairs that touch nothing go to distinct slots past the table's end (dropped),
    # so that every slot index is unique.
    past = m + capacity + jnp.arange(m, dtype=jnp.int32).reshape(t.shape)
    slot = jnp.where(touching, start[bucket] + rank, past)
    cell = lo[order][None, :, :] + jnp.asarray(stencil)[:, None, :]
    vortex = (
        jnp.full(m + capacity, c, jnp.int32)
        .at[slot]
        .set(jnp.broadcast_to(order, slot.shape), mode="drop", unique_indices=True)
    )
    key = (
        jnp.full(m + capacity, 0.5, jnp.float32)
        .at[slot]
        .set(_cell_key(cell).astype(jnp.float32), mode="drop", unique_indices=True)
    )
    late = touching & (rank >= capacity)
    spilled = jnp.zeros(c + 1, bool).at[jnp.where(late, order[None, :], c)].set(True)[:c]
    # An empty bucket starts at the inert slots after the last entry.
    start = jnp.where(count > 0, start, m).at[size].set(m)
    return vortex, key, start, count.at[size].set(0), spilled


# Jitted: called eagerly (outside `jit`), its many small operations would each be
# dispatched and compiled on their own (7 s against 1.6 s for one table, measured).
@filter_jit
def build_table(
    position: Float[Array, "c 3"],
    axis: Float[Array, "c 3"],
    radius: Float[Array, " c"],
    weight: Float[Array, " c"],
    *,
    cell_capacity: int,
    table_size: int | None = None,
    cells_per_radius: int | None = None,
    active: Array | None = None,
) -> VortexTable:
    """List every `active` vortex in each cell its support overlaps (counted, see
    `_list_entries`; one sort of the vortices, none of the pairs).

    See the module docstring. The table's structure (which vortex is in which cell) is
    built from the values of `position` and `radius` with gradients stopped; the columns
    hold the attributes themselves, so the velocities stay differentiable with respect
    to every vortex attribute.
    """
    c = position.shape[0]
    dtype = position.dtype
    s = default_cells_per_radius(c) if cells_per_radius is None else cells_per_radius
    size = default_table_size(c, s) if table_size is None else table_size
    if size > MAX_TABLE_SIZE:
        raise ValueError(
            f"culled turbulence: `table_size` must be at most {MAX_TABLE_SIZE}, got {size}."
        )
    if active is None:
        active = weight != 0
    p = jax.lax.stop_gradient(position)
    r = jax.lax.stop_gradient(radius)
    # The reach of each vortex is its radius plus margins for the rounding of `x / h`
    # and of `p -+ reach` (relative to the radius, and to the coordinates far from the
    # origin), so that a point within the support is never assigned to a cell the
    # vortex was not listed in. The cells are sized by the largest reach, so the
    # stencil still spans every cell a support touches.
    eps = jnp.finfo(dtype).eps
    # (Sums and extrema over the three components are written out: as reductions over a
    # minor axis of 3, XLA's CPU backend ran them as library calls, 3.6 ms for the
    # stencils of 4,096 vortices against a fraction of that, measured.)
    a = jnp.abs(p)
    reach = r * (1.0 + 1e-5) + 16 * eps * jnp.maximum(jnp.maximum(a[:, 0], a[:, 1]), a[:, 2])
    rmax = jnp.max(jnp.where(active, reach, 0.0))
    h = jnp.maximum(rmax * CELL_MARGIN / s, jnp.finfo(dtype).tiny)
    lo = _cells(p - reach[:, None], h)
    stencil = np.asarray(_stencil(s), np.int32)
    cand = lo[:, None, :] + jnp.asarray(stencil)  # (c, M, 3)
    box = cand.astype(dtype) * h
    gap = jnp.maximum(0.0, jnp.maximum(box - p[:, None, :], p[:, None, :] - (box + h)))
    gap2 = gap[..., 0] * gap[..., 0] + gap[..., 1] * gap[..., 1] + gap[..., 2] * gap[..., 2]
    margin = 1e-3 * h
    far = jnp.abs(cand) >= _MAX_CELL
    clipped = far[..., 0] | far[..., 1] | far[..., 2]
    touch = (gap2 < ((reach + margin) ** 2)[:, None]) | clipped
    touch = touch & active[:, None]

    first_cell, extent, direct = _cell_box(lo, active, s, size)
    vortex, key, start, count, spilled = _list_entries(
        lo, touch, first_cell, extent, direct, size, cell_capacity, stencil
    )
    overflow = jnp.sum(spilled, dtype=jnp.int32)
    # One row per attribute (struct of arrays): a point's window of each attribute is
    # contiguous, so the sum runs at unit stride (a row per entry, read as one window of
    # `cell_capacity` rows, was 1.2-1.5x slower with the same sums, measured). The weight
    # is folded into the axis: one attribute fewer to read per entry (1.15x, measured);
    # a vortex that misses any of its cells leaves the table altogether (zero weight
    # there) and is summed at every point instead: never counted twice, never dropped.
    # Each attribute is gathered on its own, into its row, from one row per vortex and
    # an inert last vortex (zero axis, unit 1 / radius^2) that the free slots list.
    kept = jnp.where(spilled, 0.0, weight)
    per_vortex = [*position.T, *(axis * kept[:, None]).T, 1.0 / (radius * radius)]
    inert = (0, 0, 0, 0, 0, 0, 1)
    rows = [jnp.append(v, jnp.asarray(i, dtype))[vortex] for v, i in zip(per_vortex, inert)]
    columns = jnp.stack([*rows, key.astype(dtype)])
    (which,) = jnp.nonzero(spilled, size=SPILL, fill_value=c)
    inert_vortex = jnp.asarray([0, 0, 0, 0, 0, 0, 1, 0], dtype)
    packed = jnp.concatenate([_packed(position, axis, radius, weight), inert_vortex[None]])
    spill = packed[which]
    return VortexTable(
        h,
        first_cell,
        extent,
        direct,
        start,
        count,
        columns,
        spill,
        overflow,
        (position, axis, radius, weight),
        cell_capacity,
        size,
    )


def _blob_terms(x, px, py, pz, ax, ay, az, inv_r2, w):
    # The components of `w_j (a_j x r_j) phi(|r_j|^2 / R_j^2)`, `r_j = x - p_j`, for the
    # vortex arrays broadcast against the points `x` of shape (n, 3): one array per
    # component, so that no axis of size 3 is minor (that layout vectorizes on CPU).
    rx = x[:, 0:1] - px
    ry = x[:, 1:2] - py
    rz = x[:, 2:3] - pz
    phi = w * jnp.maximum(1.0 - (rx * rx + ry * ry + rz * rz) * inv_r2, 0.0) ** 3
    return phi * (ay * rz - az * ry), phi * (az * rx - ax * rz), phi * (ax * ry - ay * rx)


def _blob_sum(x, px, py, pz, ax, ay, az, inv_r2, w):
    # `sum_j w_j (a_j x r_j) phi(|r_j|^2 / R_j^2)` over the last axis of the vortex arrays.
    terms = _blob_terms(x, px, py, pz, ax, ay, az, inv_r2, w)
    return jnp.stack([jnp.sum(t, axis=-1) for t in terms], axis=-1)


def _window_sum(x, px, py, pz, ax, ay, az, inv_r2, w):
    # `_blob_sum` over short windows (the table's `cell_capacity` entries per point):
    # the sums of all three components as ONE product with a vector of ones. On CPU,
    # XLA runs `jnp.sum` over a minor axis of 32, or three products, 2-3x slower
    # (measured); over the hundreds of vortices of the dense sum the product is the
    # slower one (2.5x, measured), so that keeps `_blob_sum`.
    terms = jnp.concatenate(_blob_terms(x, px, py, pz, ax, ay, az, inv_r2, w))
    total = terms @ jnp.ones(terms.shape[-1], terms.dtype)
    return total.reshape(3, -1).T


def _window_sum_at(table: VortexTable, x, start, width: int):
    # The table's sum at the points `x` whose buckets start at `start`, each reading the
    # first `width` entries of its bucket: exact for every point whose bucket lists at
    # most `width` entries. One slab of `(_ROW, width)` entries per point (every
    # attribute's window at once) read by a single gather. Entries past the bucket's end
    # need no mask: they belong to other cells, whose keys differ or which are 256 cells
    # away (zero contribution); empty buckets start at the inert entries.
    size = table.columns.shape[1]
    start = jnp.minimum(start, size - width)
    dims = jax.lax.GatherDimensionNumbers(
        offset_dims=(1, 2), collapsed_slice_dims=(), start_index_map=(1,)
    )
    window = jax.lax.gather(
        table.columns, start[:, None], dims, (_ROW, width), mode="promise_in_bounds"
    )
    cols = [window[:, j] for j in range(_ROW)]
    mine = cols[7] == _cell_key(_cells(x, table.cell)).astype(x.dtype)[:, None]
    # The weight is in the axis; a match of the key selects the entry.
    return _window_sum(x, *cols[:7], mine.astype(x.dtype))


def _table_bucket(table: VortexTable, x):
    return _bucket(_cells(x, table.cell), table.first, table.extent, table.direct, table.table_size)


# The windows a chunk of points may read: steps of about 1.5x from `MIN_WINDOW` entries
# (a shorter window costs as much per point on CPU) up to the capacity, the largest
# `MAX_WINDOWS` of them.
MIN_WINDOW = 16
MAX_WINDOWS = 6
# Points ranked together when they are grouped by window (`_group_slots`): ranks within
# a block fit 5 bits, so the ranks of six windows share one 32-bit integer.
_RANK_BLOCK = 16
_RANK_BITS = 5


def window_widths(capacity: int) -> tuple[int, ...]:
    """The window widths of a table of `cell_capacity` entries, shortest first."""
    widths, w = [], MIN_WINDOW
    while w < capacity:
        widths.append(w)
        w = w * 3 // 2 if w & (w - 1) == 0 else w * 4 // 3
    return (*widths, capacity)[-MAX_WINDOWS:]


def _window_class(table: VortexTable, x) -> tuple[Int[Array, " n"], Int[Array, " n"]]:
    # Each point's bucket start, and the window it needs: 0 where its bucket is empty
    # (the sum is zero), else `1 + j` for the shortest of `window_widths` that holds its
    # bucket's entries.
    bucket = _table_bucket(table, x)
    start, need = table.start[bucket], table.count[bucket]
    widths = window_widths(table.cell_capacity)
    cls = (need > 0).astype(jnp.int32)
    for w in widths[:-1]:
        cls = cls + (need > w)
    return start, cls


def _group_slots(cls: Int[Array, " n"], classes: int) -> tuple[Int[Array, " n"], Array]:
    # A stable counting sort of the points by class, the empty class (0) left out: the
    # slot of each point (`n` or more, out of range, for class 0) and the first slot of
    # each class `1..classes`. Ranks are counted in blocks of `_RANK_BLOCK` points, the
    # counts of all classes packed in one integer (one scan for all of them).
    n = cls.shape[0]
    pad = (-n) % _RANK_BLOCK
    c = jnp.concatenate([cls, jnp.zeros(pad, cls.dtype)]).reshape(-1, _RANK_BLOCK)
    k = jnp.maximum(c - 1, 0)
    shift = (_RANK_BITS * k).astype(jnp.uint32)
    packed = jnp.where(c > 0, jnp.uint32(1) << shift, jnp.uint32(0))
    inclusive = jax.lax.associative_scan(jnp.add, packed, axis=1)
    mask = jnp.uint32((1 << _RANK_BITS) - 1)
    fields = jnp.uint32(_RANK_BITS) * jnp.arange(classes, dtype=jnp.uint32)
    # Points of each class per block, (blocks, classes); the first slot of each class,
    # and of each class's points in each block.
    per_block = ((inclusive[:, -1:] >> fields) & mask).astype(jnp.int32)
    totals = jnp.sum(per_block, axis=0)
    first = jnp.cumsum(totals) - totals
    base = (first + jnp.cumsum(per_block, axis=0) - per_block).reshape(-1)
    within = (((inclusive - packed) >> shift) & mask).astype(jnp.int32)
    block = jnp.arange(c.shape[0], dtype=jnp.int32)[:, None]
    slot = base[block * classes + k] + within
    return jnp.where(c > 0, slot, n + pad).reshape(-1)[:n], first


def _culled(table: VortexTable, points):
    # The table's sum at every point, each chunk of points reading the shortest window
    # that holds all its points' buckets: the points are grouped by the window they need
    # (a stable counting sort; the points of empty buckets, exactly zero, left out), the
    # groups evaluated chunk by chunk, and the values put back in the points' order.
    n = points.shape[0]
    chunk = chunk_size(POINT_CHUNK)
    widths = window_widths(table.cell_capacity)
    start, cls = _window_class(table, jax.lax.stop_gradient(points))
    branches = [lambda p, s: jnp.zeros_like(p)] + [
        ft.partial(_window_sum_at, table, width=w) for w in widths
    ]
    if n <= chunk:
        return jax.lax.switch(jnp.max(cls), branches, points, start)
    slot, first = _group_slots(cls, len(widths))
    slots = -(-n // chunk) * chunk
    which = jnp.zeros(slots, jnp.int32).at[slot].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    # A chunk's window is that of the class of its last slot (classes are in increasing
    # order), at most the largest present; chunks past the last grouped point read none.
    last = jnp.arange(1, slots // chunk + 1, dtype=jnp.int32) * chunk - 1
    grouped = jnp.sum(cls > 0)
    chunk_class = jnp.minimum(jnp.sum(last[:, None] >= first[None, :], axis=1), jnp.max(cls))
    chunk_class = jnp.where(last - chunk + 1 < grouped, chunk_class, 0)

    def one(args):
        p, s, k = args
        return jax.lax.switch(k, branches, p, s)

    args = (points[which].reshape(-1, chunk, 3), start[which].reshape(-1, chunk), chunk_class)
    values = jax.lax.map(one, args).reshape(-1, 3)
    mine = values.at[jnp.minimum(slot, slots - 1)].get(mode="promise_in_bounds")
    return jnp.where((cls > 0)[:, None], mine, 0.0)


def window_terms(table: VortexTable, points) -> float:
    """The table entries that `table_velocities` reads per point at `points`, on average
    (each grouped chunk's window; none at the points of empty buckets): the vortex terms
    of the culled sum, counted on the host for a benchmark's FLOPs."""
    cls = np.asarray(_window_class(table, jnp.asarray(points, table.columns.dtype))[1])
    widths = np.asarray((0, *window_widths(table.cell_capacity)))
    chunk = chunk_size(POINT_CHUNK)
    if cls.size <= chunk:
        return float(widths[cls.max(initial=0)])
    grouped = np.sort(cls[cls > 0])
    grouped = np.concatenate([grouped, np.zeros((-grouped.size) % chunk, grouped.dtype)])
    return float(widths[grouped.reshape(-1, chunk).max(axis=1)].sum() * chunk / cls.size)


def dense_velocities(points, position, axis, radius, weight) -> Float[Array, "n 3"]:
    """Every vortex at every point (the reference the culled sum equals), in chunks of
    points so that memory stays bounded."""
    cols = (*position.T, *axis.T, 1.0 / (radius * radius), weight)
    chunk = max(8, min(1024, (1 << 18) // max(1, position.shape[0])))
    return map_chunks(lambda x: _blob_sum(x, *cols), points, chunk)


@filter_jit
def table_velocities(table: VortexTable, points: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
    """The sum of the table's vortices at many points: culled while nothing overflowed,
    culled plus the spilled vortices while at most `SPILL` did, else the dense sum."""
    points = points.astype(table.columns.dtype)
    spill = [table.spill[:, j] for j in range(8)]

    def culled(x):
        return _culled(table, x)

    def with_spill(x):
        chunk = chunk_size(POINT_CHUNK)
        return _culled(table, x) + map_chunks(lambda p: _blob_sum(p, *spill), x, chunk)

    def dense(x):
        return dense_velocities(x, *table.vortices)

    branch = (table.overflow > 0).astype(jnp.int32) + (table.overflow > SPILL)
    return jax.lax.switch(branch, [culled, with_spill, dense], points)


def culled_velocities(
    points: Float[Array, "n 3"],
    position: Float[Array, "c 3"],
    axis: Float[Array, "c 3"],
    radius: Float[Array, " c"],
    weight: Float[Array, " c"],
    *,
    cell_capacity: int,
    table_size: int | None = None,
    cells_per_radius: int | None = None,
    active: Array | None = None,
) -> tuple[Float[Array, "n 3"], Int[Array, ""]]:
    """The sum of vortex blobs at many points, culled through the overlapped-cell table.

    `radius` must be positive for every slot and `weight` zero for slots that are not
    `active` (default: the slots of nonzero weight; pass the alive mask so that the
    gradient with respect to a zero strength is kept). Returns the velocities and the
    number of vortices that did not fit in the table; when that is nonzero the
    velocities are still exact: up to `SPILL` such vortices are summed at every point
    besides the culled sum, and beyond that the whole batch is the dense sum (slower).
    """
    table = build_table(
        position,
        axis,
        radius,
        weight,
        cell_capacity=cell_capacity,
        table_size=table_size,
        cells_per_radius=cells_per_radius,
        active=active,
    )
    return table_velocities(table, points), table.overflow
