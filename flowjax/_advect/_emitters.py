"""Particle emitters and a fixed-capacity particle buffer (Gates 1994, sections 5.1.2-5.1.3).

"Particles are advected upwards from a fluid source": emitters release particles at a
rate, each with a lifetime, into a buffer of fixed capacity, so that a whole animation
is one `lax.scan` with fixed shapes.
"""

import abc
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from .._custom_types import Param, Point, TimeLike
from .._field._base import AbstractField, prepare
from .._loop import scan_steps
from .._mesh._mesh import Mesh, sample_surface
from .._misc import (
    as_param,
    at_time,
    check_shape,
    error_if,
    filter_jit,
    is_concrete,
    safe_normalize,
    tiny,
    top_level,
    warn_renamed,
)
from ._advect import (
    FIXED_STEPS,
    STEP_BOUND,
    Bounds,
    ParticleStatus,
    check_bounds,
    check_field,
    check_n_steps,
    check_step_bound,
    check_time,
    checked_step,
    first_stage,
    guarded_step,
    inside,
    is_fixed,
)
from ._step import velocities


class AbstractEmitter(eqx.Module):
    """A source of particles: where they appear, how many per second, how long they live.

    Particles are released at the evenly spaced times `start + (j + 1/2) / rate`
    (`j = 0, 1, ...`) before `stop`, so `rate * T` particles (rounded) appear in any
    interval of length `T`, with no clumping at frame boundaries. A particle released between two
    frames is carried by the field for the part of the frame it has lived, so a stream
    from a point is evenly spaced along its path rather than bunched frame by frame.
    Each particle's lifetime is drawn uniformly from
    `lifetime * [1 - lifetime_spread, 1 + lifetime_spread]`.

    Subclasses say where a particle appears: `draw(key, t)` returns one random point.
    """

    rate: eqx.AbstractVar[Array]
    lifetime: eqx.AbstractVar[Array]
    lifetime_spread: eqx.AbstractVar[Array]
    start: eqx.AbstractVar[Array]
    stop: eqx.AbstractVar[Array]

    @abc.abstractmethod
    def draw(self, key: PRNGKeyArray, t: TimeLike) -> Point:
        """One random release position at time `t`, for the random key `key`."""
        raise NotImplementedError

    def sample(self, key: PRNGKeyArray, t: TimeLike) -> Point:
        """Deprecated: the old name of [`flowjax.AbstractEmitter.draw`][] (until the next
        release)."""
        warn_renamed(f"{type(self).__name__}.sample", f"{type(self).__name__}.draw")
        return self.draw(key, t)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # An emitter written for the last release implements `sample`: it becomes `draw`.
        if "sample" in cls.__dict__ and "draw" not in cls.__dict__:
            warn_renamed(f"{cls.__name__}.sample", f"{cls.__name__}.draw")
            cls.draw = cls.__dict__["sample"]

    def released(self, t_a: Array, t_b: Array) -> tuple[Int[Array, ""], Int[Array, ""]]:
        """The indices `[j_lo, j_hi)` of the particles released in `[t_a, t_b)`."""
        rate = error_if(
            self.rate, ~(self.rate >= 0), f"{type(self).__name__}: `rate` must be >= 0."
        )
        hi_t = jnp.minimum(t_b, self.stop)
        # Release j happens at start + (j + 1/2) / rate: half a period off the frame
        # grid when rate * dt is a whole number, so no release sits on a frame boundary
        # where round-off would decide its frame.
        j_lo = jnp.maximum(jnp.ceil((t_a - self.start) * rate - 0.5), 0.0)
        j_hi = jnp.maximum(jnp.ceil((hi_t - self.start) * rate - 0.5), 0.0)
        j_hi = jnp.maximum(j_hi, j_lo)
        return j_lo.astype(jnp.int32), j_hi.astype(jnp.int32)

    def max_per_step(self, dt: float) -> int:
        """The most particles released in one frame of length `dt` (needs concrete values)."""
        rate = np.asarray(self.rate)
        if not np.isfinite(rate) or rate < 0:
            raise ValueError(f"{type(self).__name__}: `rate` must be finite and >= 0, got {rate}.")
        return int(math.ceil(float(rate) * abs(float(dt)))) + 1


