"""Particle advection: trajectories of `dx/dt = v(x, t)` (Gates 1994, sections 5.1.2-5.1.3)."""

import enum
import math
from collections.abc import Callable
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._custom_types import TimeLike
from .._field._base import AbstractField, prepare
from .._loop import Checkpoint, scan_steps
from .._misc import error_if, filter_jit, is_concrete
from ._step import (
    euler_step,
    heun_step,
    midpoint_step,
    rk4_step,
    rk4_step_checked,
    velocities,
)

FIXED_STEPS: dict[str, Callable] = {
    "euler": euler_step,
    "midpoint": midpoint_step,
    "heun": heun_step,
    "rk4": rk4_step,
}
# diffrax is imported when an adaptive method is first used (it adds a noticeable part of
# `import flowjax`, which every command pays, fitting or not).
_ADAPTIVE_SOLVERS: dict[str, str] = {
    "adaptive": "Tsit5",
    "tsit5": "Tsit5",
    "dopri5": "Dopri5",
    "dopri8": "Dopri8",
    "bosh3": "Bosh3",
}
METHODS = tuple(FIXED_STEPS) + tuple(_ADAPTIVE_SOLVERS)

Method = (
    Literal["rk4", "euler", "midpoint", "heun", "adaptive", "tsit5", "dopri5", "dopri8", "bosh3"]
    | Any  # a diffrax solver object
)
Bounds = tuple[Float[ArrayLike, "3"], Float[ArrayLike, "3"]] | Float[ArrayLike, "2 3"]
# The default bound on a step's disagreement, about `|dt| |grad v|` (`pair_disagreement`):
# at 1 the step is as long as the flow's local time scale. Measured at dt = 1/30 on the
# singular primitives: the particles a unit source keeps are within 0.7% of the exact
# path over 30 frames; a sink's are stopped at most 1.7 frames before they would reach
# the centre; a unit vortex's keep turning up to about 1 radian per frame.
STEP_BOUND = 1.0


class ParticleStatus(enum.IntEnum):
    """Why a particle stopped: the `status` codes of [`flowjax.Trajectories`][] and buffers.

    - `ALIVE` (0): still being advected.
    - `NONFINITE` (1): a step produced NaN or inf (the field returned a non-finite
      velocity); the particle is frozen at its last finite position.
    - `OUT_OF_BOUNDS` (2): the particle left the bounding box; it is frozen at the first
      position found outside.
    - `SOLVER_FAILED` (3): the adaptive solver gave up (too many steps, or a step size
      that collapsed, usually a non-finite velocity); frozen at the last frame it reached.
    - `EXPIRED` (4): an emitted particle outlived its lifetime (particle buffers only).
    - `UNRESOLVED` (5): the RK4 step could not resolve the flow around the particle: its
      velocities of one instant (stages 2 and 3 at the half step; stage 4 and the
      velocity at the new position at the end) disagree by more than `step_bound`, an
      estimate of `|dt| |grad v|`. In practice the particle entered
      the singular core of a source, sink, dipole or vortex with `core_radius = 0` (a
      sink of strength `m` swallows a particle from distance `r0` at `t = r0^3 / (3 m)`),
      or the field changes too sharply for the frame step `dt`. The step is not taken:
      the particle is frozen where it was, instead of being thrown out of the far side.
      Give the primitive a core radius, or take smaller steps.
    """

    ALIVE = 0
    NONFINITE = 1
    OUT_OF_BOUNDS = 2
    SOLVER_FAILED = 3
    EXPIRED = 4
    UNRESOLVED = 5


# -- argument checking (trace time) --------------------------------------------------------


def check_field(field: Any, owner: str) -> None:
    if not isinstance(field, AbstractField):
        raise ValueError(f"{owner}: `field` must be a flowjax field, got {type(field).__name__}.")


def check_positions(positions: Any, owner: str) -> Float[Array, "..."]:
    x = jnp.asarray(positions)
    if x.ndim not in (1, 2) or x.shape[-1] != 3:
        raise ValueError(f"{owner}: `positions` must have shape (3,) or (N, 3), got {x.shape}.")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
        bad = np.argwhere(~np.isfinite(np.asarray(x).reshape(-1, 3)).all(axis=-1))[0, 0]
        raise ValueError(f"{owner}: `positions` holds NaN or inf (first at particle {bad}).")
    return x


def check_n_steps(n_steps: Any, owner: str) -> int:
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 0:
        raise ValueError(
            f"{owner}: `n_steps` must be a non-negative Python int (it fixes the output "
            f"shape), got {n_steps!r}."
        )
    return int(n_steps)


def is_fixed(method: Any) -> bool:
    """Whether `method` names one of flowjax's fixed steps (one step per frame)."""
    return isinstance(method, str) and method in FIXED_STEPS


