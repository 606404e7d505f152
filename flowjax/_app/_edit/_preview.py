"""The editor's live preview: particle traces from a disc, an arrow grid on a plane, the
targets' seeds advected over the scene, and a particle animation from the emitters.

Everything is compiled once per scene structure: the field, the emitters and the
inspection tools are passed as arguments, so editing a value (a strength, a control
point) reuses the compiled code, and only a structural edit (a new primitive, another
quadrature order) compiles again.
"""

import dataclasses
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._advect._advect import STEP_BOUND, advect, first_stage
from ..._advect._emitters import ParticleBuffer, animation_frame
from ..._compilation import StoredJit
from ..._field._base import prepare
from ..._misc import safe_normalize
from ..._viz._sampling import _disc_frame, streamlines
from .._scene._scene import Scene


@dataclasses.dataclass(frozen=True)
class PreviewFrame:
    """What the preview shows at one moment (NumPy arrays, ready to draw).

    - `frame`, `time`: the animation frame and its time.
    - `particles`: positions of the live emitted particles, shape `(n, 3)`.
    - `traces`: streamlines from the trace disc, shape `(n_traces, steps + 1, 3)`.
    - `arrows`: arrow start and end points on the arrow plane, shape `(m, 2, 3)`.
    - `paths`: the targets' seeds advected over the scene, shape `(n_steps + 1, s, 3)`.
    - `unresolved`: emitted particles removed so far because a step could not resolve the
      flow where they were (a singular core; `flowjax.ParticleStatus.UNRESOLVED`).
    """

    frame: int
    time: float
    particles: np.ndarray
    traces: np.ndarray
    arrows: np.ndarray
    paths: np.ndarray
    unresolved: int = 0