def _check_common(self, owner: str) -> None:
    for name in ("rate", "lifetime", "lifetime_spread", "start", "stop"):
        value = getattr(self, name)
        if callable(value) or isinstance(value, eqx.Module):
            # Release times are counted in closed form from a constant rate.
            raise ValueError(f"{owner}: `{name}` must be a constant scalar, not a function.")
        check_shape(name, value, (), owner)
    if is_concrete(self.rate) and not (np.isfinite(self.rate) and self.rate >= 0):
        raise ValueError(f"{owner}: `rate` must be finite and >= 0, got {self.rate}.")
    if is_concrete(self.lifetime) and not self.lifetime > 0:
        raise ValueError(
            f"{owner}: `lifetime` must be positive (inf: forever), got {self.lifetime}."
        )
    spread = self.lifetime_spread
    if is_concrete(spread) and not (0 <= spread <= 1):
        raise ValueError(f"{owner}: `lifetime_spread` must lie in [0, 1], got {spread}.")


class PointEmitter(AbstractEmitter):
    """Releases particles from one point (which may move: `position` may be a function of time).

    **Arguments:**

    - `position`: shape `(3,)`, or a function of time.
    - `rate`: particles per second.
    - `lifetime`: seconds (default `inf`).
    - `lifetime_spread`: relative spread of the lifetimes, in `[0, 1]` (default 0).
    - `start`, `stop`: the emitter is active for `start <= t < stop` (default: always
      from 0).
    """

    position: Param = eqx.field(converter=as_param)
    rate: Array = eqx.field(converter=as_param)
    lifetime: Array = eqx.field(default=math.inf, converter=as_param)
    lifetime_spread: Array = eqx.field(default=0.0, converter=as_param)
    start: Array = eqx.field(default=0.0, converter=as_param)
    stop: Array = eqx.field(default=math.inf, converter=as_param)

    def __check_init__(self):
        check_shape("position", self.position, (3,), "PointEmitter")
        _check_common(self, "PointEmitter")

    def draw(self, key: PRNGKeyArray, t: TimeLike) -> Point:
        return jnp.asarray(at_time(self.position, t))


def _perpendicular_basis(n: Array) -> tuple[Array, Array]:
    # Any unit vector not parallel to n gives a basis; pick the axis least aligned with it.
    axis = jnp.eye(3, dtype=n.dtype)[jnp.argmin(jnp.abs(n))]
    u = safe_normalize(jnp.cross(n, axis))
    return u, jnp.cross(n, u)


class DiscEmitter(AbstractEmitter):
    """Releases particles uniformly (by area) over a flat disc.

    Gates (1994), section 5.1.2: particle traces start "from a disc normal to the
    velocity at that point"; give `normal=field(center, t)` for that.

    **Arguments:**

    - `center`: shape `(3,)` (or a function of time).
    - `normal`: the disc's normal, shape `(3,)`, nonzero (normalized internally).
    - `radius`: the disc's radius.
    - `rate`, `lifetime`, `lifetime_spread`, `start`, `stop`: as
      [`flowjax.PointEmitter`][].
    """

    center: Param = eqx.field(converter=as_param)
    normal: Param = eqx.field(converter=as_param)
    radius: Param = eqx.field(converter=as_param)
    rate: Array = eqx.field(converter=as_param)
    lifetime: Array = eqx.field(default=math.inf, converter=as_param)
    lifetime_spread: Array = eqx.field(default=0.0, converter=as_param)
    start: Array = eqx.field(default=0.0, converter=as_param)
    stop: Array = eqx.field(default=math.inf, converter=as_param)

    def __check_init__(self):
        check_shape("center", self.center, (3,), "DiscEmitter")
        check_shape("normal", self.normal, (3,), "DiscEmitter")
        check_shape("radius", self.radius, (), "DiscEmitter")
        _check_common(self, "DiscEmitter")
        if is_concrete(self.normal) and not callable(self.normal):
            if not np.any(np.asarray(self.normal) != 0):
                raise ValueError("DiscEmitter: `normal` must be nonzero.")
        if is_concrete(self.radius) and not callable(self.radius) and not self.radius >= 0:
            raise ValueError(f"DiscEmitter: `radius` must be >= 0, got {self.radius}.")

    def draw(self, key: PRNGKeyArray, t: TimeLike) -> Point:
        c = jnp.asarray(at_time(self.center, t))
        n = jnp.asarray(at_time(self.normal, t))
        # Scaled by its largest component first, so a huge normal cannot overflow its square.
        n = n / jnp.maximum(jnp.max(jnp.abs(n)), tiny(n.dtype))
        n2 = jnp.sum(n * n)
        n = error_if(n, ~(n2 > tiny(n2.dtype)), "DiscEmitter: `normal` must be nonzero.")
        u, w = _perpendicular_basis(safe_normalize(n))
        k_r, k_a = jax.random.split(key)
        # sqrt of a uniform radius fraction: uniform density per unit area.
        r = at_time(self.radius, t) * jnp.sqrt(jax.random.uniform(k_r, (), c.dtype))
        a = 2.0 * jnp.pi * jax.random.uniform(k_a, (), c.dtype)
        return c + r * (jnp.cos(a) * u + jnp.sin(a) * w)


