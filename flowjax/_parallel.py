"""Particles and lattices sharded across devices with `jax.shard_map`.

Every particle (and every lattice node) is independent of the others, so the work splits
across devices with no communication: each device advects or samples its own slice, with
the field replicated. On one host the devices are its accelerators (or, for testing,
`XLA_FLAGS=--xla_force_host_platform_device_count=4` CPU devices); across hosts,
`jax.distributed.initialize()` first makes `jax.devices()` global, and the same calls
shard over every host's devices.
"""

from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec
from jaxtyping import Array, ArrayLike, Float

from ._advect import Trajectories, advect, advect_particles
from ._custom_types import TimeLike
from ._field._base import AbstractField, sample
from ._grid import Grid, GridField
from ._misc import filter_jit

AXIS = "particles"


def device_mesh(devices: Sequence[Any] | None = None) -> Mesh:
    """A one-dimensional device mesh whose axis, `"particles"`, splits particles.

    **Arguments:**

    - `devices`: the devices to use (default: `jax.devices()`, every device of every
      host after `jax.distributed.initialize()`).

    **Returns:** a `jax.sharding.Mesh`.

    ```python
    mesh = flowjax.parallel.device_mesh()
    xs = flowjax.parallel.sharded_advect(field, x0, 0.0, 1 / 30, 120, mesh=mesh)
    ```
    """
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("device_mesh: `devices` is empty.")
    return Mesh(np.asarray(devices), (AXIS,))


def _mesh(mesh: Mesh | None, owner: str) -> Mesh:
    if mesh is None:
        return device_mesh()
    if not isinstance(mesh, Mesh) or AXIS not in mesh.axis_names:
        raise ValueError(
            f"{owner}: `mesh` must be a jax.sharding.Mesh with an axis named {AXIS!r} "
            "(see flowjax.parallel.device_mesh)."
        )
    return mesh


def _points(x: ArrayLike, owner: str, name: str) -> Float[Array, "n 3"]:
    x = jnp.asarray(x)
    if x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"{owner}: `{name}` must have shape (N, 3), got {x.shape}.")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _pad(x: Array, parts: int) -> tuple[Array, int]:
    # Whole shards: pad with copies of the first particle (finite), cut off afterwards.
    n = x.shape[0]
    pad = (-n) % parts
    if pad:
        x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad, 3))])
    return x, n


def gather(tree: Any) -> Any:
    """The arrays of `tree` as NumPy arrays whole on this host, wherever their shards are.

    On one host this is `np.asarray` of each array. After `jax.distributed.initialize()`
    a sharded result (of [`flowjax.parallel.sharded_advect`][], say) has shards on every
    host's devices, which `np.asarray` cannot read; `gather` collects them from every
    process (`jax.experimental.multihost_utils.process_allgather`), so each process holds
    the whole result. Every process must call it (it is a collective), in the same order.

    ```python
    xs = flowjax.parallel.sharded_advect(field, x0, 0.0, 1 / 30, 120)
    xs = flowjax.parallel.gather(xs)  # NumPy, (121, N, 3), on every process
    if jax.process_index() == 0:      # write once, not once per process
        np.save("trajectories.npy", xs)
    ```
    """

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def _check_field(field: Any, owner: str) -> None:
    if not isinstance(field, AbstractField):
        raise ValueError(f"{owner}: `field` must be a flowjax field, got {type(field).__name__}.")


@filter_jit
def _sharded(kind: str, mesh: Mesh, field, x, scalars, n_steps, method, options):
    # The field's arrays are replicated and the particles split; everything that is not
    # an array (static metadata, functions of time) is closed over.
    params, static = eqx.partition(field, eqx.is_array)
    kwargs = dict(options)
    rep = PartitionSpec()
    if kind == "sample":
        out_specs = PartitionSpec(AXIS)
    elif kind == "advect":
        out_specs = PartitionSpec(None, AXIS)
    else:
        out_specs = Trajectories(
            PartitionSpec(None, AXIS), rep, PartitionSpec(None, AXIS), PartitionSpec(AXIS)
        )

    def inner(p, xs, s):
        f = eqx.combine(p, static)
        if kind == "sample":
            return sample(f, xs, s[0], **kwargs)
        if kind == "advect":
            return advect(f, xs, s[0], s[1], n_steps, method, **kwargs)
        return advect_particles(f, xs, s[0], s[1], n_steps, method, **kwargs)

    return jax.shard_map(
        inner,
        mesh=mesh,
        in_specs=(rep, PartitionSpec(AXIS), rep),
        out_specs=out_specs,
        check_vma=False,
    )(params, x, scalars)


def _options(kwargs: dict[str, Any], owner: str) -> tuple:
    if kwargs.get("bounds") is not None:
        kwargs = {**kwargs, "bounds": tuple(map(tuple, np.asarray(kwargs["bounds"]).tolist()))}
    try:
        options = tuple(sorted(kwargs.items()))
        hash(options)
    except TypeError as e:
        raise ValueError(
            f"{owner}: keyword arguments must be plain values (numbers, strings, tuples), "
            f"got {kwargs!r}."
        ) from e
    return options


