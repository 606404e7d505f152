"""What the animator asks for: target paths, regions to reach or avoid, and regularizers.

Every term turns into a vector of residuals `r`, and the fit minimises `sum_terms weight *
mean(r^2)`. Distances are in scene units.
"""

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._field._base import AbstractField, sample
from .._field._regions import AbstractRegion, as_region
from .._misc import as_inexact, is_concrete
from .._spline._bspline import BSpline

_EPS = 1e-12


def _safe_len(v: Array) -> Array:
    return jnp.sqrt(jnp.sum(v * v, axis=-1) + _EPS)


def point_polyline_offset(x: Float[Array, "3"], path: Float[Array, "k 3"]) -> Float[Array, "3"]:
    """The vector from the nearest point of the polyline through `path` to `x`.

    The nearest segment is found from the values alone, and the offset is then formed
    from that segment: the same value and derivatives (the choice is locally constant),
    but a derivative costs one segment instead of all of them (in a fit's forward-mode
    Jacobian, a tangent per parameter for every segment and trajectory point made the
    target cost as much as the advection).
    """

    def to_segments(x, path):
        a, ab = path[:-1], path[1:] - path[:-1]
        s = jnp.clip(jnp.sum((x - a) * ab, -1) / (jnp.sum(ab * ab, -1) + _EPS), 0.0, 1.0)
        return x - a - s[..., None] * ab

    off = to_segments(jax.lax.stop_gradient(x), jax.lax.stop_gradient(path))
    i = jnp.argmin(jnp.sum(off * off, -1))
    return to_segments(x, jax.lax.dynamic_slice_in_dim(path, i, 2))[0]


def point_polyline_distance(x: Float[Array, "3"], path: Float[Array, "k 3"]) -> Float[Array, ""]:
    """Distance from `x` to the polyline through the points of `path`."""
    return _safe_len(point_polyline_offset(x, path))


def resample_polyline(path: np.ndarray, n: int) -> np.ndarray:
    """`n` points evenly spaced by arc length along a polyline (NumPy, at set-up time)."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, path[:, i]) for i in range(3)], axis=1)


def _check_seeds(seeds, owner: str) -> Array:
    # Host values are put on the device as they are (`as_inexact`: no conversion program).
    seeds = (
        as_inexact(seeds) if isinstance(seeds, np.ndarray | list | tuple) else jnp.asarray(seeds)
    )
    if seeds.ndim != 2 or seeds.shape[1] != 3 or seeds.shape[0] < 1:
        raise ValueError(f"{owner}: `seeds` must have shape (n, 3), n >= 1, got {seeds.shape}.")
    if not jnp.issubdtype(seeds.dtype, jnp.floating):
        seeds = seeds.astype(jnp.result_type(float))
    return seeds


def _at_times(traj: Float[Array, "f n 3"], frame_times: Array, times: Array) -> Array:
    """Positions at arbitrary `times`, linear between frames: shape `(len(times), n, 3)`."""
    dt = frame_times[1] - frame_times[0]
    u = (times - frame_times[0]) / dt
    i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, traj.shape[0] - 2)
    w = (u - i)[:, None, None]
    return (1.0 - w) * traj[i] + w * traj[i + 1]


class AbstractTarget(eqx.Module):
    """A goal for a set of particles released at `seeds` at the start of the fit."""

    seeds: eqx.AbstractVar[Float[Array, "n 3"]]
    weight: eqx.AbstractVar[float]
    name: eqx.AbstractVar[str]

    @abc.abstractmethod
    def offsets(self, traj: Float[Array, "f n 3"], frame_times: Float[Array, " f"]) -> Array:
        """Residual vectors, shape `(m, d)`: row `i` points from where a particle should be
        to where it is, so its length is the `i`-th distance. Least-squares solvers see
        every component, which keeps the Jacobian informative (a distance alone has
        rank one per row)."""
        raise NotImplementedError

    def distances(self, traj: Float[Array, "f n 3"], frame_times: Float[Array, " f"]) -> Array:
        """Non-negative distances (scene units) whose mean square is this target's loss."""
        return jnp.linalg.norm(self.offsets(traj, frame_times), axis=-1)

    @property
    @abc.abstractmethod
    def size(self) -> float:
        """The length errors are made relative to (a path's diameter, a region's size)."""
        raise NotImplementedError

    def last_time(self) -> float | None:
        """The latest time this target needs simulated, if it fixes one."""
        return None

    def particle_of_rows(self, n_rows: int) -> np.ndarray:
        """The particle (an index into `seeds`) each row of `offsets` belongs to, so that a
        fit can say which particles missed. Every built-in target orders its rows with the
        particles varying fastest, row `i` belonging to particle `i % n` (the default); a
        target that orders them otherwise overrides this."""
        return np.arange(n_rows) % self.seeds.shape[0]