def check_method(method: Any, owner: str) -> "str | diffrax.AbstractSolver":  # noqa: F821
    if isinstance(method, str):
        if method not in METHODS:
            raise ValueError(f"{owner}: `method` must be one of {METHODS}, got {method!r}.")
        return method
    import diffrax

    if not isinstance(method, diffrax.AbstractSolver):
        raise ValueError(
            f"{owner}: `method` must be one of {METHODS} or a diffrax solver (for example "
            f"`diffrax.Tsit5()`), got {type(method).__name__}."
        )
    return method


def check_controller(controller: Any, method: Any, owner: str):
    """`stepsize_controller`: `None`, or a diffrax step-size controller for a diffrax
    solver (the fixed steps take one step per frame and have none)."""
    if controller is None:
        return None
    import diffrax

    if not isinstance(controller, diffrax.AbstractStepSizeController):
        raise ValueError(
            f"{owner}: `stepsize_controller` must be a diffrax step-size controller (for "
            f"example `diffrax.PIDController(rtol=1e-6, atol=1e-6)`), got "
            f"{type(controller).__name__}."
        )
    if is_fixed(method):
        raise ValueError(
            f"{owner}: `stepsize_controller` is for the adaptive methods and diffrax "
            f"solvers; the fixed step {method!r} takes one step per frame."
        )
    return controller


def check_checkpoint(checkpoint: Any, owner: str) -> Checkpoint:
    if isinstance(checkpoint, bool):
        return checkpoint
    if isinstance(checkpoint, int | np.integer) and checkpoint >= 1:
        return int(checkpoint)
    raise ValueError(
        f"{owner}: `checkpoint` must be True, False or a positive number of checkpoints, "
        f"got {checkpoint!r}."
    )


def check_step_bound(step_bound: Any, owner: str) -> float | None:
    if step_bound is None:
        return None
    if (
        isinstance(step_bound, bool)
        or not isinstance(step_bound, int | float | np.integer | np.floating)
        or not (0 < float(step_bound) < math.inf)
    ):
        raise ValueError(
            f"{owner}: `step_bound` must be a positive number (or None: no check), got "
            f"{step_bound!r}."
        )
    return float(step_bound)


def check_time(value: Any, name: str, dtype, owner: str) -> Float[Array, ""]:
    # Host values are checked and converted on the host (eagerly, `jnp.asarray` and
    # `astype` would each compile a program).
    host = isinstance(value, float | int | np.ndarray | np.generic)
    arr = np.asarray(value) if host else jnp.asarray(value)
    if arr.shape != ():
        raise ValueError(f"{owner}: `{name}` must be a scalar, got shape {arr.shape}.")
    if is_concrete(arr) and not np.isfinite(np.asarray(arr)):
        raise ValueError(f"{owner}: `{name}` must be finite, got {value!r}.")
    if host:
        return jax.device_put(arr.astype(jax.dtypes.canonicalize_dtype(dtype)))
    return arr.astype(dtype)