def sharded_sample(
    field: AbstractField,
    points: Float[ArrayLike, "N 3"],
    t: TimeLike = 0.0,
    *,
    mesh: Mesh | None = None,
    chunk_size: int = 65536,
) -> Float[Array, "N 3"]:
    """[`flowjax.sample`][] with the points split across the devices of `mesh`.

    The same values as on one device (each point's arithmetic is unchanged).

    **Arguments:**

    - `field`, `points` (shape `(N, 3)`), `t`, `chunk_size`: as [`flowjax.sample`][].
    - `mesh`: a mesh from [`flowjax.parallel.device_mesh`][] (default: all devices).

    **Returns:** the velocities, shape `(N, 3)`, sharded along the particle axis.

    ```python
    v = flowjax.parallel.sharded_sample(field, points, t=0.5, mesh=flowjax.parallel.device_mesh())
    ```
    """
    owner = "sharded_sample"
    _check_field(field, owner)
    mesh = _mesh(mesh, owner)
    x, n = _pad(_points(points, owner, "points"), mesh.shape[AXIS])
    t = jnp.asarray(t, x.dtype)
    options = _options(dict(chunk_size=chunk_size), owner)
    return _sharded("sample", mesh, field, x, (t,), None, None, options)[:n]


def sharded_advect(
    field: AbstractField,
    positions: Float[ArrayLike, "N 3"],
    t0: TimeLike,
    dt: TimeLike,
    n_steps: int,
    method: str = "rk4",
    *,
    mesh: Mesh | None = None,
    **kwargs: Any,
) -> Float[Array, "n_steps+1 N 3"]:
    """[`flowjax.advect`][] with the particles split across the devices of `mesh`.

    Each device advects its own particles through the replicated field; the
    trajectories are the same as on one device.

    **Arguments:**

    - `field`, `positions` (shape `(N, 3)`), `t0`, `dt`, `n_steps`, `method`, and any
      keyword of [`flowjax.advect`][].
    - `mesh`: a mesh from [`flowjax.parallel.device_mesh`][] (default: all devices).

    **Returns:** shape `(n_steps + 1, N, 3)`, sharded along the particle axis.

    ```python
    mesh = flowjax.parallel.device_mesh()
    xs = flowjax.parallel.sharded_advect(field, x0, 0.0, 1 / 30, 120, mesh=mesh)
    ```
    """
    owner = "sharded_advect"
    _check_field(field, owner)
    mesh = _mesh(mesh, owner)
    x, n = _pad(_points(positions, owner, "positions"), mesh.shape[AXIS])
    t0 = jnp.asarray(t0, x.dtype)
    dt = jnp.asarray(dt, x.dtype)
    options = _options(kwargs, owner)
    return _sharded("advect", mesh, field, x, (t0, dt), n_steps, method, options)[:, :n]


def sharded_advect_particles(
    field: AbstractField,
    positions: Float[ArrayLike, "N 3"],
    t0: TimeLike,
    dt: TimeLike,
    n_steps: int,
    method: str = "rk4",
    *,
    mesh: Mesh | None = None,
    **kwargs: Any,
) -> Trajectories:
    """[`flowjax.advect_particles`][] with the particles split across the devices of `mesh`.

    **Arguments:** as [`flowjax.advect_particles`][], plus `mesh` (a mesh from
    [`flowjax.parallel.device_mesh`][]; default all devices). `throw=True` is not supported
    here (check `status` of the result instead).

    **Returns:** a [`flowjax.Trajectories`][], the same as on one device.

    ```python
    out = flowjax.parallel.sharded_advect_particles(field, x0, 0.0, 1 / 30, 120,
                                           bounds=([-5] * 3, [5] * 3))
    ```
    """
    owner = "sharded_advect_particles"
    _check_field(field, owner)
    if kwargs.get("throw"):
        raise ValueError(f"{owner}: `throw=True` is not supported; check `status` instead.")
    mesh = _mesh(mesh, owner)
    x, n = _pad(_points(positions, owner, "positions"), mesh.shape[AXIS])
    t0 = jnp.asarray(t0, x.dtype)
    dt = jnp.asarray(dt, x.dtype)
    options = _options(kwargs, owner)
    out = _sharded("particles", mesh, field, x, (t0, dt), n_steps, method, options)
    return Trajectories(out.positions[:, :n], out.times, out.alive[:, :n], out.status[:n])


def sharded_bake(
    field: AbstractField,
    grid: Grid,
    t: TimeLike = 0.0,
    *,
    mesh: Mesh | None = None,
    outside: str = "clamp",
    fallback: AbstractField | None = None,
) -> GridField:
    """[`flowjax.bake`][] (trilinear) with the lattice nodes split across devices.

    The node velocities are the same as on one device.

    **Arguments:** `field`, `grid`, `t`, `outside`, `fallback` as [`flowjax.bake`][]
    with `method="trilinear"`; `mesh` a mesh from [`flowjax.parallel.device_mesh`][].

    **Returns:** a [`flowjax.GridField`][].

    ```python
    grid = flowjax.Grid(lower=[-1.0] * 3, upper=[1.0] * 3, shape=(128, 128, 128))
    mean = flowjax.parallel.sharded_bake(field, grid, mesh=flowjax.parallel.device_mesh())
    ```
    """
    owner = "sharded_bake"
    _check_field(field, owner)
    if not isinstance(grid, Grid):
        raise ValueError(f"{owner}: `grid` must be a flowjax.Grid, got {type(grid).__name__}.")
    points = grid.points().reshape(-1, 3)
    values = gather(sharded_sample(field, points, t, mesh=mesh))
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{owner}: the field is NaN or inf at some lattice nodes.")
    return GridField(
        grid, jnp.asarray(values).reshape(*grid.shape, 3), outside=outside, fallback=fallback
    )