class SphereEmitter(AbstractEmitter):
    """Releases particles uniformly inside a ball (or on its surface).

    **Arguments:**

    - `center`: shape `(3,)` (or a function of time).
    - `radius`: the ball's radius.
    - `rate`, `lifetime`, `lifetime_spread`, `start`, `stop`: as
      [`flowjax.PointEmitter`][].
    - `surface`: `True` to release on the sphere, not in the ball (default `False`).
    """

    center: Param = eqx.field(converter=as_param)
    radius: Param = eqx.field(converter=as_param)
    rate: Array = eqx.field(converter=as_param)
    lifetime: Array = eqx.field(default=math.inf, converter=as_param)
    lifetime_spread: Array = eqx.field(default=0.0, converter=as_param)
    start: Array = eqx.field(default=0.0, converter=as_param)
    stop: Array = eqx.field(default=math.inf, converter=as_param)
    surface: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        check_shape("center", self.center, (3,), "SphereEmitter")
        check_shape("radius", self.radius, (), "SphereEmitter")
        _check_common(self, "SphereEmitter")
        if is_concrete(self.radius) and not callable(self.radius) and not self.radius >= 0:
            raise ValueError(f"SphereEmitter: `radius` must be >= 0, got {self.radius}.")

    def draw(self, key: PRNGKeyArray, t: TimeLike) -> Point:
        c = jnp.asarray(at_time(self.center, t))
        k_d, k_r = jax.random.split(key)
        # A normalized Gaussian vector is uniform on the sphere.
        d = safe_normalize(jax.random.normal(k_d, (3,), c.dtype), jnp.array([0.0, 0.0, 1.0]))
        frac = 1.0 if self.surface else jnp.cbrt(jax.random.uniform(k_r, (), c.dtype))
        return c + at_time(self.radius, t) * frac * d


class MeshEmitter(AbstractEmitter):
    """Releases particles uniformly (by area) over the surface of a triangle mesh.

    A face is chosen with probability proportional to its area, then a point uniformly
    inside it, so every unit of area is equally likely whatever the triangulation.

    **Arguments:**

    - `mesh`: a [`flowjax.Mesh`][] with vertices of shape `(V, 3)`.
    - `rate`, `lifetime`, `lifetime_spread`, `start`, `stop`: as
      [`flowjax.PointEmitter`][].
    """

    mesh: Mesh
    rate: Array = eqx.field(converter=as_param)
    lifetime: Array = eqx.field(default=math.inf, converter=as_param)
    lifetime_spread: Array = eqx.field(default=0.0, converter=as_param)
    start: Array = eqx.field(default=0.0, converter=as_param)
    stop: Array = eqx.field(default=math.inf, converter=as_param)

    def __check_init__(self):
        if not isinstance(self.mesh, Mesh):
            raise ValueError(
                f"MeshEmitter: `mesh` must be a flowjax.Mesh, got {type(self.mesh).__name__}."
            )
        if self.mesh.vertices.ndim != 2:
            raise ValueError("MeshEmitter: `mesh` must have vertices of shape (V, 3).")
        if self.mesh.num_faces == 0:
            raise ValueError("MeshEmitter: `mesh` has no faces.")
        _check_common(self, "MeshEmitter")

    def draw(self, key: PRNGKeyArray, t: TimeLike) -> Point:
        return sample_surface(key, self.mesh.vertices, self.mesh.faces)