def check_bounds(bounds: Any, dtype, owner: str) -> Float[Array, "2 3"] | None:
    if bounds is None:
        return None
    try:
        b = jnp.asarray(bounds, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{owner}: `bounds` must be (lower, upper) corners, shape (2, 3).") from e
    if b.shape != (2, 3):
        raise ValueError(
            f"{owner}: `bounds` must be (lower, upper) corners, shape (2, 3), got {b.shape}."
        )
    if is_concrete(b):
        bn = np.asarray(b)
        if not np.all(bn[0] < bn[1]):
            raise ValueError(
                f"{owner}: `bounds` must have lower < upper on every axis, got lower "
                f"{bn[0].tolist()} and upper {bn[1].tolist()}."
            )
    return b


def inside(x: Float[Array, "*n 3"], bounds: Float[Array, "2 3"] | None) -> Bool[Array, "*n"]:
    """Whether each point of `x` lies in the box `bounds` (every point does without one)."""
    if is_concrete(x) and (bounds is None or is_concrete(bounds)):  # on the host
        if bounds is None:
            return jax.device_put(np.ones(x.shape[:-1], bool))
        xn, bn = np.asarray(x), np.asarray(bounds)
        return jax.device_put(np.all((xn >= bn[0]) & (xn <= bn[1]), axis=-1))
    if bounds is None:
        return jnp.ones(x.shape[:-1], bool)
    return jnp.all((x >= bounds[0]) & (x <= bounds[1]), axis=-1)


# -- the time loop -------------------------------------------------------------------------


def _frame_times(t0, dt, n_steps):
    # Times from the frame index (not accumulated) so that frame k is exactly t0 + k dt
    # however long the run.
    return t0 + dt * jnp.arange(n_steps + 1, dtype=dt.dtype)


@filter_jit
def _advect_fixed(field, x0, t0, dt, n_steps: int, method: str, checkpoint: Checkpoint, step_bound):
    # Every stage evaluates all particles at once through the step engine (`_step`), so
    # the field's batched kernels apply; the step's arithmetic is the same per particle.
    v = velocities(prepare(field))
    alive = int(ParticleStatus.ALIVE)

    if method == "rk4" and step_bound is not None:
        # An unresolved step is not taken, and the particle stays where it is for good.
        # Only `where`s, no custom derivative rule: forward mode (the fits' Jacobians)
        # works, and a frozen particle passes on the derivatives of its last position.
        def body(carry, k):
            x, k1, stopped = carry
            t = t0 + k.astype(dt.dtype) * dt
            t_next = t0 + (k + 1).astype(dt.dtype) * dt
            h = jnp.where(stopped, jnp.zeros_like(dt), dt)[:, None]
            x_new, k_end, d = rk4_step_checked(v, x, k1, t, dt, t_next, h)
            stopped = stopped | (d > step_bound)
            x = jnp.where(stopped[:, None], x, x_new)
            return (x, k_end, stopped), x

        carry0 = (x0, v(x0, t0), jnp.zeros(x0.shape[:1], bool))
        (_, _, stopped), xs = scan_steps(body, carry0, n_steps, checkpoint)
        status = jnp.where(stopped, int(ParticleStatus.UNRESOLVED), alive)
    else:
        step = FIXED_STEPS[method]

        def body(x, k):
            x = step(v, x, t0 + k.astype(dt.dtype) * dt, dt)
            return x, x

        _, xs = scan_steps(body, x0, n_steps, checkpoint)
        status = jnp.full(x0.shape[:1], alive)
    return jnp.concatenate([x0[None], xs]), status.astype(jnp.int32)


def _adjoint(checkpoint: Checkpoint) -> "diffrax.AbstractAdjoint":  # noqa: F821
    import diffrax

    if checkpoint is False:
        return diffrax.DirectAdjoint()
    return diffrax.RecursiveCheckpointAdjoint(None if checkpoint is True else checkpoint)


def _solve_adaptive(
    field, x0, t0, dt, n_steps, method, controller, rtol, atol, max_steps, checkpoint, throw
):
    import diffrax

    v = velocities(prepare(field))
    ts = _frame_times(t0, dt, n_steps)
    term = diffrax.ODETerm(lambda t, y, args: v(y, t))
    if isinstance(method, str):
        solver = getattr(diffrax, _ADAPTIVE_SOLVERS[method])()
    else:
        solver = method
    if controller is None:
        controller = diffrax.PIDController(rtol=rtol, atol=atol)

    # One solve per particle (vmapped), so every particle meets the tolerances on its
    # own, rather than all sharing the step size of the hardest one.
    def solve(x):
        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0=ts[0],
            t1=ts[-1],
            dt0=dt,
            y0=x,
            saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=controller,
            max_steps=max_steps,
            adjoint=_adjoint(checkpoint),
            throw=throw,
        )
        return sol.ys, sol.result == diffrax.RESULTS.successful

    ys, ok = jax.vmap(solve)(x0)
    return jnp.swapaxes(ys, 0, 1), ok


@filter_jit
def _advect_adaptive(
    field, x0, t0, dt, n_steps, method, controller, rtol, atol, max_steps, checkpoint
):
    ys, _ = _solve_adaptive(
        field, x0, t0, dt, n_steps, method, controller, rtol, atol, max_steps, checkpoint, True
    )
    return ys


def _default_max_steps(n_steps: int) -> int:
    return 4096 + 16 * n_steps


def _prepare(field, positions, t0, dt, n_steps, method, checkpoint, owner):
    check_field(field, owner)
    x = check_positions(positions, owner)
    n_steps = check_n_steps(n_steps, owner)
    method = check_method(method, owner)
    checkpoint = check_checkpoint(checkpoint, owner)
    t0 = check_time(t0, "t0", x.dtype, owner)
    dt = check_time(dt, "dt", x.dtype, owner)
    if not is_fixed(method) and n_steps > 0 and is_concrete(dt) and float(dt) == 0.0:
        raise ValueError(f"{owner}: `dt` must be nonzero for the adaptive method {method!r}.")
    return x, t0, dt, n_steps, method, checkpoint