class PathTarget(AbstractTarget):
    """Particles released at `seeds` should follow a path drawn by the animator.

    **Timed** (`times` given, one per path point: keyframes): each particle should be at
    `path[k]` at time `times[k]`; the residual is the time-aligned trajectory error.

    **Time-free** (`times=None`): only the shape matters. Two terms: every trajectory
    point during `window` should be near the path (distance to the polyline), and
    every one of `coverage_samples` points spread evenly along the path should be near
    some point of *each* particle's trajectory, which rewards covering the whole path
    rather than staying near one part of it.

    **Arguments:**

    - `path`: shape `(k, 3)`, `k >= 2`: a polyline; or a [`flowjax.BSpline`][], sampled
      at `path_samples` evenly spaced parameter values (with `times`, give one time per
      sample).
    - `seeds`: shape `(n, 3)`: where this target's particles start.
    - `times`: optional, shape `(k,)`, increasing.
    - `window`: for time-free targets, `(t_start, t_end)` of the part of the
      trajectories that should lie on the path; default: all of it.
    - `weight`: this target's weight in the loss.
    - `coverage`: weight of the coverage term relative to the distance term.
    - `coverage_samples`: points along the path for the coverage term.
    - `size`: the length errors are made relative to; default the path's diameter
      (largest distance between two of its points).
    - `name`: used in reports.
    """

    path: Float[Array, "k 3"]
    seeds: Float[Array, "n 3"]
    times: Float[Array, " k"] | None
    window: tuple[float, float] | None = eqx.field(static=True)
    weight: float = eqx.field(static=True)
    coverage: float = eqx.field(static=True)
    samples: Float[Array, "m 3"]
    name: str = eqx.field(static=True)
    size_override: float | None = eqx.field(static=True)

    def __init__(
        self,
        path: Float[ArrayLike, "k 3"],
        seeds: Float[ArrayLike, "n 3"],
        times: Float[ArrayLike, " k"] | None = None,
        *,
        window: tuple[float, float] | None = None,
        weight: float = 1.0,
        coverage: float = 1.0,
        coverage_samples: int = 32,
        path_samples: int = 64,
        size: float | None = None,
        name: str = "path",
    ):
        if isinstance(path, BSpline):
            lo, hi = path.domain
            path = path.evaluate(jnp.linspace(lo, hi, path_samples))
        path = np.asarray(path, dtype=float)
        if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 2:
            raise ValueError(
                f"PathTarget: `path` must have shape (k, 3), k >= 2, got {path.shape}."
            )
        if not np.all(np.isfinite(path)):
            raise ValueError("PathTarget: `path` holds NaN or inf.")
        self.seeds = _check_seeds(seeds, "PathTarget")
        dtype = self.seeds.dtype
        if times is not None:
            tn = np.asarray(times, dtype=float)
            if tn.shape != (path.shape[0],):
                raise ValueError(
                    f"PathTarget: `times` must have one time per path point, shape "
                    f"({path.shape[0]},), got {tn.shape}."
                )
            if np.any(np.diff(tn) <= 0) or not np.all(np.isfinite(tn)):
                raise ValueError("PathTarget: `times` must be finite and strictly increasing.")
            self.times = as_inexact(tn, dtype)
        else:
            self.times = None
        if window is not None and not (len(window) == 2 and window[0] < window[1]):
            raise ValueError(f"PathTarget: `window` must be (t_start, t_end), got {window}.")
        if weight < 0 or coverage < 0:
            raise ValueError("PathTarget: `weight` and `coverage` must be non-negative.")
        self.path = as_inexact(np.asarray(path), dtype)
        self.window = None if window is None else (float(window[0]), float(window[1]))
        self.weight = float(weight)
        self.coverage = float(coverage)
        self.samples = as_inexact(resample_polyline(path, int(coverage_samples)), dtype)
        if size is not None and not size > 0:
            raise ValueError(f"PathTarget: `size` must be positive, got {size}.")
        self.size_override = None if size is None else float(size)
        self.name = name

    @property
    def size(self) -> float:
        if self.size_override is not None:
            return self.size_override
        p = np.asarray(self.path)
        return float(np.max(np.linalg.norm(p[:, None] - p[None], axis=-1)))

    def last_time(self) -> float | None:
        if self.times is not None:
            return float(np.asarray(self.times)[-1])
        return None if self.window is None else self.window[1]

    def offsets(self, traj, frame_times):
        if self.times is not None:
            pos = _at_times(traj, frame_times, self.times)  # (k, n, 3)
            return (pos - self.path[:, None, :]).reshape(-1, 3)
        if self.window is None:
            mask = jnp.ones(frame_times.shape, bool)
        else:
            mask = (frame_times >= self.window[0]) & (frame_times <= self.window[1])
        near = jax.vmap(jax.vmap(lambda x: point_polyline_offset(x, self.path)))(traj)
        # Frames outside the window contribute zero, with the count kept fixed.
        near = jnp.where(mask[:, None, None], near, 0.0).reshape(-1, 3)
        big = jnp.asarray(1e10, traj.dtype)

        def cover(q):  # from path sample q to each particle's nearest in-window point
            d2 = jnp.where(mask[:, None], jnp.sum((traj - q) ** 2, -1), big)  # (f, n)
            i = jnp.argmin(d2, axis=0)
            return traj[i, jnp.arange(traj.shape[1])] - q  # (n, 3)

        covered = jax.vmap(cover)(self.samples).reshape(-1, 3)
        return jnp.concatenate([near, jnp.sqrt(self.coverage) * covered])