class ParticleBuffer(eqx.Module):
    """A fixed-capacity set of particles: the state of a particle animation.

    Every array has the capacity as its length and a slot is in use where `alive`; so a
    buffer can be stepped inside `jit` and `lax.scan` with fixed shapes whatever the
    number of particles. Nothing is lost silently: particles that find no free slot are
    counted in `dropped` (and `overflowed` becomes true), and particles removed because
    the field gave a NaN velocity, because their step could not resolve the flow (a
    singular core) or because they left the bounding box are counted too.

    Make an empty one with `ParticleBuffer.empty(capacity)`.

    **Fields:**

    - `positions`: shape `(capacity, 3)`. A removed particle keeps its last finite position.
    - `ages`, `lifetimes`: seconds, shape `(capacity,)`.
    - `alive`: shape `(capacity,)`, bool.
    - `status`: shape `(capacity,)`, the [`flowjax.ParticleStatus`][] of each slot's last
      particle (`ALIVE` while in use, `EXPIRED`, `NONFINITE`, `UNRESOLVED` or
      `OUT_OF_BOUNDS` once removed; also `EXPIRED` for never-used slots).
    - `ids`: shape `(capacity,)`, a unique id per particle, in release order (`-1`: never
      used).
    - `emitter`: shape `(capacity,)`, the index of the emitter that released it.
    - `next_id`: the number of particles placed so far.
    - `dropped`: particles that could not be placed (buffer full, or more released in
      one frame than `max_per_step`).
    - `nonfinite`, `escaped`: particles removed for a non-finite velocity and for
      leaving the bounds.
    - `unresolved`: particles removed because their step could not resolve the flow
      (`UNRESOLVED`: they reached a singular core).
    """

    positions: Float[Array, "capacity 3"]
    ages: Float[Array, " capacity"]
    lifetimes: Float[Array, " capacity"]
    alive: Bool[Array, " capacity"]
    status: Int[Array, " capacity"]
    ids: Int[Array, " capacity"]
    emitter: Int[Array, " capacity"]
    next_id: Int[Array, ""]
    dropped: Int[Array, ""]
    nonfinite: Int[Array, ""]
    escaped: Int[Array, ""]
    unresolved: Int[Array, ""]

    @staticmethod
    def empty(capacity: int, dtype=None) -> "ParticleBuffer":
        """An empty buffer with room for `capacity` particles."""
        if isinstance(capacity, bool) or not isinstance(capacity, int | np.integer):
            raise ValueError(f"ParticleBuffer: `capacity` must be a Python int, got {capacity!r}.")
        if capacity < 1:
            raise ValueError(f"ParticleBuffer: `capacity` must be positive, got {capacity}.")
        dtype = jnp.result_type(float) if dtype is None else jnp.dtype(dtype)
        # At top level the slots are filled on the host and put on the device (eagerly,
        # each `jnp` fill compiles a program per capacity); inside a trace they are
        # operations of the program (not constants of the capacity's size).
        xp, put = (np, jax.device_put) if top_level() else (jnp, lambda a: a)
        zero = put(xp.zeros((), np.int32))
        return ParticleBuffer(
            positions=put(xp.zeros((capacity, 3), dtype)),
            ages=put(xp.zeros((capacity,), dtype)),
            lifetimes=put(xp.zeros((capacity,), dtype)),
            alive=put(xp.zeros((capacity,), bool)),
            status=put(xp.full((capacity,), int(ParticleStatus.EXPIRED), np.int32)),
            ids=put(xp.full((capacity,), -1, np.int32)),
            emitter=put(xp.full((capacity,), -1, np.int32)),
            next_id=zero,
            dropped=zero,
            nonfinite=zero,
            escaped=zero,
            unresolved=zero,
        )

    @property
    def capacity(self) -> int:
        """The number of slots."""
        return self.positions.shape[-2]

    @property
    def n_alive(self) -> Int[Array, "..."]:
        """The number of particles in use."""
        return jnp.sum(self.alive, axis=-1)

    @property
    def overflowed(self) -> Bool[Array, "..."]:
        """Whether any particle was dropped for want of room."""
        return self.dropped > 0


def _as_emitters(emitters, owner: str) -> tuple[AbstractEmitter, ...]:
    if isinstance(emitters, AbstractEmitter):
        return (emitters,)
    if isinstance(emitters, Sequence) and not isinstance(emitters, str):
        out = tuple(emitters)
        for i, e in enumerate(out):
            if not isinstance(e, AbstractEmitter):
                raise ValueError(
                    f"{owner}: `emitters[{i}]` must be an emitter, got {type(e).__name__}."
                )
        return out
    raise ValueError(
        f"{owner}: `emitters` must be an emitter or a sequence of emitters, got "
        f"{type(emitters).__name__}."
    )


def _check_buffer(buffer, owner: str) -> ParticleBuffer:
    if not isinstance(buffer, ParticleBuffer):
        raise ValueError(
            f"{owner}: `buffer` must be a flowjax.ParticleBuffer, got {type(buffer).__name__}."
        )
    if buffer.positions.ndim != 2:
        raise ValueError(f"{owner}: `buffer` must be one frame, with positions (capacity, 3).")
    return buffer


def _resolve_max_per_step(emitters, dt, max_per_step, owner: str) -> int:
    if max_per_step is not None:
        if isinstance(max_per_step, bool) or not isinstance(max_per_step, int | np.integer):
            raise ValueError(f"{owner}: `max_per_step` must be a Python int, got {max_per_step!r}.")
        if max_per_step < 0:
            raise ValueError(f"{owner}: `max_per_step` must be >= 0, got {max_per_step}.")
        return int(max_per_step)
    if not is_concrete(dt) or not all(is_concrete(e.rate) for e in emitters):
        raise ValueError(
            f"{owner}: inside `jit`, give `max_per_step` (the most particles an emitter "
            "may release in one frame), since it fixes array shapes."
        )
    return max((e.max_per_step(dt) for e in emitters), default=0)