def advect(
    field: AbstractField,
    positions: Float[ArrayLike, "*N 3"],
    t0: TimeLike,
    dt: TimeLike,
    n_steps: int,
    method: Method = "rk4",
    *,
    checkpoint: Checkpoint = True,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    max_steps: int | None = None,
    step_bound: float | None = STEP_BOUND,
    stepsize_controller: "diffrax.AbstractStepSizeController | None" = None,  # noqa: F821
) -> Float[Array, "n_steps+1 *N 3"]:
    """Advect massless particles through a field: integrate `dx/dt = v(x, t)`.

    Gates (1994), section 5.1.2 ("particles are advected by means of Runge-Kutta
    numerical integration") and 5.1.3 (geometric primitives advected with the flow).
    Frame `k` is the position at time `t0 + k dt` (computed from `k`, so there is no
    drift in the frame times over long runs).

    jit-compiled with `n_steps`, `method` and `checkpoint` static: changing the *values*
    of the field's parameters, the positions, `t0` or `dt` never recompiles. Particles
    are batched with `jax.vmap` and the time loop is a `lax.scan`.

    Differentiable (reverse mode) with respect to the field's parameters, the initial
    positions, `t0` and `dt`. With `checkpoint=True` (the default) the scan is
    checkpointed, so the memory of a gradient is the output trajectory plus about
    `sqrt(n_steps)` particle states, not every intermediate of every field evaluation:
    long horizons fit. Forward-mode autodiff (`jax.jvp`, `jax.jacfwd`) needs
    `checkpoint=False`.

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `positions`: the initial positions, shape `(N, 3)` or `(3,)` for one particle.
    - `t0`: the start time (scene seconds).
    - `dt`: the frame interval; negative integrates backward in time.
    - `n_steps`: the number of frames after the first (a Python int).
    - `method`: a fixed step, one per frame: `"rk4"` (classical Runge-Kutta, fourth
      order; the default), `"heun"` or `"midpoint"` (second order), `"euler"` (first);
      or an adaptive diffrax solver, `"adaptive"` (= `"tsit5"`), `"dopri5"`,
      `"dopri8"` or `"bosh3"`, which takes its own steps to meet `rtol`/`atol` for each
      particle and interpolates the output at the frame times; or any diffrax solver
      object (`diffrax.Tsit5()`, `diffrax.Kvaerno5()`, ...), solved the same way.
    - `checkpoint`: `True` (checkpointed scan, about `sqrt(n_steps)` checkpoints), a
      number of checkpoints, or `False` (plain scan: fastest backward pass for short
      runs, stores every intermediate, and supports forward mode). For the adaptive
      methods this selects `diffrax.RecursiveCheckpointAdjoint` (or
      `diffrax.DirectAdjoint` for `False`).
    - `rtol`, `atol`: tolerances of the adaptive methods (`diffrax.PIDController`).
    - `stepsize_controller`: for the adaptive methods and diffrax solvers, a diffrax
      step-size controller of your own in place of `PIDController(rtol, atol)` (for
      example `diffrax.ConstantStepSize()` with a solver that has no error estimate,
      which then takes one step of `dt` per frame).
    - `max_steps`: the adaptive methods' step budget per particle (default
      `4096 + 16 n_steps`); running out raises an error.
    - `step_bound`: the largest `|dt| |grad v|` an `"rk4"` step may have, estimated
      from its stages at no extra field evaluation (see
      [`flowjax.ParticleStatus`][] `UNRESOLVED`); `None` turns the check off. A
      particle whose step exceeds it (it reached the singular core of a source, sink,
      dipole or vortex with `core_radius = 0`) stops where it was, rather than being
      thrown out of the far side. The other methods are not checked: `"euler"`,
      `"midpoint"` and `"heun"` have no two stages at one time to compare, and the
      adaptive ones shrink their steps instead (and fail at a singular point, which
      [`flowjax.advect_particles`][] reports as `SOLVER_FAILED`).

    **Returns:** the trajectories, shape `(n_steps + 1, N, 3)` (or `(n_steps + 1, 3)`).
    Frame 0 is `positions`.

    A non-finite position (the field returned NaN or inf somewhere along a trajectory)
    raises an error rather than returning NaN; use [`flowjax.advect_particles`][] to
    freeze and flag such particles instead, and to see which particles `step_bound`
    stopped.

    ```python
    vortex = flowjax.LineVortex([0, 0, 0], [0, 0, 1], 1.0, core_radius=0.2)
    xs = flowjax.advect(vortex, jnp.array([[1.0, 0, 0], [0.5, 0, 0]]), 0.0, 1 / 30, 300)
    xs.shape  # (301, 2, 3)
    ```
    """
    out, _ = advect_with_status(
        field,
        positions,
        t0,
        dt,
        n_steps,
        method,
        checkpoint=checkpoint,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
        step_bound=step_bound,
        stepsize_controller=stepsize_controller,
        owner="advect",
    )
    return out