def scene_extent(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """A box `(lower, upper)` around what the scene holds: control points, primitive
    positions, targets and emitters (at least one scene unit across)."""
    pts = [np.zeros((1, 3))]
    _field_points(scene.field, pts)
    for t in scene.targets:
        pts.append(np.asarray(t.seeds).reshape(-1, 3))
        path = getattr(t, "path", None)
        if path is not None and hasattr(path, "shape"):
            pts.append(np.asarray(path).reshape(-1, 3))
    for e in scene.emitters:
        for name in ("position", "center"):
            if hasattr(e, name) and not callable(getattr(e, name)):
                pts.append(np.asarray(getattr(e, name)).reshape(-1, 3))
    allp = np.concatenate(pts)
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    mid, half = (lo + hi) / 2, np.maximum((hi - lo).max() / 2, 0.5)
    return mid - half, mid + half


def _field_points(field, out: list) -> None:
    # Where a field's primitives sit: control points, positions, lattice boxes (not the
    # velocities a lattice stores, which are arrays of 3-vectors too).
    for f in getattr(field, "fields", ()) or ():  # superpositions
        _field_points(f, out)
    inner = getattr(field, "field", None)  # rigid motions
    if inner is not None:
        _field_points(inner, out)
    spline = getattr(field, "spline", None)
    if spline is not None and not callable(getattr(spline, "control_points", None)):
        out.append(np.asarray(spline.control_points).reshape(-1, 3))
    for name in ("position", "center"):
        v = getattr(field, name, None)
        if v is not None and not callable(v) and np.shape(v) == (3,):
            out.append(np.asarray(v).reshape(1, 3))
    grid = getattr(field, "grid", None)
    for name in ("lower", "upper"):
        v = getattr(grid, name, None)
        if v is not None and np.shape(v) == (3,):
            out.append(np.asarray(v).reshape(1, 3))


def _inspect_impl(field, t, center, radius, length, origin, normal, size, seeds, t0, dt, config):
    n_traces, trace_steps, arrow_res, n_steps = config
    field = prepare(field)
    traces = streamlines(field, center, radius, n_traces, length, t, steps=trace_steps)
    e1, e2 = _disc_frame(safe_normalize(normal, jnp.array([0.0, 0.0, 1.0], normal.dtype)))
    s = jnp.linspace(-0.5, 0.5, arrow_res, dtype=origin.dtype) * size
    grid = origin + s[:, None, None] * e1 + s[None, :, None] * e2
    grid = grid.reshape(-1, 3)
    v = field.evaluate_many(grid, t)
    speed = jnp.linalg.norm(v, axis=-1)
    # The longest arrow spans one grid cell, whatever the speeds.
    scale = size / max(arrow_res - 1, 1) / jnp.maximum(jnp.max(speed), 1e-12)
    arrows = jnp.stack([grid, grid + v * scale], axis=1)
    if seeds.shape[0] and n_steps:
        paths = advect(field, seeds, t0, dt, n_steps)
    else:
        paths = jnp.zeros((n_steps + 1, 0, 3), origin.dtype)
    return traces, arrows, paths


def _advance_impl(field, emitters, buffer, key, k0, n, t0, dt, max_per_step):
    # Frames k0 .. k0 + n - 1 of the animation `simulate_particles` runs, through its own
    # frame (the same per-frame keys, so seeking to a frame gives what playing to it
    # gives): the field prepared once, each frame's first stage the frame before's last.
    field = prepare(field)
    t_start = t0 + k0.astype(dt.dtype) * dt
    kk0 = first_stage(field, buffer.positions, t_start, "rk4", STEP_BOUND)

    def body(i, carry):
        buf, kk = carry
        return animation_frame(
            field, emitters, key, t0, dt, "rk4", None, max_per_step, STEP_BOUND, buf, kk, k0 + i
        )

    return jax.lax.fori_loop(0, n, body, (buffer, kk0))[0]


# The preview's programs are kept on disk (`flowjax._compilation.StoredJit`), so that the
# editor opens a scene of a known structure without compiling; traced with the value
# checks as NaN, so a result that is not finite is computed again by the checked twin,
# which raises the check's message.
_inspect = StoredJit(_inspect_impl, "preview-inspect")
_advance = StoredJit(_advance_impl, "preview-advance", out_like=lambda f, e, buffer, *_: buffer)
_inspect_checked = eqx.filter_jit(_inspect_impl)
_advance_checked = eqx.filter_jit(_advance_impl)


def _finite(tree: Any) -> bool:
    return all(
        bool(np.isfinite(np.asarray(x)).all())
        for x in jax.tree.leaves(tree)
        if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.inexact)
    )


def _bucket(m: int) -> int:
    # Round the per-frame release count up to a power of two, so that changing an
    # emitter's rate rarely changes an array shape (and so rarely compiles again).
    return 1 << max(int(m) - 1, 0).bit_length() if m > 0 else 0


