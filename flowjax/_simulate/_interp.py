"""Interpolation kernels of stored runs: per-axis stencils in time and space.

Nothing here is public. Every function works on one point (callers batch with `vmap`)
and reads its stencil with a single gather per array, as `flowjax.GridField` does.
"""

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int


def time_stencil(
    times: Float[Array, " frames"], t: Array, cubic: bool
) -> tuple[Int[Array, " k"], Float[Array, " k"]]:
    """Frames and weights of the time interpolant at `t`: `v(t) = sum_k w_k v[frames_k]`.

    Outside `[times[0], times[-1]]` the first or last frame is held. Linear: two frames.
    Cubic: a Hermite cubic on each interval with tangents
    `m_j = (v_{j+1} - v_{j-1}) / (t_{j+1} - t_{j-1})` (Catmull-Rom; one-sided at the
    first and last frames), written as six (frame, weight) pairs. A frame may appear
    twice; the sum is what counts.
    """
    n = times.shape[0]
    t = jnp.asarray(t, times.dtype)
    if n == 1:
        return jnp.zeros((1,), jnp.int32), jnp.ones((1,), times.dtype)
    tc = jnp.clip(t, times[0], times[-1])
    i = jnp.clip(jnp.searchsorted(times, tc, side="right") - 1, 0, n - 2).astype(jnp.int32)
    t0, t1 = times[i], times[i + 1]
    dt = t1 - t0
    s = jnp.clip((tc - t0) / dt, 0.0, 1.0)
    if not cubic:
        return jnp.stack([i, i + 1]), jnp.stack([1.0 - s, s])
    s2, s3 = s * s, s * s * s
    h00 = 2 * s3 - 3 * s2 + 1
    h10 = s3 - 2 * s2 + s
    h01 = -2 * s3 + 3 * s2
    h11 = s3 - s2

    def ends(j):
        jm, jp = jnp.maximum(j - 1, 0), jnp.minimum(j + 1, n - 1)
        return jm, jp, times[jp] - times[jm]

    am, ap, da = ends(i)
    bm, bp, db = ends(i + 1)
    frames = jnp.stack([i, i + 1, ap, am, bp, bm])
    weights = jnp.stack([h00, h01, h10 * dt / da, -h10 * dt / da, h11 * dt / db, -h11 * dt / db])
    return frames, weights


def linear_axis(
    u: Array, size: int, centred: bool, periodic: bool
) -> tuple[Int[Array, "2"], Float[Array, "2"]]:
    """Indices and weights of linear interpolation along one axis at index coordinate `u`.

    `size` samples sit at `u = 0 .. size - 1`. Periodic: a node-like axis (`centred`
    False) has its last sample equal to its first, so the period is `size - 1`; a
    cell-centred axis has period `size`. Otherwise the end pieces are extended
    linearly (a cell-centred axis is evaluated up to half a cell beyond its first and
    last samples, where the box ends), so affine data is reproduced in the whole box.
    """
    i0 = jnp.floor(u)
    f = u - i0
    i0 = i0.astype(jnp.int32)
    if periodic:
        period = size if centred else size - 1
        i0 = jnp.mod(i0, period)
        i1 = jnp.mod(i0 + 1, period) if centred else i0 + 1
        return jnp.stack([i0, i1]), jnp.stack([1.0 - f, f])
    j = jnp.clip(i0, 0, size - 2)
    f = u - j
    if not centred:
        # The point is in the box, so this only removes round-off.
        f = jnp.clip(f, 0.0, 1.0)
    return jnp.stack([j, j + 1]), jnp.stack([1.0 - f, f])


def catmull_rom_axis(
    u: Array, size: int
) -> tuple[Int[Array, "4"], Float[Array, "4"], Float[Array, "4"]]:
    """Catmull-Rom (C^1 cubic) interpolation along one axis of a padded array.

    The data has `size` samples at `u = 0 .. size - 1`, stored with one ghost sample
    before and after (`size + 2` entries). Returns the four padded indices, the value
    weights and the derivative weights (per unit of `u`). The end pieces extend to the
    box, up to half a cell beyond the first and last samples.
    """
    i = jnp.clip(jnp.floor(u), 0, size - 2)
    s = u - i
    i = i.astype(jnp.int32)
    s2, s3 = s * s, s * s * s
    w = 0.5 * jnp.stack([-s3 + 2 * s2 - s, 3 * s3 - 5 * s2 + 2, -3 * s3 + 4 * s2 + s, s3 - s2])
    dw = 0.5 * jnp.stack(
        [-3 * s2 + 4 * s - 1, 9 * s2 - 10 * s, -9 * s2 + 8 * s + 1, 3 * s2 - 2 * s]
    )
    return i + jnp.arange(4, dtype=jnp.int32), w, dw


def flat_indices(idx: list[Array], shape: tuple[int, ...]) -> Array:
    """C-order flat indices of the tensor product of per-axis index lists."""
    strides = np.cumprod((1,) + tuple(shape[::-1]))[:-1][::-1]
    out = jnp.zeros((), jnp.int32)
    for d, ix in enumerate(idx):
        expand = [None] * len(idx)
        expand[d] = slice(None)
        out = out + ix[tuple(expand)] * int(strides[d])
    return out.reshape(-1)


def tensor_weights(ws: list[Array]) -> Array:
    """The flattened tensor product of per-axis weight vectors (C order)."""
    out = jnp.ones((), ws[0].dtype)
    for d, w in enumerate(ws):
        expand = [None] * len(ws)
        expand[d] = slice(None)
        out = out * w[tuple(expand)]
    return out.reshape(-1)


def gather(values: Array, frames: Array, flat: Array) -> Array:
    """`values[frames[k], flat[c]]` for every `k`, `c`: shape `(len(frames), len(flat))`.

    `values` has shape `(frames, *space)`; one gather of the flattened array.
    """
    n_space = int(np.prod(values.shape[1:]))
    rows = values.reshape(-1)[frames[:, None] * n_space + flat[None, :]]
    return rows


def pad_quadratic(a: Array, axis: int, xp=jnp) -> Array:
    """One ghost sample at each end of `axis`, extrapolated quadratically.

    `g_{-1} = 3 f_0 - 3 f_1 + f_2`: exact for quadratic data, so a Catmull-Rom
    interpolant of the padded data reproduces quadratics up to the box faces.
    """
    n = a.shape[axis]

    def take(i):
        return xp.take(a, xp.asarray([i]), axis=axis)

    first = 3 * take(0) - 3 * take(1) + take(2)
    last = 3 * take(n - 1) - 3 * take(n - 2) + take(n - 3)
    return xp.concatenate([first, a, last], axis=axis)


def pad_periodic(a: Array, axis: int, xp=jnp) -> Array:
    """One ghost sample at each end of a periodic `axis` whose last sample repeats the
    first: `g_{-1} = f_{n-2}`, `g_n = f_1`."""
    n = a.shape[axis]
    first = xp.take(a, xp.asarray([n - 2]), axis=axis)
    last = xp.take(a, xp.asarray([1]), axis=axis)
    return xp.concatenate([first, a, last], axis=axis)