def advect_with_status(
    field,
    positions,
    t0,
    dt,
    n_steps,
    method="rk4",
    *,
    checkpoint=True,
    rtol=1e-6,
    atol=1e-6,
    max_steps=None,
    step_bound=STEP_BOUND,
    stepsize_controller=None,
    owner="advect",
) -> tuple[Array, Int[Array, "*N"]]:
    """[`flowjax.advect`][] and the [`flowjax.ParticleStatus`][] of each particle
    (`ALIVE` or `UNRESOLVED`: a non-finite position raises, as in `advect`).

    Unlike [`flowjax.advect_particles`][], differentiable in forward mode too (with
    `checkpoint=False`), which the fits' Jacobians need.
    """
    x, t0, dt, n_steps, method, checkpoint = _prepare(
        field, positions, t0, dt, n_steps, method, checkpoint, owner
    )
    step_bound = check_step_bound(step_bound, owner)
    controller = check_controller(stepsize_controller, method, owner)
    single = x.ndim == 1
    x = x.reshape(-1, 3)
    # A host constant: eagerly, `jnp.full` would compile a program per particle count.
    status = jax.device_put(np.full(x.shape[:1], int(ParticleStatus.ALIVE), np.int32))
    if n_steps == 0 or x.shape[0] == 0:
        out = jnp.broadcast_to(x[None], (n_steps + 1, *x.shape))
    elif is_fixed(method):
        out, status = _advect_fixed(field, x, t0, dt, n_steps, method, checkpoint, step_bound)
    else:
        max_steps = _default_max_steps(n_steps) if max_steps is None else int(max_steps)
        out = _advect_adaptive(
            field,
            x,
            t0,
            dt,
            n_steps,
            method,
            controller,
            float(rtol),
            float(atol),
            max_steps,
            checkpoint,
        )
    return _finished(out, status, single, owner)


# One program (called outside a trace, each operation would compile on its own, per shape).
@filter_jit
def _finished(out, status, single: bool, owner: str):
    out = error_if(
        out,
        ~jnp.all(jnp.isfinite(out)),
        f"{owner}: a trajectory became NaN or inf (the field returned a non-finite "
        "velocity). Use flowjax.advect_particles to freeze and flag such particles instead.",
    )
    return (out[:, 0], status[0]) if single else (out, status)


# -- reliable advection with per-particle status -------------------------------------------


def checked_step(method: str, step_bound: float | None) -> Callable:
    """The step of `method` as `(field, x, k1, t, dt, t_next, h) -> (x_new, k_end,
    disagreement)`, where `k1 = field(x, t)` and `k_end = field(x_new, t_next)` (see
    `rk4_step_checked`; `h` as in `rk4_step`). Only `"rk4"` with a `step_bound` is
    checked; the others pass `k1` through and report no disagreement."""
    if method == "rk4" and step_bound is not None:
        return rk4_step_checked
    step = FIXED_STEPS[method]

    def plain(field, x, k1, t, dt, t_next, h):
        x_new = step(field, x, t, dt, h)
        return x_new, k1, jnp.zeros(x_new.shape[:-1], x_new.dtype)

    return plain


def first_stage(field, x, t, method: str, step_bound: float | None):
    """`field(x, t)` at every particle of `x` when `checked_step` uses it, else zeros."""
    if method == "rk4" and step_bound is not None:
        return velocities(field)(x, t)
    return jnp.zeros_like(x)


def _lengths(mask, dt, x):
    # The position step of each particle: `dt` where `mask`, else 0 (it stays put).
    dt = jnp.asarray(dt, x.dtype)
    return jnp.where(mask, dt, jnp.zeros_like(dt))[..., None]


@eqx.filter_custom_vjp
def guarded_step(inputs, step, alive, step_bound):
    """One step of every particle that is only taken where it is finite and resolved.

    `inputs` is `(field, x, k1, t, dt, t_next)` with `x`, `k1` of shape `(N, 3)` (or one
    particle, `(3,)`), `alive` of shape `(N,)`, and `step` a `checked_step`: all
    particles step at once through the field's batched evaluation, the ones not alive
    with `h = 0`. Returns `(x_out, k_out, ok, unresolved)`: the new position and the
    first stage of the next step where the step was taken (`ok`), else `x` and `k1`;
    `unresolved` where its disagreement exceeded `step_bound` (and the step was finite:
    a non-finite step is neither taken nor counted as unresolved).

    Its gradient is that of the step where the step was taken and the identity where
    it was not, with the rejected step's (possibly NaN) derivatives never touched: a
    plain `where` would give `0 * NaN = NaN` gradients for every parameter. The
    backward pass steps the rejected particles with `h = 0`, so they contribute the
    derivatives of the field where they stand, times a zero cotangent.
    """
    field, x, k1, t, dt, t_next = inputs
    x_new, k_end, disagreement = step(field, x, k1, t, dt, t_next, _lengths(alive, dt, x))
    finite = alive & jnp.all(jnp.isfinite(x_new), -1) & jnp.all(jnp.isfinite(k_end), -1)
    unresolved = finite & (disagreement > (jnp.inf if step_bound is None else step_bound))
    ok = finite & ~unresolved
    taken = ok[..., None]
    return jnp.where(taken, x_new, x), jnp.where(taken, k_end, k1), ok, unresolved