def _emit(buffer, emitters, key, t_a, t_b, field, method, max_per_step, step_bound, kk=None):
    # `kk`: the field at every slot's position at `t_b` (the first stage of the next
    # step, as `_step` returns it), updated for the new particles; returned with the
    # buffer when given.
    dtype = buffer.positions.dtype
    if not emitters or max_per_step == 0:
        return buffer if kk is None else (buffer, kk)
    cand_pos, cand_age, cand_life, cand_valid, cand_emitter, cand_k = [], [], [], [], [], []
    j = jnp.arange(max_per_step, dtype=jnp.int32)
    for e_idx, em in enumerate(emitters):
        j_lo, j_hi = em.released(t_a, t_b)
        valid = j < (j_hi - j_lo)
        tau = em.start + ((j_lo + j).astype(dtype) + 0.5) / jnp.where(em.rate > 0, em.rate, 1.0)
        tau = jnp.where(valid, tau, t_a)
        k_pos, k_life = jax.random.split(jax.random.fold_in(key, e_idx))
        pos = jax.vmap(em.draw)(jax.random.split(k_pos, max_per_step), tau)
        remaining = (t_b - tau).astype(dtype)
        alive, unresolved = valid, jnp.zeros_like(valid)
        k_new = jnp.zeros_like(pos)
        if field is not None:
            # Carry each new particle for the part of the frame it has lived: each from
            # its own release time, so one particle per batched evaluation (there are
            # a few per frame; the buffer's particles step all at once).
            step = checked_step(method, step_bound)
            v = velocities(field)

            def carry(x, s, h, a):
                k1 = first_stage(v, x, s, method, step_bound)
                return guarded_step((v, x, k1, s, h, t_b), step, a, step_bound)

            pos, k_new, alive, unresolved = jax.vmap(carry)(pos, tau, remaining, valid)
        u = jax.random.uniform(k_life, (max_per_step,), dtype, -1.0, 1.0)
        life = em.lifetime * (1.0 + em.lifetime_spread * u)
        cand_pos.append(pos.astype(dtype))
        cand_age.append(remaining)
        cand_life.append(life.astype(dtype))
        cand_valid.append((valid, alive, unresolved))
        cand_emitter.append(jnp.full((max_per_step,), e_idx, jnp.int32))
        cand_k.append(k_new.astype(dtype))
    pos = jnp.concatenate(cand_pos)
    age = jnp.concatenate(cand_age)
    life = jnp.concatenate(cand_life)
    released = jnp.concatenate([v for v, _, _ in cand_valid])
    ok = jnp.concatenate([a for _, a, _ in cand_valid])
    unres = jnp.concatenate([u for _, _, u in cand_valid])
    emitter_idx = jnp.concatenate(cand_emitter)
    n_cand = pos.shape[0]
    capacity = buffer.capacity

    # The k-th released particle takes the k-th free slot; the rest are dropped.
    rank = jnp.cumsum(released) - 1
    free = jnp.nonzero(~buffer.alive, size=min(n_cand, capacity), fill_value=capacity)[0]
    n_free = jnp.sum(~buffer.alive)
    placed = released & (rank < n_free)
    slot = jnp.where(placed, free[jnp.clip(rank, 0, free.shape[0] - 1)], capacity)
    lost = released & ~ok
    status = jnp.where(
        unres,
        int(ParticleStatus.UNRESOLVED),
        jnp.where(
            lost,
            int(ParticleStatus.NONFINITE),
            jnp.where(age >= life, int(ParticleStatus.EXPIRED), int(ParticleStatus.ALIVE)),
        ),
    )
    n_placed = jnp.sum(placed)
    ids = buffer.next_id + jnp.cumsum(placed) - 1

    def put(arr, new):
        return arr.at[slot].set(new.astype(arr.dtype), mode="drop")

    out = ParticleBuffer(
        positions=put(buffer.positions, pos),
        ages=put(buffer.ages, age),
        lifetimes=put(buffer.lifetimes, life),
        alive=put(buffer.alive, status == int(ParticleStatus.ALIVE)),
        status=put(buffer.status, status),
        ids=put(buffer.ids, ids),
        emitter=put(buffer.emitter, emitter_idx),
        next_id=buffer.next_id + n_placed.astype(jnp.int32),
        dropped=buffer.dropped + jnp.sum(released & ~placed).astype(jnp.int32),
        nonfinite=buffer.nonfinite + jnp.sum(placed & lost & ~unres).astype(jnp.int32),
        escaped=buffer.escaped,
        unresolved=buffer.unresolved + jnp.sum(placed & unres).astype(jnp.int32),
    )
    return out if kk is None else (out, put(kk, jnp.concatenate(cand_k)))


