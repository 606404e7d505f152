"""Frame-by-frame advection: a stepper that carries from one call to the next what the
next frame reuses, so that a loop of one-frame calls costs what one many-frame call does."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from .._custom_types import TimeLike
from .._field._base import AbstractField, prepare
from .._misc import filter_jit
from ._advect import (
    FIXED_STEPS,
    STEP_BOUND,
    Bounds,
    ParticleStatus,
    check_bounds,
    check_field,
    check_positions,
    check_step_bound,
    check_time,
    first_stage,
    initial_status,
    inside,
    is_fixed,
    particle_frame,
)
from ._step import velocities


class ParticleState(eqx.Module):
    """The particles of a [`flowjax.ParticleStepper`][] at one frame.

    **Fields:**

    - `positions`: shape `(N, 3)`. A stopped particle keeps the position it stopped at.
    - `status`: shape `(N,)`, a [`flowjax.ParticleStatus`][] code: `ALIVE` while it is
      advected, else why it stopped (`NONFINITE`, `UNRESOLVED`, `OUT_OF_BOUNDS`).
    - `frame`: the frame index `k`, from 0 at [`flowjax.ParticleStepper.init`][].
    - `time`: the frame's time, `t0 + k dt`.
    - `stage`: shape `(N, 3)`, the field at `positions` at `time`: the next frame's first
      RK4 stage, computed as the last evaluation of the frame before (zeros for the
      methods that do not reuse it: all but `"rk4"` with a `step_bound`).
    """

    positions: Float[Array, "N 3"]
    status: Int[Array, " N"]
    frame: Int[Array, ""]
    time: Float[Array, ""]
    stage: Float[Array, "N 3"]

    @property
    def alive(self) -> Array:
        """Shape `(N,)`: whether each particle is still advected."""
        return self.status == int(ParticleStatus.ALIVE)


class ParticleStepper(eqx.Module):
    """Advance particles one frame per call: the loop of an interactive preview, a game
    engine or a renderer's frame handler, where each frame is drawn before the next is
    known.

    `stepper.step(state)` computes exactly the frame that [`flowjax.advect_particles`][]
    computes for the same `field`, `t0`, `dt`, `method`, `bounds` and `step_bound` (to
    round-off: the compiler may fuse a one-frame program differently), with the same
    per-particle status, and at its cost per frame. A loop of `advect(field, x, t, dt,
    1)` calls pays twice per frame for what a many-frame call does once: the field's
    preparation (a turbulence field's table of overlapped cells, the checks of constant
    parameters) and the first RK4 stage, the velocity at the frame's start, which a run
    takes from the frame before (5 evaluations of the field per frame instead of 4).
    The stepper prepares the field once, when it is made, and the state carries the
    first stage (`ParticleState.stage`) from one call to the next.

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][]; it is prepared
      ([`flowjax.prepare`][]) once, here.
    - `t0`, `dt`: the time of frame 0 and the length of a frame. Frame `k` is at
      `t0 + k dt`, computed from `k` (not accumulated), as in `advect`.
    - `method`: a fixed-step method of [`flowjax.advect`][] (`"rk4"`, `"midpoint"`,
      `"heun"`, `"euler"`).
    - `bounds`: optional box `(lower, upper)`, shape `(2, 3)`: a particle that leaves it
      stops, flagged `OUT_OF_BOUNDS`.
    - `step_bound`: the largest `|dt| |grad v|` of an `"rk4"` step (default 1; `None`:
      no check), as in [`flowjax.advect`][].
    - `dtype`: the floating-point type of the times and positions (default JAX's
      default float: float32 unless float64 is enabled).

    Nothing a particle meets raises: as in `advect_particles`, a particle whose step
    would be NaN or inf stops at its last finite position (`NONFINITE`), one whose step
    cannot resolve the flow (a singular core) stops before it (`UNRESOLVED`).

    After changing the field (a new stepper, say with a dragged control point), start
    again from the current positions with `init`, so the carried stage is the new
    field's: `state = new_stepper.init(state.positions, state.frame)`. A stepper of the
    same structure reuses the compiled programs.

    ```python
    stepper = flowjax.ParticleStepper(field, t0=0.0, dt=1 / 30, bounds=([-5] * 3, [5] * 3))
    state = stepper.init(x0)
    for _ in range(300):
        state = stepper.step(state)
        draw(state.positions[state.alive])
    ```
    """

    field: AbstractField
    t0: Float[Array, ""]
    dt: Float[Array, ""]
    bounds: Float[Array, "2 3"] | None
    method: str = eqx.field(static=True)
    step_bound: float | None = eqx.field(static=True)

    def __init__(
        self,
        field: AbstractField,
        t0: TimeLike,
        dt: TimeLike,
        method: str = "rk4",
        *,
        bounds: Bounds | None = None,
        step_bound: float | None = STEP_BOUND,
        dtype=None,
    ):
        owner = "ParticleStepper"
        check_field(field, owner)
        if not isinstance(method, str) or not is_fixed(method):
            raise ValueError(
                f"{owner}: `method` must be one of {tuple(FIXED_STEPS)} (the adaptive "
                f"methods step by error, not by frame: use flowjax.advect), got {method!r}."
            )
        dtype = jnp.result_type(float) if dtype is None else jnp.dtype(dtype)
        self.t0 = check_time(t0, "t0", dtype, owner)
        self.dt = check_time(dt, "dt", dtype, owner)
        self.bounds = check_bounds(bounds, dtype, owner)
        self.method = method
        self.step_bound = check_step_bound(step_bound, owner)
        self.field = _prepared(field)

    def init(self, positions: Float[ArrayLike, "N 3"], frame: int | Int[ArrayLike, ""] = 0):
        """The particles at `positions` at frame `frame` (default 0, the time `t0`):
        `ALIVE` inside the bounds, `OUT_OF_BOUNDS` outside. Evaluates the field once
        there (the first frame's first stage).

        **Returns:** a [`flowjax.ParticleState`][].
        """
        owner = "ParticleStepper.init"
        x = check_positions(positions, owner)
        if x.ndim != 2:
            raise ValueError(f"{owner}: `positions` must have shape (N, 3), got {x.shape}.")
        frame = jnp.asarray(frame)
        if frame.shape != () or not jnp.issubdtype(frame.dtype, jnp.integer):
            raise ValueError(f"{owner}: `frame` must be an integer, got {frame!r}.")
        return _init(self, x.astype(self.dt.dtype), frame.astype(jnp.int32))

    def step(self, state: ParticleState) -> ParticleState:
        """The particles one frame later (jit-compiled once per stepper structure and
        number of particles).

        **Returns:** a [`flowjax.ParticleState`][].
        """
        if not isinstance(state, ParticleState):
            raise ValueError(
                "ParticleStepper.step: `state` must be a flowjax.ParticleState (from "
                f"ParticleStepper.init), got {type(state).__name__}."
            )
        return _step(self, state)


@filter_jit
def _prepared(field):
    return prepare(field)


@filter_jit
def _init(stepper: ParticleStepper, x, frame):
    status = initial_status(inside(x, stepper.bounds))
    time = stepper.t0 + frame.astype(stepper.dt.dtype) * stepper.dt
    v = velocities(stepper.field)
    stage = first_stage(v, x, time, stepper.method, stepper.step_bound)
    return ParticleState(positions=x, status=status, frame=frame, time=time, stage=stage)


@filter_jit
def _step(stepper: ParticleStepper, state: ParticleState):
    v = velocities(stepper.field)
    x, stage, status = particle_frame(
        v,
        stepper.method,
        stepper.step_bound,
        stepper.bounds,
        stepper.t0,
        stepper.dt,
        state.positions,
        state.stage,
        state.status,
        state.frame,
    )
    frame = state.frame + 1
    time = stepper.t0 + frame.astype(stepper.dt.dtype) * stepper.dt
    return ParticleState(positions=x, status=status, frame=frame, time=time, stage=stage)