@guarded_step.def_fwd
def _guarded_step_fwd(perturbed, inputs, step, alive, step_bound):
    out = guarded_step.fn(inputs, step, alive, step_bound)
    return out, out[2]


@guarded_step.def_bwd
def _guarded_step_bwd(ok, grad_obj, perturbed, inputs, step, alive, step_bound):
    field, x, k1, t, dt, t_next = inputs
    # `None` is a symbolic zero (an output nothing depends on).
    ct_x = jnp.zeros_like(x) if grad_obj[0] is None else grad_obj[0]
    ct_k = jnp.zeros_like(k1) if grad_obj[1] is None else grad_obj[1]
    taken = ok[..., None]

    def taken_step(field, x, k1, t, dt, t_next):
        return step(field, x, k1, t, dt, t_next, _lengths(ok, dt, x))[:2]

    _, vjp = eqx.filter_vjp(taken_step, field, x, k1, t, dt, t_next)
    cf, cx, ck, ct, cdt, ctn = vjp((jnp.where(taken, ct_x, 0.0), jnp.where(taken, ct_k, 0.0)))
    return cf, cx + jnp.where(taken, 0.0, ct_x), ck + jnp.where(taken, 0.0, ct_k), ct, cdt, ctn


class Trajectories(eqx.Module):
    """The result of [`flowjax.advect_particles`][]: positions with per-particle status.

    No position is ever NaN: a particle that meets a non-finite velocity is frozen at
    its last finite position, one whose step cannot resolve the flow (a singular core)
    is frozen before that step, and one that leaves the bounding box is frozen where it
    left. The `status` says which happened.

    **Fields:**

    - `positions`: shape `(n_steps + 1, N, 3)`; after a particle stops, its frames repeat
      the position it stopped at.
    - `times`: the frame times `t0 + k dt`, shape `(n_steps + 1,)`.
    - `alive`: shape `(n_steps + 1, N)`, whether the particle was still being advected
      at each frame.
    - `status`: shape `(N,)`, a [`flowjax.ParticleStatus`][] code (`ALIVE` if it ran to
      the end).
    """

    positions: Float[Array, "frames N 3"]
    times: Float[Array, " frames"]
    alive: Bool[Array, "frames N"]
    status: Int[Array, " N"]

    # Counted on the host for a record that holds values (eagerly, each `jnp` reduction
    # would compile a program per shape), in the program for a traced one.
    @property
    def last_frame(self) -> Int[Array, " N"]:
        """The last frame index at which each particle was alive."""
        if is_concrete(self.alive):
            return jax.device_put(np.sum(np.asarray(self.alive), axis=0, dtype=np.int32) - 1)
        return jnp.sum(self.alive, axis=0) - 1

    @property
    def n_alive(self) -> Int[Array, ""]:
        """The number of particles alive at the last frame."""
        if is_concrete(self.alive):
            return jax.device_put(np.sum(np.asarray(self.alive[-1]), dtype=np.int32))
        return jnp.sum(self.alive[-1])

    def count(self, status: ParticleStatus) -> Int[Array, ""]:
        """The number of particles with the given [`flowjax.ParticleStatus`][]."""
        if is_concrete(self.status):
            return jax.device_put(np.sum(np.asarray(self.status) == int(status), dtype=np.int32))
        return jnp.sum(self.status == int(status))


def step_status(alive, ok, unresolved, left) -> Int[Array, "..."]:
    """The status after a `guarded_step` (`left`: the new position is outside the box)."""
    s = ParticleStatus
    return jnp.where(
        unresolved,
        int(s.UNRESOLVED),
        jnp.where(
            alive & ~ok,
            int(s.NONFINITE),
            jnp.where(left, int(s.OUT_OF_BOUNDS), int(s.ALIVE)),
        ),
    )