def _overflow_beyond_max(emitters, t_a, t_b, max_per_step) -> Int[Array, ""]:
    # Particles released beyond the per-frame maximum are dropped too, and counted.
    extra = jnp.zeros((), jnp.int32)
    for em in emitters:
        j_lo, j_hi = em.released(t_a, t_b)
        extra = extra + jnp.maximum(j_hi - j_lo - max_per_step, 0)
    return extra


def emit(
    buffer: ParticleBuffer,
    emitters: AbstractEmitter | Sequence[AbstractEmitter],
    key: PRNGKeyArray,
    t: TimeLike,
    dt: TimeLike,
    field: AbstractField | None = None,
    *,
    method: str = "rk4",
    max_per_step: int | None = None,
    step_bound: float | None = STEP_BOUND,
) -> ParticleBuffer:
    """Release the particles that the emitters give off in the frame `[t, t + dt)`.

    jit-compatible (fixed shapes) and deterministic for a given `key`. New particles take
    free slots of the buffer; those that find none are counted in `buffer.dropped`.

    **Arguments:**

    - `buffer`: a [`flowjax.ParticleBuffer`][].
    - `emitters`: an emitter or a sequence of them.
    - `key`: a JAX PRNG key (use a fresh one per frame, e.g. `jax.random.fold_in`).
    - `t`, `dt`: the frame's start time and length (`dt > 0`).
    - `field`: if given, each new particle is carried by it from its release time to
      `t + dt` (one step of `method`, of the part of the frame it has lived), so the
      buffer is consistent at `t + dt`. Without it, new particles sit where released.
    - `method`: a fixed-step method of [`flowjax.advect`][].
    - `max_per_step`: the most particles one emitter may release in a frame, which fixes
      array shapes; by default `ceil(rate dt) + 1` from the emitters' (concrete) rates.
      Inside `jit` it must be given. Particles beyond it are counted as dropped.
    - `step_bound`: as [`flowjax.advect`][]: a new particle whose first (partial) step
      cannot resolve the flow is removed and counted in `unresolved`.

    **Returns:** the updated buffer, at time `t + dt` for the new particles.
    """
    owner = "emit"
    buffer = _check_buffer(buffer, owner)
    emitters = _as_emitters(emitters, owner)
    if field is not None:
        check_field(field, owner)
    if not is_fixed(method):
        raise ValueError(f"{owner}: `method` must be one of {tuple(FIXED_STEPS)}, got {method!r}.")
    dtype = buffer.positions.dtype
    t = check_time(t, "t", dtype, owner)
    dt = check_time(dt, "dt", dtype, owner)
    if is_concrete(dt) and not float(dt) > 0:
        raise ValueError(f"{owner}: `dt` must be positive, got {float(dt)}.")
    m = _resolve_max_per_step(emitters, dt, max_per_step, owner)
    step_bound = check_step_bound(step_bound, owner)
    return _emit_jit(buffer, emitters, key, t, t + dt, field, method, m, step_bound)


@filter_jit
def _emit_jit(buffer, emitters, key, t_a, t_b, field, method, max_per_step, step_bound):
    field = None if field is None else prepare(field)
    out = _emit(buffer, emitters, key, t_a, t_b, field, method, max_per_step, step_bound)
    extra = _overflow_beyond_max(emitters, t_a, t_b, max_per_step)
    return eqx.tree_at(lambda b: b.dropped, out, out.dropped + extra)