class ReachTarget(AbstractTarget):
    """Particles released at `seeds` should be inside `region` at `time` (the bucket).

    The residual is how far outside the region each particle is (zero inside).

    **Arguments:**

    - `region`: a [`flowjax.Sphere`][] or [`flowjax.Box`][].
    - `seeds`: shape `(n, 3)`.
    - `time`: when; default the end of the simulated interval.
    - `weight`, `name`: as for [`flowjax.PathTarget`][].
    """

    region: AbstractRegion
    seeds: Float[Array, "n 3"]
    time: float | None = eqx.field(static=True)
    weight: float = eqx.field(static=True)
    name: str = eqx.field(static=True)

    def __init__(self, region, seeds, time=None, *, weight=1.0, name="reach"):
        self.region = as_region(region, "ReachTarget")
        self.seeds = _check_seeds(seeds, "ReachTarget")
        self.time = None if time is None else float(time)
        self.weight = float(weight)
        self.name = name

    @property
    def size(self) -> float:
        return float(self.region.size)

    def last_time(self) -> float | None:
        return self.time

    def offsets(self, traj, frame_times):
        if self.time is None:
            pos = traj[-1]
        else:
            pos = _at_times(traj, frame_times, jnp.asarray([self.time], traj.dtype))[0]
        return jnp.maximum(jax.vmap(self.region.signed_distance)(pos), 0.0)[:, None]