def particle_frame(v, method, step_bound, bounds, t0, dt, x, k1, status, k):
    """Frame `k` of `advect_particles` (from `t0 + k dt` to `t0 + (k + 1) dt`) for every
    particle at once: `(x, k1, status) -> (x, k1, status)`, where `k1` is the field at
    `x` at the frame's start (`first_stage`; the last evaluation of the frame before).
    Only particles whose `status` is `ALIVE` step; see `guarded_step`."""
    step = checked_step(method, step_bound)
    alive = status == int(ParticleStatus.ALIVE)
    t = t0 + k.astype(dt.dtype) * dt
    t_next = t0 + (k + 1).astype(dt.dtype) * dt
    x, k1, ok, unresolved = guarded_step((v, x, k1, t, dt, t_next), step, alive, step_bound)
    left = ok & ~inside(x, bounds)
    status = jnp.where(alive, step_status(alive, ok, unresolved, left), status)
    return x, k1, status.astype(jnp.int32)


def initial_status(alive0: Bool[Array, " N"]) -> Int[Array, " N"]:
    """`ALIVE` inside the bounds, `OUT_OF_BOUNDS` outside, at the first frame."""
    status = jnp.where(alive0, int(ParticleStatus.ALIVE), int(ParticleStatus.OUT_OF_BOUNDS))
    return status.astype(jnp.int32)


@filter_jit
def _particles_fixed(field, x0, t0, dt, n_steps, method, checkpoint, bounds, alive0, step_bound):
    v = velocities(prepare(field))

    def body(carry, k):
        x, k1, status = particle_frame(v, method, step_bound, bounds, t0, dt, *carry, k)
        return (x, k1, status), (x, status == int(ParticleStatus.ALIVE))

    status0 = initial_status(alive0)
    # The first stage of each step is the last evaluation of the step before.
    k0 = first_stage(v, x0, t0, method, step_bound)
    (_, _, status), (xs, alive) = scan_steps(body, (x0, k0, status0), n_steps, checkpoint)
    positions = jnp.concatenate([x0[None], xs])
    alive = jnp.concatenate([alive0[None], alive])
    return Trajectories(positions, _frame_times(t0, dt, n_steps), alive, status)


def _freeze(ys, good):
    # Frame k shows the position at the last frame <= k up to which every frame was good.
    n = ys.shape[0]
    upto = jnp.cumprod(good.astype(jnp.int32), axis=0).astype(bool)
    last = jnp.sum(upto, axis=0) - 1
    idx = jnp.minimum(jnp.arange(n)[:, None], jnp.maximum(last, 0)[None, :])
    frozen = jnp.take_along_axis(ys, idx[..., None], axis=0)
    return frozen, upto


@filter_jit
def _particles_adaptive(
    field,
    x0,
    t0,
    dt,
    n_steps,
    method,
    controller,
    rtol,
    atol,
    max_steps,
    checkpoint,
    bounds,
    alive0,
):
    ys, solved = _solve_adaptive(
        field, x0, t0, dt, n_steps, method, controller, rtol, atol, max_steps, checkpoint, False
    )
    finite = jnp.all(jnp.isfinite(ys), axis=-1)
    # A failed solve leaves inf in the frames it did not reach; freeze at the last one.
    positions, reached = _freeze(jnp.where(finite[..., None], ys, x0[None]), finite)
    inb = inside(positions, bounds)
    alive = reached & jnp.cumprod(inb.astype(jnp.int32), axis=0).astype(bool)
    alive = alive & alive0[None]
    # An out-of-bounds particle is frozen at the first frame found outside.
    in_upto = jnp.cumprod(inb.astype(jnp.int32), axis=0).astype(bool)
    first_out = jnp.sum(in_upto, axis=0)
    stop = jnp.minimum(first_out, n_steps)
    idx = jnp.minimum(jnp.arange(n_steps + 1)[:, None], stop[None, :])
    positions = jnp.take_along_axis(positions, idx[..., None], axis=0)
    failed = ~(solved & jnp.all(finite, axis=0))
    left = first_out <= n_steps
    fail_frame = jnp.sum(reached, axis=0)
    status = jnp.where(
        left & (~failed | (first_out < fail_frame)),
        int(ParticleStatus.OUT_OF_BOUNDS),
        jnp.where(failed, int(ParticleStatus.SOLVER_FAILED), int(ParticleStatus.ALIVE)),
    )
    status = jnp.where(alive0, status, int(ParticleStatus.OUT_OF_BOUNDS)).astype(jnp.int32)
    return Trajectories(positions, _frame_times(t0, dt, n_steps), alive, status)