def _step(buffer, field, t, dt, method, bounds, step_bound, kk=None, t_next=None):
    # `kk`: the field at every slot's position at `t` (the last evaluation of the step
    # before); computed when not given. Returns the buffer and the field at the new
    # positions at `t_next` (default `t + dt`), the next step's first stages.
    # Every live particle steps at once through the field's batched evaluation.
    step = checked_step(method, step_bound)
    v = velocities(field)
    alive = buffer.alive
    t_next = t + dt if t_next is None else t_next
    if kk is None:
        kk = first_stage(v, buffer.positions, t, method, step_bound)
    x, kk, ok, unres = guarded_step(
        (v, buffer.positions, kk, t, dt, t_next), step, alive, step_bound
    )
    bad = alive & ~ok & ~unres
    left = ok & ~inside(x, bounds)
    ages = jnp.where(alive, buffer.ages + dt, buffer.ages)
    expired = ok & ~left & (ages >= buffer.lifetimes)
    status = jnp.where(
        unres,
        int(ParticleStatus.UNRESOLVED),
        jnp.where(
            bad,
            int(ParticleStatus.NONFINITE),
            jnp.where(
                left,
                int(ParticleStatus.OUT_OF_BOUNDS),
                jnp.where(expired, int(ParticleStatus.EXPIRED), buffer.status),
            ),
        ),
    )
    out = ParticleBuffer(
        positions=x,
        ages=ages,
        lifetimes=buffer.lifetimes,
        alive=alive & ok & ~left & ~expired,
        status=status.astype(jnp.int32),
        ids=buffer.ids,
        emitter=buffer.emitter,
        next_id=buffer.next_id,
        dropped=buffer.dropped,
        nonfinite=buffer.nonfinite + jnp.sum(bad).astype(jnp.int32),
        escaped=buffer.escaped + jnp.sum(left).astype(jnp.int32),
        unresolved=buffer.unresolved + jnp.sum(unres).astype(jnp.int32),
    )
    return out, kk


@filter_jit
def _step_jit(buffer, field, t, dt, method, bounds, step_bound):
    return _step(buffer, prepare(field), t, dt, method, bounds, step_bound)[0]


def step_particles(
    buffer: ParticleBuffer,
    field: AbstractField,
    t: TimeLike,
    dt: TimeLike,
    method: str = "rk4",
    *,
    bounds: Bounds | None = None,
    step_bound: float | None = STEP_BOUND,
) -> ParticleBuffer:
    """Advance the live particles of a buffer by one frame, from `t` to `t + dt`.

    Particles age by `dt` and are removed when their age reaches their lifetime. A
    particle whose step would be NaN or inf is removed at its last finite position and
    counted in `nonfinite`; one whose `"rk4"` step cannot resolve the flow (it reached
    a singular core: see `step_bound`) is removed where it was and counted in
    `unresolved`; one that leaves `bounds` is removed and counted in `escaped`. Never
    produces NaN, never raises for what the particles meet.

    **Arguments:**

    - `buffer`: a [`flowjax.ParticleBuffer`][].
    - `field`: any [`flowjax.AbstractField`][].
    - `t`, `dt`: the frame's start time and length.
    - `method`: a fixed-step method of [`flowjax.advect`][].
    - `bounds`: optional box `(lower, upper)`, shape `(2, 3)`.
    - `step_bound`: the largest `|dt| |grad v|` of an `"rk4"` step (default 1; `None`:
      no check), as [`flowjax.advect`][].

    **Returns:** the buffer at `t + dt`.
    """
    owner = "step_particles"
    buffer = _check_buffer(buffer, owner)
    check_field(field, owner)
    if not is_fixed(method):
        raise ValueError(f"{owner}: `method` must be one of {tuple(FIXED_STEPS)}, got {method!r}.")
    dtype = buffer.positions.dtype
    t = check_time(t, "t", dtype, owner)
    dt = check_time(dt, "dt", dtype, owner)
    bounds = check_bounds(bounds, dtype, owner)
    step_bound = check_step_bound(step_bound, owner)
    return _step_jit(buffer, field, t, dt, method, bounds, step_bound)


def animation_frame(
    field, emitters, key, t0, dt, method, bounds, max_per_step, step_bound, buffer, kk, k
):
    """Frame `k` of `simulate_particles` (from `t0 + k dt` to `t0 + (k + 1) dt`): the live
    particles step, then the frame's new particles are released (with the key
    `fold_in(key, k)`) and carried to the frame's end. `field` is prepared; `kk` is the
    field at every slot's position at the frame's start (`first_stage`, or the frame
    before's return). Returns the buffer and `kk` at the frame's end, so that a loop of
    frames evaluates the field four times per particle per frame."""
    t_a = t0 + k.astype(dt.dtype) * dt
    t_b = t0 + (k + 1).astype(dt.dtype) * dt
    buffer, kk = _step(buffer, field, t_a, dt, method, bounds, step_bound, kk, t_b)
    k_emit = jax.random.fold_in(key, k)
    buffer, kk = _emit(
        buffer, emitters, k_emit, t_a, t_b, field, method, max_per_step, step_bound, kk
    )
    extra = _overflow_beyond_max(emitters, t_a, t_b, max_per_step)
    return eqx.tree_at(lambda b: b.dropped, buffer, buffer.dropped + extra), kk