class AvoidTarget(AbstractTarget):
    """Particles released at `seeds` should stay at least `margin` outside `region`.

    The residual is the penetration depth (plus margin) at every frame.

    **Arguments:**

    - `region`: a [`flowjax.Sphere`][] or [`flowjax.Box`][].
    - `seeds`: shape `(n, 3)`.
    - `margin`: clearance in scene units.
    - `weight`, `name`: as for [`flowjax.PathTarget`][].
    """

    region: AbstractRegion
    seeds: Float[Array, "n 3"]
    margin: float = eqx.field(static=True)
    weight: float = eqx.field(static=True)
    name: str = eqx.field(static=True)

    def __init__(self, region, seeds, margin=0.0, *, weight=1.0, name="avoid"):
        self.region = as_region(region, "AvoidTarget")
        self.seeds = _check_seeds(seeds, "AvoidTarget")
        if margin < 0:
            raise ValueError(f"AvoidTarget: `margin` must be >= 0, got {margin}.")
        self.margin = float(margin)
        self.weight = float(weight)
        self.name = name

    @property
    def size(self) -> float:
        return float(self.region.size)

    def offsets(self, traj, frame_times):
        sd = jax.vmap(jax.vmap(self.region.signed_distance))(traj)
        return jnp.maximum(self.margin - sd, 0.0).reshape(-1, 1)


class AbstractRegularizer(eqx.Module):
    """A penalty on the field itself, independent of particles."""

    weight: eqx.AbstractVar[float]

    @abc.abstractmethod
    def residuals(self, field: AbstractField) -> Array:
        raise NotImplementedError


def _selected(where: Callable, field: AbstractField, owner: str) -> Array:
    try:
        leaf = where(field)
    except Exception as e:  # a wrong selector is a user error; say which
        raise ValueError(f"{owner}: `where` could not select from the field: {e}") from e
    return jnp.asarray(leaf)


class Smoothness(AbstractRegularizer):
    """Penalize bends between consecutive control points: second differences of
    `where(field)` (an `(n, 3)` array such as `spline.control_points`).

    **Arguments:**

    - `where`: selects the control points from the field.
    - `weight`: weight in the loss.
    """

    where: Callable = eqx.field(static=True)
    weight: float = eqx.field(static=True, default=1.0)

    def residuals(self, field):
        p = _selected(self.where, field, "Smoothness")
        if p.ndim != 2 or p.shape[0] < 3:
            raise ValueError("Smoothness: `where` must select an (n >= 3, d) array.")
        return (p[2:] - 2 * p[1:-1] + p[:-2]).reshape(-1)


class Magnitude(AbstractRegularizer):
    """Penalize the size of parameters (strengths, moments): `where(field) - reference`.

    **Arguments:**

    - `where`: selects an array from the field.
    - `reference`: the value that costs nothing; default zero.
    - `weight`: weight in the loss.
    """

    where: Callable = eqx.field(static=True)
    weight: float = eqx.field(static=True, default=1.0)
    reference: float = eqx.field(static=True, default=0.0)

    def residuals(self, field):
        return (_selected(self.where, field, "Magnitude") - self.reference).reshape(-1)


class KineticEnergy(AbstractRegularizer):
    """Penalize kinetic energy: the mean of `|v|^2` over `points` at time `t`.

    **Arguments:**

    - `points`: shape `(m, 3)`, e.g. a coarse grid over the scene.
    - `t`: the time.
    - `weight`: weight in the loss.
    """

    points: Float[Array, "m 3"] = eqx.field(converter=jnp.asarray)
    t: float = eqx.field(static=True, default=0.0)
    weight: float = eqx.field(static=True, default=1.0)

    def __check_init__(self):
        if jnp.ndim(self.points) != 2 or jnp.shape(self.points)[1] != 3:
            raise ValueError("KineticEnergy: `points` must have shape (m, 3).")
        if is_concrete(self.points) and not np.all(np.isfinite(np.asarray(self.points))):
            raise ValueError("KineticEnergy: `points` hold NaN or inf.")

    def residuals(self, field):
        return sample(field, self.points, self.t).reshape(-1)