def advect_particles(
    field: AbstractField,
    positions: Float[ArrayLike, "N 3"],
    t0: TimeLike,
    dt: TimeLike,
    n_steps: int,
    method: Method = "rk4",
    *,
    bounds: Bounds | None = None,
    checkpoint: Checkpoint = True,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    max_steps: int | None = None,
    throw: bool = False,
    step_bound: float | None = STEP_BOUND,
    stepsize_controller: "diffrax.AbstractStepSizeController | None" = None,  # noqa: F821
) -> Trajectories:
    """Advect particles with a per-particle status: the reliable companion of [`flowjax.advect`][].

    Every particle is checked at every step. A step that would make a particle's
    position NaN or inf is not taken: the particle is frozen at its last finite
    position and flagged `NONFINITE`. An `"rk4"` step whose stages disagree so much that
    it cannot resolve the flow (`|dt| |grad v| > step_bound`: the particle reached the
    singular core of a source, sink, dipole or vortex with `core_radius = 0`) is not
    taken either: the particle is frozen before it and flagged `UNRESOLVED`, rather than
    being thrown out of the far side. A particle that leaves `bounds` is frozen where it
    was first found outside and flagged `OUT_OF_BOUNDS`. Other particles carry on. So no
    NaN ever reaches the output, and the run never stops early, whatever the field does.

    Gradients stay finite too: the derivative of a rejected step is never formed, so
    a NaN velocity met by one particle does not turn the gradient with respect to the
    field's parameters into NaN. jit-compiled and checkpointed as [`flowjax.advect`][].

    **Arguments:**

    - `field`, `positions` (shape `(N, 3)`), `t0`, `dt`, `n_steps`, `method`,
      `checkpoint`, `rtol`, `atol`, `max_steps`, `stepsize_controller`: as
      [`flowjax.advect`][] (a diffrax solver object is taken as `method`). With an
      adaptive method a particle whose solve fails (for instance at a NaN velocity, which
      the step size controller cannot get past) is flagged `SOLVER_FAILED`, and the
      other particles are unaffected.
    - `bounds`: optional axis-aligned box `(lower, upper)`, shape `(2, 3)`. Particles
      starting outside it are flagged `OUT_OF_BOUNDS` from frame 0.
    - `throw`: if `True`, raise an error when any particle was flagged `NONFINITE`,
      `UNRESOLVED` or `SOLVER_FAILED` (leaving the box is never an error).
    - `step_bound`: the largest `|dt| |grad v|` of an `"rk4"` step (default 1; `None`:
      no check), as [`flowjax.advect`][]. The adaptive methods flag a singular point as
      `SOLVER_FAILED` instead (their steps collapse there).

    **Returns:** a [`flowjax.Trajectories`][].

    ```python
    out = flowjax.advect_particles(field, x0, 0.0, 1 / 30, 300, bounds=([-5] * 3, [5] * 3))
    visible = out.positions[out.alive]
    print(out.count(flowjax.ParticleStatus.NONFINITE), "particles met a NaN velocity")
    print(out.count(flowjax.ParticleStatus.UNRESOLVED), "reached a singular point")
    ```
    """
    owner = "advect_particles"
    x, t0, dt, n_steps, method, checkpoint = _prepare(
        field, positions, t0, dt, n_steps, method, checkpoint, owner
    )
    step_bound = check_step_bound(step_bound, owner)
    controller = check_controller(stepsize_controller, method, owner)
    if x.ndim != 2:
        raise ValueError(f"{owner}: `positions` must have shape (N, 3), got {x.shape}.")
    b = check_bounds(bounds, x.dtype, owner)
    alive0 = inside(x, b)
    if n_steps == 0 or x.shape[0] == 0:
        status = jnp.where(alive0, int(ParticleStatus.ALIVE), int(ParticleStatus.OUT_OF_BOUNDS))
        out = Trajectories(
            jnp.broadcast_to(x[None], (n_steps + 1, *x.shape)),
            _frame_times(t0, dt, n_steps),
            jnp.broadcast_to(alive0[None], (n_steps + 1, x.shape[0])),
            status.astype(jnp.int32),
        )
    elif is_fixed(method):
        out = _particles_fixed(field, x, t0, dt, n_steps, method, checkpoint, b, alive0, step_bound)
    else:
        max_steps = _default_max_steps(n_steps) if max_steps is None else int(max_steps)
        out = _particles_adaptive(
            field,
            x,
            t0,
            dt,
            n_steps,
            method,
            controller,
            float(rtol),
            float(atol),
            max_steps,
            checkpoint,
            b,
            alive0,
        )
    if throw:
        s = ParticleStatus
        bad = jnp.isin(
            out.status, jnp.asarray([int(s.NONFINITE), int(s.UNRESOLVED), int(s.SOLVER_FAILED)])
        )
        out = error_if(
            out,
            jnp.any(bad),
            "advect_particles: some particles met a non-finite velocity, a step that could "
            "not resolve the flow (a singular core), or the adaptive solver failed for them "
            "(see `status`).",
        )
    return out