@filter_jit
def _simulate(
    field, emitters, key, buffer, t0, dt, n_steps, method, bounds, m, checkpoint, step_bound
):
    # Each step's last evaluation, the field at the new positions, is carried as the
    # next step's first stage: four evaluations per particle per frame.
    field = prepare(field)

    def body(carry, k):
        carry = animation_frame(
            field, emitters, key, t0, dt, method, bounds, m, step_bound, *carry, k
        )
        return carry, carry[0]

    kk0 = first_stage(field, buffer.positions, t0, method, step_bound)
    _, frames = scan_steps(body, (buffer, kk0), n_steps, checkpoint)
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), buffer, frames)


def simulate_particles(
    field: AbstractField,
    emitters: AbstractEmitter | Sequence[AbstractEmitter],
    key: PRNGKeyArray,
    t0: TimeLike,
    dt: TimeLike,
    n_steps: int,
    capacity: int,
    method: str = "rk4",
    *,
    bounds: Bounds | None = None,
    max_per_step: int | None = None,
    buffer: ParticleBuffer | None = None,
    checkpoint: bool | int = False,
    step_bound: float | None = STEP_BOUND,
) -> ParticleBuffer:
    """Run a particle animation: emit, advect and retire particles for `n_steps` frames.

    Gates (1994), section 5.1.2-5.1.3: "particles are advected upwards from a fluid
    source". Each frame `[t_k, t_k + dt)` first advances the live particles
    ([`flowjax.step_particles`][]) and then releases the frame's new particles
    ([`flowjax.emit`][]), carried to `t_k + dt`. The whole run is one jit-compiled
    `lax.scan` with fixed shapes, deterministic for a given `key`.

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `emitters`: an emitter or a sequence of them.
    - `key`: a JAX PRNG key.
    - `t0`, `dt`, `n_steps`: frame `k` is the state at `t0 + k dt` (`dt > 0`).
    - `capacity`: the buffer's size (ignored when `buffer` is given).
    - `method`: a fixed-step method of [`flowjax.advect`][].
    - `bounds`: optional box `(lower, upper)`, shape `(2, 3)`; particles leaving it are
      removed (and counted in `escaped`).
    - `max_per_step`: see [`flowjax.emit`][].
    - `buffer`: a buffer to continue from (default: an empty one of size `capacity`).
    - `checkpoint`: as [`flowjax.advect`][], for gradients through long runs (default
      `False`: a plain scan).
    - `step_bound`: the largest `|dt| |grad v|` of an `"rk4"` step (default 1; `None`:
      no check), as [`flowjax.advect`][]: particles that reach a singular core are
      removed there and counted in `unresolved`.

    **Returns:** a [`flowjax.ParticleBuffer`][] whose arrays have a leading frame axis
    of length `n_steps + 1` (frame 0 is the initial buffer). Check `dropped[-1]` (or
    `overflowed[-1]`) to see whether the capacity was enough, and `nonfinite[-1]`,
    `unresolved[-1]` and `escaped[-1]` for the particles removed early.

    ```python
    fountain = flowjax.DiscEmitter([0, 0, 0], [0, 0, 1], 0.1, rate=500.0, lifetime=3.0)
    frames = flowjax.simulate_particles(field, fountain, jax.random.key(0), 0.0, 1 / 30,
                                        300, capacity=2000)
    points_of_frame_10 = frames.positions[10][frames.alive[10]]
    ```
    """
    owner = "simulate_particles"
    check_field(field, owner)
    emitters = _as_emitters(emitters, owner)
    n_steps = check_n_steps(n_steps, owner)
    if not is_fixed(method):
        raise ValueError(f"{owner}: `method` must be one of {tuple(FIXED_STEPS)}, got {method!r}.")
    if buffer is None:
        buffer = ParticleBuffer.empty(capacity)
    buffer = _check_buffer(buffer, owner)
    dtype = buffer.positions.dtype
    t0 = check_time(t0, "t0", dtype, owner)
    dt = check_time(dt, "dt", dtype, owner)
    if is_concrete(dt) and not float(dt) > 0:
        raise ValueError(f"{owner}: `dt` must be positive, got {float(dt)}.")
    bounds = check_bounds(bounds, dtype, owner)
    m = _resolve_max_per_step(emitters, dt, max_per_step, owner)
    step_bound = check_step_bound(step_bound, owner)
    if n_steps == 0:
        return jax.tree.map(lambda a: a[None], buffer)
    if not isinstance(checkpoint, bool) and not (isinstance(checkpoint, int) and checkpoint >= 1):
        raise ValueError(f"{owner}: `checkpoint` must be a bool or a positive int.")
    return _simulate(
        field, emitters, key, buffer, t0, dt, n_steps, method, bounds, m, checkpoint, step_bound
    )