class Preview:
    """The live preview of a scene (Gates 1994, sections 5.1.1-5.1.3): particle traces
    from a movable disc, an arrow grid on a movable plane, the targets' particles over
    the whole interval, and the emitters' particle animation, which plays, pauses and
    seeks.

    **Arguments:**

    - `scene`: the [`flowjax.Scene`][] to show.
    - `capacity`: the most emitted particles alive at once.
    - `n_traces`, `trace_steps`: streamlines from the disc, and Runge-Kutta steps each.
    - `arrow_resolution`: arrows along each side of the arrow plane.
    - `seed`: the random seed of the emitters' release positions.
    """

    def __init__(
        self,
        scene: Scene,
        *,
        capacity: int = 10_000,
        n_traces: int = 32,
        trace_steps: int = 64,
        arrow_resolution: int = 12,
        seed: int = 0,
    ):
        self.capacity = int(capacity)
        self.n_traces = int(n_traces)
        self.trace_steps = int(trace_steps)
        self.arrow_resolution = int(arrow_resolution)
        self.key = jax.random.PRNGKey(seed)
        self.frame = 0
        lo, hi = scene_extent(scene)
        dtype = jnp.result_type(float)
        size = float(np.max(hi - lo))
        first = next((t for t in scene.targets if t.seeds.shape[0]), None)
        center = np.asarray(first.seeds).mean(axis=0) if first is not None else (lo + hi) / 2
        self.disc_center = jnp.asarray(center, dtype)
        self.disc_radius = jnp.asarray(0.05 * size, dtype)
        self.trace_length = jnp.asarray(1.5 * size, dtype)
        self.plane_origin = jnp.asarray((lo + hi) / 2, dtype)
        self.plane_normal = jnp.asarray([0.0, 1.0, 0.0], dtype)
        self.plane_size = jnp.asarray(size, dtype)
        self.set_scene(scene)
        self.buffer = ParticleBuffer.empty(self.capacity)

    def set_scene(self, scene: Scene) -> None:
        """Show `scene` from now on (the particles in flight carry on in its field)."""
        self.scene = scene
        dtype = jnp.result_type(float)
        self.field = scene.field
        self.emitters = tuple(scene.emitters)
        self.t0 = jnp.asarray(scene.t0, dtype)
        self.dt = jnp.asarray(scene.output.dt, dtype)
        self.n_frames = int(scene.output.frames)
        self.seeds = jnp.asarray(scene.seeds, dtype)
        rates = [float(np.asarray(e.rate)) for e in self.emitters]
        m = max((math.ceil(r * float(self.dt)) + 1 for r in rates), default=0)
        self.max_per_step = _bucket(m)

    @property
    def time(self) -> float:
        return float(self.t0 + self.frame * self.dt)

    def inspect(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The traces, arrows and target paths in the current field, at the current time."""
        config = (self.n_traces, self.trace_steps, self.arrow_resolution, self.scene.n_steps)
        args = (
            self.field,
            self.t0 + self.frame * self.dt,
            self.disc_center,
            self.disc_radius,
            self.trace_length,
            self.plane_origin,
            self.plane_normal,
            self.plane_size,
            self.seeds,
            jnp.asarray(self.scene.t0, self.t0.dtype),
            jnp.asarray(self.scene.dt, self.t0.dtype),
            config,
        )
        out = tuple(np.asarray(x) for x in _inspect(*args))
        if not _finite(out):
            out = tuple(np.asarray(x) for x in _inspect_checked(*args))
        return out  # type: ignore[return-value]

    def step(self, n: int = 1) -> None:
        """Play `n` frames of the particle animation in the current field (wrapping to the
        first frame after the last)."""
        if self.frame + n > self.n_frames:
            self.seek(0)
            return
        self.buffer = self._run(self.buffer, self.frame, n)
        self.frame += n

    def seek(self, frame: int) -> None:
        """Go to `frame`: the particles are simulated from the first frame in the current
        field (as `flowjax.simulate_particles` would give them)."""
        frame = int(min(max(frame, 0), self.n_frames))
        self.buffer = self._run(ParticleBuffer.empty(self.capacity), 0, frame)
        self.frame = frame

    def _run(self, buffer, k0: int, n: int):
        args = (
            self.field,
            self.emitters,
            buffer,
            self.key,
            jnp.asarray(k0, jnp.int32),
            jnp.asarray(n, jnp.int32),
            self.t0,
            self.dt,
            self.max_per_step,
        )
        out = _advance(*args)
        if not _finite(out):
            out = _advance_checked(*args)
        return out

    def particles(self) -> np.ndarray:
        """The live particles' positions, shape `(n, 3)`."""
        alive = np.asarray(self.buffer.alive)
        return np.asarray(self.buffer.positions)[alive]

    def snapshot(self) -> PreviewFrame:
        """Everything the preview shows now."""
        traces, arrows, paths = self.inspect()
        unresolved = int(np.asarray(self.buffer.unresolved))
        return PreviewFrame(
            self.frame, self.time, self.particles(), traces, arrows, paths, unresolved
        )
