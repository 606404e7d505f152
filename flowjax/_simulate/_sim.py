"""Incompressible Navier-Stokes on a staggered grid, and its control by designed flow.

Gates (1994), sections 1.2.3 and 4.6: the dynamically simulated flow `v_d` of eq. 4.19,
and the continuum of control between letting the simulation run free and following the
interactively modeled flow exactly. One step of [`flowjax.Simulation`][] is the Stable
Fluids splitting (Stam 1999; smoke after Fedkiw, Stam and Jensen 2001):

1. advect velocity, density and temperature (semi-Lagrangian, MacCormack or BFECC);
2. add the smoke sources' emission;
3. add the forces: buoyancy, constant accelerations, acceleration fields (any
   `flowjax.AbstractField`, for example a designed flow used as a force);
4. implicit viscosity;
5. guidance toward a designed field `v_m` with weight `w(x, t)` (eq. 4.19 with
   `c_d = 1 - w` and `c_m = w`);
6. walls and obstacles, then the pressure projection, so that the result satisfies the
   discrete continuity equation (eq. 4.20) to round-off.
"""

import enum
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._field._base import AbstractField, prepare, sample
from .._field._regions import AbstractRegion
from .._loop import scan_steps
from .._misc import as_param, at_time, error_if, filter_jit, is_concrete, renamed_keywords
from ._advection import (
    METHODS as ADVECTION_METHODS,
    SCHEMES as ADVECTION_SCHEMES,
    AbstractAdvection,
    advect_quantity,
    pad_faces,
    trace,
    velocity_at,
    velocity_on_grid,
)
from ._mac import (
    Boundary,
    Faces,
    MACGrid,
    apply_walls,
    check_wall_velocity,
    divergence,
    gradient,
    point_axes,
    side_masks,
    vector_laplacian,
)
from ._solve import AbstractPressure, CGPressure, CGSettings, SpectralPressure, diffuse, project

_PRESSURE: dict[str, type[AbstractPressure]] = {"spectral": SpectralPressure, "cg": CGPressure}


class SimulationStatus(enum.IntEnum):
    """The `status` codes of a [`flowjax.FluidState`][] and [`flowjax.SimulationRecord`][].

    The first problem met is kept (later steps do not overwrite it). Within one step a
    NaN or inf is reported before a failed solve: a non-finite right-hand side (a NaN
    force, wall speed or velocity reaching a conjugate-gradient solve) makes the solve
    return NaN, and is reported as the quantity that became non-finite, with or without
    viscosity.

    - `OK` (0).
    - `CFL_EXCEEDED` (1): a step moved the flow more than `max_cfl` cells (and
      substepping, if on, could not bring it below `max_cfl`). Semi-Lagrangian advection
      stays stable, but back-traces then skip over walls and obstacles and the result
      is inaccurate: lower `dt`, or use `cfl="substep"`.
    - `NONFINITE_VELOCITY` (2), `NONFINITE_DENSITY` (3), `NONFINITE_TEMPERATURE` (4): that
      quantity became NaN or inf (a NaN or inf force, source rate or field value, or a
      blow-up).
    - `SOLVER_FAILED` (5): a conjugate-gradient solve (pressure with obstacles or open
      sides, or viscosity with walls) did not reach its tolerance in `max_steps`.

    **Example:**

    ```python
    record = flowjax.simulate(sim, state, n_steps=10, dt=0.5, throw=False)
    flowjax.SimulationStatus(int(record.status)).name  # e.g. "CFL_EXCEEDED"
    ```
    """

    OK = 0
    CFL_EXCEEDED = 1
    NONFINITE_VELOCITY = 2
    NONFINITE_DENSITY = 3
    NONFINITE_TEMPERATURE = 4
    SOLVER_FAILED = 5


_MESSAGES = {
    SimulationStatus.CFL_EXCEEDED: (
        "simulate: the time step moved the flow more than `max_cfl` cells (see "
        "`record.cfl`); lower `dt`, raise `max_cfl`, or pass `cfl='substep'`."
    ),
    SimulationStatus.NONFINITE_VELOCITY: "simulate: the velocity became NaN or inf.",
    SimulationStatus.NONFINITE_DENSITY: "simulate: the smoke density became NaN or inf.",
    SimulationStatus.NONFINITE_TEMPERATURE: "simulate: the temperature became NaN or inf.",
    SimulationStatus.SOLVER_FAILED: (
        "simulate: a conjugate-gradient solve did not converge (raise `CGSettings.max_steps` "
        "or its tolerance)."
    ),
}


# -- evaluating user functions on the grid ---------------------------------------------------


def _as_3d(x: Array) -> Array:
    """Lift grid points `(..., dim)` to flowjax's points `(..., 3)` (`z = 0` in 2D)."""
    if x.shape[-1] == 3:
        return x
    return jnp.concatenate([x, jnp.zeros(x.shape[:-1] + (1,), x.dtype)], axis=-1)


def _vector_at(source: Any, x: Array, t: Array, dim: int) -> Array:
    """A velocity-like quantity at grid points: a field, a callable `(x, t)` or a constant."""
    if isinstance(source, AbstractField):
        return sample(source, _as_3d(x), t)[..., :dim]
    if callable(source):
        flat = _as_3d(x).reshape(-1, 3)
        out = jax.vmap(lambda p: jnp.asarray(source(p, t)))(flat)
        return out[..., :dim].reshape(x.shape[:-1] + (dim,))
    return jnp.broadcast_to(source, x.shape[:-1] + (dim,))


def _scalar_at(source: Any, x: Array, t: Array) -> Array:
    """A scalar function of `(x, t)` (or a region's signed distance) at grid points."""
    flat = _as_3d(x).reshape(-1, 3)
    if isinstance(source, AbstractRegion):
        out = jax.vmap(source.signed_distance)(flat)
    else:
        out = jax.vmap(lambda p: jnp.asarray(source(p, t)))(flat)
    if out.shape != (flat.shape[0],):
        raise ValueError(
            f"simulate: a signed distance or weight function must return a scalar, got "
            f"shape {out.shape[1:]}."
        )
    return out.reshape(x.shape[:-1])


def _check_shape_fn(obj: Any, name: str, owner: str) -> None:
    if not (isinstance(obj, AbstractRegion | AbstractField) or callable(obj)):
        raise ValueError(
            f"{owner}: `{name}` must be a flowjax region, a callable `(x, t)` or an array, "
            f"got {type(obj).__name__}."
        )


# -- the parts of a simulation ---------------------------------------------------------------


class Obstacle(eqx.Module):
    """A solid body in the flow, static or moving.

    The cells whose centre is inside the body are solid; the faces touching them carry
    the body's velocity (free-slip at the voxelised surface), and the pressure is solved
    on the fluid cells only (so the projection uses conjugate gradients).

    **Arguments:**

    - `shape`: the body: a signed distance function `sdf(x, t)` (negative inside; `x`
      of shape `(3,)`, `z = 0` on a 2D grid), a flowjax region (`flowjax.Sphere`,
      `flowjax.Box`), or a boolean voxel mask with the grid's cell shape (static body).
    - `velocity`: the body's velocity: a constant of shape `(dim,)`, or a velocity field
      (`flowjax.AbstractField` or callable `(x, t) -> (3,)`, e.g. a rotation). For a
      moving body, pass the velocity that matches how `shape` moves. Default at rest.

    **Example:**

    ```python
    # A disc moving right at 0.5 through a 2D channel.
    disc = flowjax.Obstacle(
        lambda x, t: jnp.linalg.norm(x[:2] - jnp.array([0.3 + 0.5 * t, 0.5])) - 0.1,
        velocity=jnp.array([0.5, 0.0]),
    )
    ```
    """

    shape: Any
    velocity: Any = None

    def __check_init__(self):
        if not isinstance(self.shape, jax.Array | np.ndarray):
            _check_shape_fn(self.shape, "shape", "Obstacle")

    def solid(self, grid: MACGrid, t: Array) -> Bool[Array, "*cells"]:
        if isinstance(self.shape, jax.Array | np.ndarray):
            mask = jnp.asarray(self.shape)
            if mask.shape != grid.shape:
                raise ValueError(
                    f"Obstacle: the voxel mask `shape` must have the grid's cell shape "
                    f"{grid.shape}, got {mask.shape}."
                )
            return mask.astype(bool)
        return _scalar_at(self.shape, grid.cell_centers(), t) < 0

    def velocity_at(self, x: Array, t: Array, dim: int) -> Array:
        if self.velocity is None:
            return jnp.zeros(x.shape[:-1] + (dim,), x.dtype)
        if not callable(self.velocity) and jnp.shape(self.velocity) != (dim,):
            raise ValueError(
                f"Obstacle: a constant `velocity` must have shape ({dim},), got "
                f"{jnp.shape(self.velocity)}."
            )
        return _vector_at(self.velocity, x, t, dim)


class SmokeSource(eqx.Module):
    """An emission region adding smoke density and heat at constant (or timed) rates.

    Each step adds `dt * rate * inside(x)` to the density and temperature of the cells,
    where `inside` is 1 inside the region and falls linearly to 0 across one cell at its
    surface (so the emission is smooth in the region's parameters).

    **Arguments:**

    - `region`: a flowjax region (`flowjax.Sphere`, `flowjax.Box`), a signed distance
      `sdf(x, t)` (negative inside), or an array with the grid's cell shape holding
      `inside` directly (values in `[0, 1]`).
    - `density`: density added per second inside the region (a scalar, or a function of
      time `t -> scalar` such as a `flowjax.Keyframes`).
    - `temperature`: temperature added per second, likewise.

    **Example:**

    ```python
    source = flowjax.SmokeSource(
        flowjax.Sphere(jnp.array([0.5, 0.5, 0.15]), 0.08), density=1.0, temperature=2.0
    )
    ```
    """

    region: Any
    density: Any = eqx.field(converter=as_param, default=1.0)
    temperature: Any = eqx.field(converter=as_param, default=0.0)

    def __check_init__(self):
        if not isinstance(self.region, jax.Array | np.ndarray):
            _check_shape_fn(self.region, "region", "SmokeSource")
        for name in ("density", "temperature"):
            value = getattr(self, name)
            if not callable(value) and jnp.shape(value) != ():
                raise ValueError(
                    f"SmokeSource: `{name}` must be a scalar rate or a function of time, "
                    f"got shape {jnp.shape(value)}."
                )

    def inside(self, grid: MACGrid, t: Array) -> Float[Array, "*cells"]:
        if isinstance(self.region, jax.Array | np.ndarray):
            arr = jnp.asarray(self.region)
            if arr.shape != grid.shape:
                raise ValueError(
                    f"SmokeSource: an array `region` must have the grid's cell shape "
                    f"{grid.shape}, got {arr.shape}."
                )
            return arr.astype(grid.lower.dtype)
        sdf = _scalar_at(self.region, grid.cell_centers(), t)
        return jnp.clip(0.5 - sdf / jnp.min(grid.spacing), 0.0, 1.0)

    def rates(self, t: Array) -> tuple[Array, Array]:
        return (
            at_time(self.density, t, (), "density", "SmokeSource"),
            at_time(self.temperature, t, (), "temperature", "SmokeSource"),
        )


class Buoyancy(eqx.Module):
    """The Boussinesq buoyancy of smoke (Fedkiw, Stam and Jensen 2001, eq. 8).

    The acceleration `(-alpha * density + beta * (temperature - ambient)) e_up`: dense
    smoke sinks, hot smoke rises.

    **Arguments:**

    - `alpha`: weight of the density (per unit density, an acceleration).
    - `beta`: lift of the temperature above `ambient` (per degree, an acceleration).
    - `ambient`: the ambient temperature.
    - `up`: the up axis (default the last axis: `z` in 3D, `y` in 2D).

    **Example:**

    ```python
    flowjax.Buoyancy(alpha=0.1, beta=1.0, ambient=0.0)  # hot smoke rises along z
    ```
    """

    alpha: Float[Array, ""] = eqx.field(converter=as_param, default=0.0)
    beta: Float[Array, ""] = eqx.field(converter=as_param, default=1.0)
    ambient: Float[Array, ""] = eqx.field(converter=as_param, default=0.0)
    up: int = eqx.field(static=True, default=-1)

    def __check_init__(self):
        for name in ("alpha", "beta", "ambient"):
            if jnp.shape(getattr(self, name)) != ():
                raise ValueError(
                    f"Buoyancy: `{name}` must be a scalar, got {jnp.shape(getattr(self, name))}."
                )


class Guidance(eqx.Module):
    """Pull the simulated flow toward a designed flow: Gates (1994), section 4.6.

    With `mode="blend"` each step replaces the velocity `u` (after advection, forces and
    viscosity, before the projection) by `(1 - w) u + w v_m`: eq. 4.19 with
    `c_d = 1 - w`, `c_m = w`, and the projection then enforces eq. 4.20. `w = 0` lets the
    simulation run free; `w = 1` gives exactly the projection of `v_m` on the grid (which
    is `v_m` itself to discretisation error if `v_m` is divergence-free); values between
    are the continuum of control. With `mode="force"` the pull is a relaxation force
    `rate * w * (v_m - u)`, integrated implicitly (stable for any `rate * dt`).

    **Arguments:**

    - `field`: the designed flow `v_m`, any `flowjax.AbstractField` (`z` dropped in 2D).
    - `weight`: `w` in `[0, 1]`: a scalar, or a function `w(x, t)` of one point `x` of
      shape `(3,)` and the time (for a weight that varies in space and time).
    - `mode`: `"blend"` or `"force"`.
    - `rate`: for `mode="force"`, the relaxation rate in 1/s.

    **Example:**

    ```python
    # Follow the designed flow near the floor, run free above z = 0.5.
    guide = flowjax.Guidance(designed, weight=lambda x, t: jnp.clip(2.0 - 4.0 * x[2], 0, 1))
    ```
    """

    field: AbstractField
    weight: Any = eqx.field(converter=as_param, default=1.0)
    mode: str = eqx.field(static=True, default="blend")
    rate: Float[Array, ""] = eqx.field(converter=as_param, default=10.0)

    def __check_init__(self):
        if not isinstance(self.field, AbstractField):
            raise ValueError(
                f"Guidance: `field` must be a flowjax field, got {type(self.field).__name__}."
            )
        if self.mode not in ("blend", "force"):
            raise ValueError(f"Guidance: `mode` must be 'blend' or 'force', got {self.mode!r}.")
        if not callable(self.weight) and jnp.shape(self.weight) != ():
            raise ValueError(
                f"Guidance: `weight` must be a scalar or a function w(x, t), got shape "
                f"{jnp.shape(self.weight)}."
            )

    def apply(self, faces: Faces, grid: MACGrid, t: Array, dt: Array) -> Faces:
        field = prepare(self.field)
        out = []
        for d, u in enumerate(faces):
            x = grid.face_centers(d)
            target = sample(field, _as_3d(x), t)[..., d]
            if callable(self.weight):
                w = jnp.clip(_scalar_at(self.weight, x, t), 0.0, 1.0)
            else:
                w = jnp.clip(self.weight, 0.0, 1.0)
            if self.mode == "blend":
                out.append(u + w * (target - u))
            else:
                k = dt * self.rate * w
                out.append((u + k * target) / (1.0 + k))
        return tuple(out)


# -- state and record ------------------------------------------------------------------------


class FluidState(eqx.Module):
    """The state of a [`flowjax.Simulation`][] at one time.

    **Fields:**

    - `velocity`: the face velocities, a tuple of `dim` arrays; array `d` has the grid's
      cell shape with `shape[d] + 1` along axis `d` (for a periodic axis the last face
      repeats the first).
    - `density`, `temperature`: the smoke's cell values, or `None` when the simulation
      carries no smoke.
    - `time`: the time (scene seconds).
    - `cfl`: the CFL number of the last step, `dt * sum_d max|u_d| / h_d`.
    - `status`: a [`flowjax.SimulationStatus`][] code.
    - `previous`, `pressure`: for `time_order=2` only (else `None`): the face velocities
      of the previous step (to extrapolate the advecting velocity to the half step) and
      the pressure (times `1 / rho`) of the last projection.

    **Example:**

    ```python
    state = sim.init(flowjax.LineVortex([0.5, 0.5, 0.0], [0.0, 0.0, 1.0], 0.1))
    state = sim.step(state, 1 / 30)
    ```
    """

    velocity: tuple[Array, ...]
    density: Array | None
    temperature: Array | None
    time: Float[Array, ""]
    cfl: Float[Array, ""]
    status: Int[Array, ""]
    previous: tuple[Array, ...] | None = None
    pressure: Array | None = None


class SimulationRecord(eqx.Module):
    """The frames of a run of [`flowjax.simulate`][].

    **Fields:**

    - `times`: the frame times, shape `(T,)` (the initial state is frame 0).
    - `velocity`: the face velocities per frame, a tuple of `dim` arrays of shape
      `(T, *faces_d)` (the `faces` of `flowjax.SimulatedField.from_staggered`).
    - `density`, `temperature`: per frame, shape `(T, *cells)`, or `None`.
    - `cfl`: the largest CFL number met in each frame's steps, shape `(T,)`.
    - `divergence`: the largest `|D u| * min(h)` per frame (velocity units: what
      the discrete divergence moves through one cell), shape `(T,)`.
    - `status`: the final [`flowjax.SimulationStatus`][] code.
    - `state`: the final [`flowjax.FluidState`][] (to continue the run).
    - `grid`, `boundary`: the simulation's grid and boundary.

    **Example:**

    ```python
    record = flowjax.simulate(sim, sim.init(), n_steps=30, dt=1 / 30)
    record.density[-1]  # the smoke at the last frame
    flowjax.save_simulation("run.npz", record.to_field())
    ```
    """

    times: Float[Array, " T"]
    velocity: tuple[Array, ...]
    density: Array | None
    temperature: Array | None
    cfl: Float[Array, " T"]
    divergence: Float[Array, " T"]
    status: Int[Array, ""]
    state: FluidState
    grid: MACGrid
    boundary: Boundary

    def to_field(self, *, outside: str | None = None, time_interpolation: str = "linear"):
        """The recorded flow as a `flowjax.SimulatedField` (`from_staggered`), to
        superpose with designed and turbulent flow (eq. 4.19) or to advect particles.

        **Arguments:**

        - `outside`: `"periodic"`, `"clamp"` or `"zero"`; default periodic for a periodic
          box and clamp otherwise.
        - `time_interpolation`: passed on.
        """
        from ._field import SimulatedField

        if outside is None:
            outside = "periodic" if self.boundary.all_periodic else "clamp"
        return SimulatedField.from_staggered(
            self.grid.lower,
            self.grid.upper,
            self.times,
            self.velocity,
            outside=outside,
            time_interpolation=time_interpolation,
        )


# -- the simulation --------------------------------------------------------------------------


def _as_tuple(x: Any, kind: tuple[type, ...], name: str) -> tuple:
    if x is None:
        return ()
    items = tuple(x) if isinstance(x, list | tuple) else (x,)
    for i, item in enumerate(items):
        if not isinstance(item, kind):
            raise ValueError(
                f"Simulation: `{name}[{i}]` must be a {' or '.join(k.__name__ for k in kind)}, "
                f"got {type(item).__name__}."
            )
    return items


class Simulation(eqx.Module):
    """Incompressible Navier-Stokes with smoke on a staggered grid, in 2D or 3D.

    The dynamic simulation of Gates (1994), sections 1.2.3 and 4.6, in the Stable Fluids
    family (Stam 1999): unconditionally stable semi-Lagrangian advection (second order
    with MacCormack or BFECC and the clamping limiter), implicit viscosity, and a
    pressure projection that leaves the discrete divergence at round-off (FFT, DCT or
    preconditioned CG by boundary; see the guide on the API page). Optional smoke
    (density and temperature advected by the flow, sources, Boussinesq buoyancy),
    obstacles, external forces, and guidance toward a designed flow (eq. 4.19-4.20).

    Every value (viscosity, rates, wall speeds, a designed field's parameters) is an
    array leaf, so changing it never recompiles, and a run is differentiable (reverse
    mode through a checkpointed scan). The density is 1: the pressure is in units of
    velocity squared.

    **Arguments:**

    - `grid`: a [`flowjax.MACGrid`][] (its dimension is the simulation's).
    - `boundary`: a [`flowjax.Boundary`][]; default free-slip walls.
    - `viscosity`: the kinematic viscosity `nu`, or `None` for inviscid flow (no solve).
    - `viscosity_scheme`: `"backward-euler"` (first order in time, damps every mode) or
      `"crank-nicolson"` (second order; stiff modes are not damped).
    - `advection`: a scheme, [`flowjax.MacCormack`][] (the default, also
      `"maccormack"`), [`flowjax.BFECC`][] (`"bfecc"`), [`flowjax.SemiLagrangian`][]
      (`"semi-lagrangian"`) or one of your own ([`flowjax.AbstractAdvection`][]).
    - `obstacles`: [`flowjax.Obstacle`][]s.
    - `sources`: [`flowjax.SmokeSource`][]s.
    - `buoyancy`: a [`flowjax.Buoyancy`][], or `None`.
    - `forces`: accelerations added each step: constants of shape `(dim,)` (gravity),
      `flowjax.AbstractField`s or callables `(x, t) -> (3,)` evaluated at the faces.
    - `guidance`: a [`flowjax.Guidance`][] toward a designed field, or `None`.
    - `pressure`: the projection's solver: `"auto"` (spectral without obstacles or open
      sides, CG otherwise), [`flowjax.SpectralPressure`][] (`"spectral"`),
      [`flowjax.CGPressure`][] (`"cg"`) or one of your own
      ([`flowjax.AbstractPressure`][]).
    - `cg`: a `CGSettings` with the conjugate-gradient tolerances.
    - `max_cfl`: the largest CFL number (cells moved per step) accepted.
    - `cfl`: what a larger one does: `"flag"` (continue, set
      `SimulationStatus.CFL_EXCEEDED`), `"error"` (raise) or `"substep"` (split the step
      into up to `max_substeps` equal substeps below `max_cfl`).
    - `max_substeps`: the most substeps with `cfl="substep"`.
    - `time_order`: 1, the Stable Fluids splitting (advect, then project: first order in
      time, since the pressure acts only at the end of the step); or 2: back-traces
      through the velocity extrapolated to the half step (`3/2 u^n - 1/2 u^(n-1)`), the
      previous pressure gradient and the explicit half of Crank-Nicolson viscosity
      applied along the trajectory (half at its foot, half at its head), and an
      incremental projection. Second order in time for smooth flow; it keeps the previous
      velocity and the pressure in the state.

    **Example:**

    ```python
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.0], (64, 64))
    sim = flowjax.Simulation(grid, flowjax.Boundary.lid_driven(2), viscosity=0.01)
    record = flowjax.simulate(sim, sim.init(), n_steps=100, dt=0.01)
    field = record.to_field()  # a flowjax.SimulatedField
    ```
    """

    grid: MACGrid
    boundary: Boundary
    viscosity: Float[Array, ""] | None
    obstacles: tuple[Obstacle, ...]
    sources: tuple[SmokeSource, ...]
    buoyancy: Buoyancy | None
    forces: tuple[Any, ...]
    guidance: Guidance | None
    cg: CGSettings
    viscosity_scheme: str = eqx.field(static=True)
    advection: AbstractAdvection
    pressure: AbstractPressure
    max_cfl: float = eqx.field(static=True)
    cfl: str = eqx.field(static=True)
    max_substeps: int = eqx.field(static=True)
    time_order: int = eqx.field(static=True)

    def __init__(
        self,
        grid: MACGrid,
        boundary: Boundary | None = None,
        *,
        viscosity: float | Float[ArrayLike, ""] | None = None,
        viscosity_scheme: str = "backward-euler",
        advection: "str | AbstractAdvection" = "maccormack",
        obstacles: Obstacle | list[Obstacle] | tuple[Obstacle, ...] | None = None,
        sources: SmokeSource | list[SmokeSource] | tuple[SmokeSource, ...] | None = None,
        buoyancy: Buoyancy | None = None,
        forces: Any = None,
        guidance: Guidance | None = None,
        pressure: "str | AbstractPressure" = "auto",
        cg: CGSettings | None = None,
        max_cfl: float = 5.0,
        cfl: str = "flag",
        max_substeps: int = 8,
        time_order: int = 1,
    ):
        if not isinstance(grid, MACGrid):
            raise ValueError(f"Simulation: `grid` must be a flowjax.MACGrid, got {type(grid)}.")
        dim = grid.dim
        if boundary is None:
            boundary = Boundary.closed(dim)
        if not isinstance(boundary, Boundary) or boundary.dim != dim:
            raise ValueError(
                f"Simulation: `boundary` must be a flowjax.Boundary with {dim} axes (the "
                f"grid's), got {boundary!r}."
            )
        self.grid = grid
        self.boundary = _check_boundary_values(grid, boundary)
        if viscosity is not None:
            viscosity = as_param(viscosity)
            if jnp.shape(viscosity) != ():
                raise ValueError(
                    f"Simulation: `viscosity` must be a scalar, got {jnp.shape(viscosity)}."
                )
            viscosity = _check_value(
                viscosity,
                lambda v: ~(jnp.isfinite(v) & (v >= 0)),
                "Simulation: `viscosity` must be finite and >= 0",
            )
        self.viscosity = viscosity
        if viscosity_scheme not in ("backward-euler", "crank-nicolson"):
            raise ValueError(
                "Simulation: `viscosity_scheme` must be 'backward-euler' or 'crank-nicolson', "
                f"got {viscosity_scheme!r}."
            )
        self.viscosity_scheme = viscosity_scheme
        if isinstance(advection, str) and advection in ADVECTION_SCHEMES:
            advection = ADVECTION_SCHEMES[advection]()
        if not isinstance(advection, AbstractAdvection):
            raise ValueError(
                f"Simulation: `advection` must be one of {ADVECTION_METHODS} or a "
                f"flowjax.AbstractAdvection (flowjax.MacCormack(), ...), got {advection!r}."
            )
        self.advection = advection
        self.obstacles = _as_tuple(obstacles, (Obstacle,), "obstacles")
        self.sources = _as_tuple(sources, (SmokeSource,), "sources")
        if buoyancy is not None and not isinstance(buoyancy, Buoyancy):
            raise ValueError("Simulation: `buoyancy` must be a flowjax.Buoyancy or None.")
        if buoyancy is not None and not -dim <= buoyancy.up < dim:
            raise ValueError(f"Simulation: `buoyancy.up` must be an axis of the {dim}D grid.")
        self.buoyancy = buoyancy
        forces = () if forces is None else forces
        if isinstance(forces, AbstractField) or callable(forces):
            forces = (forces,)
        elif (
            isinstance(forces, list | tuple)
            and forces
            and not isinstance(forces[0], AbstractField | list | tuple | jax.Array | np.ndarray)
            and not callable(forces[0])
        ):
            forces = (forces,)  # one constant given as a list of numbers
        checked = []
        for i, f in enumerate(forces):
            if isinstance(f, AbstractField) or callable(f):
                checked.append(f)
                continue
            f = as_param(f)
            if jnp.shape(f) != (dim,):
                raise ValueError(
                    f"Simulation: `forces[{i}]` must be a field, a callable (x, t) or a "
                    f"constant of shape ({dim},), got shape {jnp.shape(f)}."
                )
            f = _check_value(
                f, lambda v: ~jnp.all(jnp.isfinite(v)), f"Simulation: `forces[{i}]` must be finite"
            )
            checked.append(f)
        self.forces = tuple(checked)
        if guidance is not None and not isinstance(guidance, Guidance):
            raise ValueError("Simulation: `guidance` must be a flowjax.Guidance or None.")
        self.guidance = guidance
        if isinstance(pressure, str) and pressure == "auto":
            pressure = "cg" if (self.obstacles or boundary.has_open) else "spectral"
        if isinstance(pressure, str) and pressure in _PRESSURE:
            pressure = _PRESSURE[pressure]()
        if not isinstance(pressure, AbstractPressure):
            raise ValueError(
                "Simulation: `pressure` must be 'auto', 'spectral', 'cg' or a "
                f"flowjax.AbstractPressure (flowjax.CGPressure(), ...), got {pressure!r}."
            )
        if isinstance(pressure, SpectralPressure) and (self.obstacles or boundary.has_open):
            raise ValueError(
                "Simulation: `pressure='spectral'` needs a box without obstacles or open "
                "sides (their Poisson problem is not separable); use 'cg' or 'auto'."
            )
        self.pressure = pressure
        self.cg = CGSettings() if cg is None else cg
        if not (isinstance(max_cfl, int | float) and max_cfl > 0):
            raise ValueError(f"Simulation: `max_cfl` must be a positive number, got {max_cfl!r}.")
        self.max_cfl = float(max_cfl)
        if cfl not in ("flag", "error", "substep"):
            raise ValueError(
                f"Simulation: `cfl` must be 'flag', 'error' or 'substep', got {cfl!r}."
            )
        self.cfl = cfl
        if not (isinstance(max_substeps, int) and max_substeps >= 1):
            raise ValueError(
                f"Simulation: `max_substeps` must be a positive int, got {max_substeps!r}."
            )
        self.max_substeps = max_substeps
        if time_order not in (1, 2):
            raise ValueError(f"Simulation: `time_order` must be 1 or 2, got {time_order!r}.")
        if time_order == 2 and viscosity is not None and viscosity_scheme != "crank-nicolson":
            raise ValueError(
                "Simulation: `time_order=2` needs `viscosity_scheme='crank-nicolson'` (backward "
                "Euler is first order)."
            )
        self.time_order = time_order

    # -- building states ---------------------------------------------------------------------

    @property
    def has_smoke(self) -> bool:
        return bool(self.sources) or self.buoyancy is not None

    def sample_faces(self, field: Any, t: ArrayLike = 0.0) -> Faces:
        """Sample a velocity (a `flowjax.AbstractField`, a callable `(x, t) -> (3,)`) at the
        face centres: component `d` at the faces normal to axis `d`."""
        t = jnp.asarray(t, self.grid.lower.dtype)
        return tuple(
            _vector_at(field, self.grid.face_centers(d), t, self.grid.dim)[..., d]
            for d in range(self.grid.dim)
        )

    # The public one-shot methods are jit-compiled (once per simulation structure): run
    # eagerly, each of their operations, and the conjugate-gradient loop, would be
    # compiled on its own at every new shape.
    @filter_jit
    def project(self, faces: Faces, t: ArrayLike = 0.0) -> Faces:
        """The divergence-free part of `faces` under this simulation's walls and obstacles
        (at time `t`): the pressure projection alone. jit-compiled."""
        faces = self.check_faces(faces, "faces")
        t = jnp.asarray(t, self.grid.lower.dtype)
        solid, face_open, touch = self._obstacles(t)
        faces = self._impose(faces, solid, touch, t)
        faces, _, _ = project(
            faces, self.grid.spacing, self.boundary, solid, face_open, self.pressure, self.cg
        )
        return apply_walls(faces, self.boundary)

    @filter_jit
    def divergence(self, faces: Faces) -> Array:
        """The discrete divergence `D u` at the cell centres (zero in obstacles' cells is
        not enforced: read it on the fluid cells). jit-compiled."""
        faces = self.check_faces(faces, "faces")
        return divergence(faces, self.grid.spacing)

    def init(
        self,
        velocity: Any = None,
        density: Float[ArrayLike, "*cells"] | None = None,
        temperature: Float[ArrayLike, "*cells"] | None = None,
        *,
        t0: float = 0.0,
        project: bool = True,
    ) -> FluidState:
        """The initial state.

        **Arguments:**

        - `velocity`: `None` (at rest), a velocity field (`flowjax.AbstractField` or
          callable `(x, t) -> (3,)`) sampled at the faces at `t0`, or the face arrays.
        - `density`, `temperature`: cell arrays (default zero when the simulation has
          sources or buoyancy, otherwise `None`: no smoke).
        - `t0`: the start time.
        - `project`: make the initial velocity divergence-free (and impose walls).

        **Returns:** a [`flowjax.FluidState`][].
        """
        dtype = self.grid.lower.dtype
        t0 = jnp.asarray(t0, dtype)
        if velocity is None:
            faces = tuple(
                jax.device_put(np.zeros(self.grid.face_shape(d), dtype))
                for d in range(self.grid.dim)
            )
        elif isinstance(velocity, list | tuple):
            faces = self.check_faces(velocity, "velocity")
        else:
            faces = self.sample_faces(velocity, t0)
        if project:
            faces = self.project(faces, t0)
        smoke = self.has_smoke or density is not None or temperature is not None
        scalars = []
        for name, q in (("density", density), ("temperature", temperature)):
            if q is None:
                scalars.append(jnp.zeros(self.grid.shape, dtype) if smoke else None)
                continue
            q = jnp.asarray(q, dtype)
            if q.shape != self.grid.shape:
                raise ValueError(
                    f"Simulation.init: `{name}` must have the grid's cell shape "
                    f"{self.grid.shape}, got {q.shape}."
                )
            scalars.append(q)
        extra = {}
        if self.time_order == 2:
            extra = dict(previous=faces, pressure=jnp.zeros(self.grid.shape, dtype))
        state = FluidState(
            faces,
            scalars[0],
            scalars[1],
            t0,
            jnp.zeros((), dtype),
            jnp.zeros((), jnp.int32),
            **extra,
        )
        self._check_finite_now(state)
        return state

    def check_faces(self, faces: Any, name: str) -> Faces:
        """Check face arrays against the grid (trace time), naming the argument."""
        if not isinstance(faces, list | tuple) or len(faces) != self.grid.dim:
            raise ValueError(
                f"Simulation: `{name}` must be a tuple of {self.grid.dim} face arrays, got "
                f"{type(faces).__name__}"
                + (f" of length {len(faces)}" if isinstance(faces, list | tuple) else "")
                + "."
            )
        out = []
        for d, u in enumerate(faces):
            u = jnp.asarray(u)
            want = self.grid.face_shape(d)
            if u.shape != want:
                raise ValueError(
                    f"Simulation: `{name}[{d}]` must have shape {want} (the grid's cells "
                    f"{self.grid.shape} with one more face along axis {d}), got {u.shape}."
                )
            if not jnp.issubdtype(u.dtype, jnp.floating):
                u = u.astype(self.grid.lower.dtype)
            out.append(u)
        return tuple(out)

    def check_state(self, state: Any, name: str = "state") -> FluidState:
        """Check a state against this simulation (trace time), naming what is wrong."""
        if not isinstance(state, FluidState):
            raise ValueError(f"simulate: `{name}` must be a flowjax.FluidState, got {type(state)}.")
        self.check_faces(state.velocity, f"{name}.velocity")
        for q in ("density", "temperature"):
            value = getattr(state, q)
            if self.has_smoke and value is None:
                raise ValueError(
                    f"simulate: `{name}.{q}` is None but the simulation has smoke sources or "
                    "buoyancy; build the state with `sim.init(...)`."
                )
            if value is not None and value.shape != self.grid.shape:
                raise ValueError(
                    f"simulate: `{name}.{q}` must have the grid's cell shape "
                    f"{self.grid.shape}, got {value.shape}."
                )
        if self.time_order == 2 and (state.previous is None or state.pressure is None):
            raise ValueError(
                f"simulate: `{name}` lacks `previous` and `pressure`, which `time_order=2` "
                "needs; build the state with `sim.init(...)`."
            )
        return state

    @staticmethod
    def _check_finite_now(state: FluidState) -> None:
        for label, value in (
            ("velocity", state.velocity),
            ("density", state.density),
            ("temperature", state.temperature),
        ):
            for i, leaf in enumerate(jax.tree.leaves(value)):
                if is_concrete(leaf) and not np.all(np.isfinite(np.asarray(leaf))):
                    where = f"{label}[{i}]" if label == "velocity" else label
                    raise ValueError(f"Simulation.init: the initial `{where}` holds NaN or inf.")

    # -- one step ----------------------------------------------------------------------------

    def _obstacles(self, t: Array):
        if not self.obstacles:
            return None, None, ()
        touch = []
        solid = jnp.zeros(self.grid.shape, bool)
        for ob in self.obstacles:
            s = ob.solid(self.grid, t)
            solid = solid | s
            touch.append((ob, _face_touch(s, self.boundary)))
        open_faces = tuple(~m for m in _face_touch(solid, self.boundary))
        return solid, open_faces, tuple(touch)

    def _impose(self, faces: Faces, solid, touch, t: Array) -> Faces:
        faces = apply_walls(faces, self.boundary)
        if not touch:
            return faces
        out = list(faces)
        for ob, masks in touch:
            for d in range(self.grid.dim):
                v = ob.velocity_at(self.grid.face_centers(d), t, self.grid.dim)[..., d]
                out[d] = jnp.where(masks[d], v, out[d])
        return apply_walls(tuple(out), self.boundary)

    def _accelerations(self, state: FluidState, density, temperature, t: Array) -> list:
        dim = self.grid.dim
        acc = [jnp.zeros(self.grid.face_shape(d), self.grid.lower.dtype) for d in range(dim)]
        for f in self.forces:
            if isinstance(f, AbstractField) or callable(f):
                for d in range(dim):
                    acc[d] = acc[d] + _vector_at(f, self.grid.face_centers(d), t, dim)[..., d]
            else:
                acc = [a + f[d] for d, a in enumerate(acc)]
        if self.buoyancy is not None:
            b = self.buoyancy
            up = b.up % dim
            cell = -b.alpha * density + b.beta * (temperature - b.ambient)
            acc[up] = acc[up] + _cells_to_faces(cell, up, self.boundary)
        return acc

    def _step(self, state: FluidState, dt: Array) -> FluidState:
        grid, bnd = self.grid, self.boundary
        h = grid.spacing
        t, t1 = state.time, state.time + dt
        faces = state.velocity
        dim = grid.dim
        order2 = self.time_order == 2
        if order2:
            # The advecting velocity at the half step, extrapolated (Adams-Bashforth).
            carrier = tuple(1.5 * u - 0.5 * p for u, p in zip(faces, state.previous))
            grad_p = gradient(state.pressure, h, bnd, None)
            # What acts along the trajectory, half at its foot (advected with the
            # velocity) and half at its head (added after): the old pressure gradient
            # and the explicit half of Crank-Nicolson viscosity.
            carried = [u - 0.5 * dt * g for u, g in zip(faces, grad_p)]
            if self.viscosity is not None:
                carried = [
                    q + 0.5 * dt * self.viscosity * vector_laplacian(u, d, h, bnd, False)
                    for d, (q, u) in enumerate(zip(carried, faces))
                ]
            carried = apply_walls(tuple(carried), bnd)
        else:
            carrier, carried = faces, faces

        padded = pad_faces(carrier, grid, bnd)

        def vel(x):
            return velocity_at(padded, grid, bnd, x)

        second = self.advection.needs_forward
        new = []
        for d in range(dim):
            x = point_axes(grid, d)
            v0 = velocity_on_grid(carrier, bnd, d)
            back = trace(vel, x, dt, v0)
            fwd = trace(vel, x, -dt, v0) if second else None
            new.append(advect_quantity(carried[d], back, fwd, grid, bnd, d, self.advection))
        if order2:
            new = [q - 0.5 * dt * g for q, g in zip(new, grad_p)]
        density, temperature = state.density, state.temperature
        if density is not None or temperature is not None:
            # Density and temperature share their sample points: one pair of traces.
            x = point_axes(grid, None)
            v0 = velocity_on_grid(carrier, bnd, None)
            back = trace(vel, x, dt, v0)
            fwd = trace(vel, x, -dt, v0) if second else None
            if density is not None:
                density = advect_quantity(density, back, fwd, grid, bnd, None, self.advection)
            if temperature is not None:
                temperature = advect_quantity(
                    temperature, back, fwd, grid, bnd, None, self.advection
                )
        for source in self.sources:
            inside = source.inside(grid, t)
            rate_d, rate_t = source.rates(t)
            density = density + dt * rate_d * inside
            temperature = temperature + dt * rate_t * inside
        solid, face_open, touch = self._obstacles(t1)
        if solid is not None and density is not None:
            density = jnp.where(solid, 0.0, density)
            temperature = jnp.where(solid, 0.0, temperature)
        if self.forces or self.buoyancy is not None:
            acc = self._accelerations(state, density, temperature, t)
            new = [u + dt * a for u, a in zip(new, acc)]
        faces = self._impose(tuple(new), solid, touch, t1)
        failed = jnp.array(False)
        if self.viscosity is not None:
            free = side_masks(grid.shape, bnd)
            if face_open is not None:
                free = tuple(f & o for f, o in zip(free, face_open))
            theta = 1.0 if self.viscosity_scheme == "backward-euler" else 0.5
            spectral = bnd.all_periodic and not self.obstacles
            faces, bad = diffuse(
                faces,
                h,
                bnd,
                free,
                self.viscosity * dt,
                theta,
                spectral,
                self.cg,
                add_explicit=not order2,
            )
            failed = failed | bad
        if self.guidance is not None:
            faces = self.guidance.apply(faces, grid, t1, dt)
            faces = self._impose(faces, solid, touch, t1)
        faces, phi, bad = project(faces, h, bnd, solid, face_open, self.pressure, self.cg)
        faces = apply_walls(faces, bnd)
        failed = failed | bad
        # A NaN reaching a solve also fails it: name the NaN, as without a solve.
        status = _first(state.status, _nonfinite_code(faces, density, temperature))
        status = _first(status, jnp.where(failed, SimulationStatus.SOLVER_FAILED, 0))
        extra = {}
        if order2:
            extra = dict(previous=state.velocity, pressure=state.pressure + phi / dt)
        return FluidState(faces, density, temperature, t1, state.cfl, status, **extra)

    def cfl_number(self, state: FluidState, dt: ArrayLike) -> Float[Array, ""]:
        """The CFL number of a step of `dt` from `state`: `dt * sum_d max|u_d| / h_d`."""
        h = self.grid.spacing
        speed = sum(jnp.max(jnp.abs(u)) / h[d] for d, u in enumerate(state.velocity))
        return jnp.asarray(dt) * speed

    def step(self, state: FluidState, dt: ArrayLike) -> FluidState:
        """Advance `state` by `dt`, applying the `cfl` policy.

        `dt` must be a positive finite scalar, as for [`flowjax.simulate`][]: a `ValueError`
        when it holds a value, a runtime error inside `jit` (a step of `dt <= 0` would run
        the flow backwards).

        **Returns:** the new [`flowjax.FluidState`][] (its `cfl` is this step's CFL
        number, its `status` the first problem met so far).
        """
        state = self.check_state(state)
        dt = _check_dt(dt, self.grid.lower.dtype, "Simulation.step")
        return self._advance(state, dt)

    def _advance(self, state: FluidState, dt: Array) -> FluidState:
        """[`step`][] without its checks, for callers that checked `state` and `dt`."""
        cfl = self.cfl_number(state, dt)
        if self.cfl == "substep":
            n = jnp.clip(jnp.ceil(cfl / self.max_cfl), 1, self.max_substeps).astype(jnp.int32)
            sub = dt / n

            def body(s, k):
                s = jax.lax.cond(k < n, lambda s: self._step(s, sub), lambda s: s, s)
                return s, None

            new, _ = jax.lax.scan(body, state, jnp.arange(self.max_substeps))
            over = cfl / n > self.max_cfl
        else:
            over = cfl > self.max_cfl
            if self.cfl == "error":
                state = error_if(state, over, _MESSAGES[SimulationStatus.CFL_EXCEEDED])
            new = self._step(state, dt)
        status = _first(new.status, jnp.where(over, SimulationStatus.CFL_EXCEEDED, 0))
        return eqx.tree_at(lambda s: (s.cfl, s.status), new, (cfl, status))

    @renamed_keywords(n_frames="n_steps")
    def run(self, state: FluidState, n_steps: int, dt: ArrayLike = 1.0 / 30.0, **kwargs):
        """`flowjax.simulate(self, state, n_steps, dt, **kwargs)`."""
        return simulate(self, state, n_steps, dt, **kwargs)


def _first(status: Array, new: Array) -> Array:
    return jnp.where(status != 0, status, new).astype(jnp.int32)


def _check_value(value: Array, bad, what: str) -> Array:
    """`value` checked by `bad(value)`: a `ValueError` ("`what`, got ...") now if it holds
    values, else (inside `jit`) a runtime error."""
    if is_concrete(value):
        if bool(bad(value)):
            arr = np.asarray(value)
            raise ValueError(f"{what}, got {str(arr[()]) if arr.ndim == 0 else arr.tolist()}.")
        return value
    return error_if(value, bad(value), f"{what}.")


def _check_dt(dt: ArrayLike, dtype, owner: str) -> Array:
    """The time step as a scalar array, checked positive and finite (a `ValueError` now, or
    a runtime error inside `jit`)."""
    dt = jnp.asarray(dt, dtype)
    if dt.shape != ():
        raise ValueError(f"{owner}: `dt` must be a scalar, got shape {dt.shape}.")
    return _check_value(
        dt,
        lambda v: ~(jnp.isfinite(v) & (v > 0)),
        f"{owner}: `dt` must be a positive finite time step",
    )


def _check_boundary_values(grid: MACGrid, boundary: Boundary) -> Boundary:
    """The boundary's wall velocities checked against the box: finite (again, for a
    boundary whose values were replaced after construction), and, when no side is open,
    with no net normal flux through the walls (a closed box keeps its volume; a projection
    could not make such a flow divergence-free). A `ValueError` now, or a runtime error
    inside `jit`."""
    v = boundary.velocity
    v = check_wall_velocity(v, "Simulation: `boundary.velocity`")
    walls = [a for a in range(grid.dim) if not boundary.is_periodic(a)]
    if not boundary.has_open and walls:
        # Concrete values are checked in NumPy (eagerly, each `jnp` operation would
        # compile on its own), traced ones in the program.
        concrete = is_concrete(v) and is_concrete(grid.lower) and is_concrete(grid.upper)
        xp = np if concrete else jnp
        w = np.asarray(v) if concrete else v
        length = (
            (np.asarray(grid.upper) - np.asarray(grid.lower))
            if concrete
            else (grid.upper - grid.lower)
        )
        area = [xp.prod(xp.delete(length, a)) for a in range(grid.dim)]
        net = sum((w[a, 1, a] - w[a, 0, a]) * area[a] for a in walls)
        scale = sum((xp.abs(w[a, 1, a]) + xp.abs(w[a, 0, a])) * area[a] for a in walls)
        eps = 64 * np.finfo(w.dtype).eps
        if concrete:
            if bool(abs(net) > eps * scale):
                raise ValueError(
                    "Simulation: the walls' normal velocities (`boundary.velocity[a, s, a]`) "
                    f"move a net volume of {float(net):.6g} per unit time out of the closed "
                    "box; a closed box keeps its volume (make the normal velocities balance, "
                    "or open a side)."
                )
        else:
            v = error_if(
                v,
                jnp.abs(net) > eps * scale,
                "Simulation: the walls' normal velocities move a net volume out of the closed box.",
            )
    if v is boundary.velocity:
        return boundary
    return eqx.tree_at(lambda b: b.velocity, boundary, v)


def _nonfinite_code(faces, density, temperature) -> Array:
    code = jnp.array(0, jnp.int32)
    if temperature is not None:
        code = jnp.where(jnp.all(jnp.isfinite(temperature)), code, 4)
    if density is not None:
        code = jnp.where(jnp.all(jnp.isfinite(density)), code, 3)
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(u)) for u in faces]))
    return jnp.where(ok, code, 2).astype(jnp.int32)


def _face_touch(solid: Array, boundary: Boundary) -> Faces:
    """Per axis: the faces that touch a solid cell on either side."""
    out = []
    for d in range(solid.ndim):
        lo = jnp.take(solid, jnp.array([0]), axis=d)
        hi = jnp.take(solid, jnp.array([solid.shape[d] - 1]), axis=d)
        if boundary.is_periodic(d):
            before = jnp.concatenate([hi, solid], axis=d)
            after = jnp.concatenate([solid, lo], axis=d)
        else:
            before = jnp.concatenate([lo, solid], axis=d)
            after = jnp.concatenate([solid, hi], axis=d)
        out.append(before | after)
    return tuple(out)


def _cells_to_faces(q: Array, d: int, boundary: Boundary) -> Array:
    """Average a cell field onto the faces normal to axis `d` (the side faces copy)."""
    lo = jnp.take(q, jnp.array([0]), axis=d)
    hi = jnp.take(q, jnp.array([q.shape[d] - 1]), axis=d)
    if boundary.is_periodic(d):
        padded = jnp.concatenate([hi, q, lo], axis=d)
    else:
        padded = jnp.concatenate([lo, q, hi], axis=d)
    n = padded.shape[d]
    return 0.5 * (
        jnp.take(padded, jnp.arange(n - 1), axis=d) + jnp.take(padded, jnp.arange(1, n), axis=d)
    )


# -- running ---------------------------------------------------------------------------------


def _max_divergence(sim: Simulation, state: FluidState) -> Array:
    div = divergence(state.velocity, sim.grid.spacing)
    if sim.obstacles:
        solid, _, _ = sim._obstacles(state.time)
        div = jnp.where(solid, 0.0, div)
    return jnp.max(jnp.abs(div)) * jnp.min(sim.grid.spacing)


@filter_jit
def _simulate(sim, state, n_steps, dt, steps_per_frame, checkpoint, throw):
    # `simulate` checked a concrete `dt`; this checks one traced by a caller's `jit`, once.
    dt = _check_dt(dt, dt.dtype, "simulate")

    def frame(s):
        return (s.velocity, s.density, s.temperature, _max_divergence(sim, s))

    def one_frame(carry, _):
        def one_step(c, _):
            s, cfl = c
            s = sim._advance(s, dt)
            return (s, jnp.maximum(cfl, s.cfl)), None

        (s, cfl), _ = jax.lax.scan(
            one_step, (carry, jnp.zeros((), dt.dtype)), None, length=steps_per_frame
        )
        return s, (frame(s), cfl)

    final, (frames, cfls) = scan_steps(one_frame, state, n_steps, checkpoint)
    first = frame(state)
    stacked = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], axis=0), first, frames)
    velocity, density, temperature, div = stacked
    cfl = jnp.concatenate([state.cfl[None], cfls])
    times = state.time + dt * steps_per_frame * jnp.arange(n_steps + 1, dtype=dt.dtype)
    status = final.status
    if throw:
        for code, message in _MESSAGES.items():
            if code == SimulationStatus.CFL_EXCEEDED and sim.cfl != "error":
                continue
            status = error_if(status, status == code, message)
    return SimulationRecord(
        times, velocity, density, temperature, cfl, div, status, final, sim.grid, sim.boundary
    )


@renamed_keywords(n_frames="n_steps")
def simulate(
    sim: Simulation,
    state: FluidState | None = None,
    n_steps: int = 1,
    dt: ArrayLike = 1.0 / 30.0,
    *,
    steps_per_frame: int = 1,
    checkpoint: bool | int = True,
    throw: bool = True,
) -> SimulationRecord:
    """Run a [`flowjax.Simulation`][] and record its frames.

    jit-compiled (once per simulation structure, frame count and step count: changing
    `dt` or any value inside `sim` or `state` does not recompile) and differentiable:
    the frames are a checkpointed scan (`equinox.internal.scan(kind="checkpointed")`),
    so reverse mode stores `O(sqrt(n_steps))` states.

    As in [`flowjax.advect`][], [`flowjax.simulate_particles`][] and
    [`flowjax.simulate_turbulence`][], `n_steps` counts the recorded steps (frames) after
    the initial state and the record holds `n_steps + 1` of them; `dt` is the step of
    the integrator, and `steps_per_frame` of them make one recorded step (default 1, when
    the frames are `dt` apart as in the other three).

    **Arguments:**

    - `sim`: the simulation.
    - `state`: the initial [`flowjax.FluidState`][]; default `sim.init()` (at rest).
    - `n_steps`: the frames to record after the initial one. (Its old name, `n_frames`,
      still works, with a `DeprecationWarning`, until the next release.)
    - `dt`: the time step of the solver (scene seconds).
    - `steps_per_frame`: solver steps between recorded frames; the frames are
      `dt * steps_per_frame` apart.
    - `checkpoint`: `True` (about `sqrt(n_steps)` checkpoints), a number of
      checkpoints, or `False` (a plain scan).
    - `throw`: raise on a non-finite state or a failed solve (and a CFL number past
      `max_cfl` when `sim.cfl == "error"`); with `False` the problem is reported in
      `record.status` only.

    **Returns:** a [`flowjax.SimulationRecord`][] with `n_steps + 1` frames;
    `record.to_field()` is the flow as a `flowjax.SimulatedField`.

    **Example:**

    ```python
    grid = flowjax.MACGrid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], (64, 64, 64))
    sim = flowjax.Simulation(
        grid,
        sources=flowjax.SmokeSource(flowjax.Sphere([0.5, 0.5, 0.1], 0.08), 1.0, 4.0),
        buoyancy=flowjax.Buoyancy(alpha=0.1, beta=1.0),
    )
    record = flowjax.simulate(sim, sim.init(), n_steps=90, dt=1 / 30)
    ```
    """
    if not isinstance(sim, Simulation):
        raise ValueError(f"simulate: `sim` must be a flowjax.Simulation, got {type(sim)}.")
    if state is None:
        state = sim.init()
    state = sim.check_state(state)
    for name, value in (("n_steps", n_steps), ("steps_per_frame", steps_per_frame)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"simulate: `{name}` must be a positive Python int, got {value!r}.")
    dt = _check_dt(dt, sim.grid.lower.dtype, "simulate")
    # Values replaced after construction (`eqx.tree_at`) are checked again here.
    boundary = _check_boundary_values(sim.grid, sim.boundary)
    if boundary is not sim.boundary:
        sim = eqx.tree_at(lambda s: s.boundary, sim, boundary)
    if sim.cfl == "error" and is_concrete(dt) and all(is_concrete(u) for u in state.velocity):
        cfl = float(sim.cfl_number(state, dt))
        if cfl > sim.max_cfl:
            raise ValueError(
                f"simulate: `dt` = {float(dt):g} gives a CFL number of {cfl:.3g} on the initial "
                f"state, past `max_cfl` = {sim.max_cfl:g}; lower `dt` or use cfl='substep'."
            )
    return _simulate(sim, state, int(n_steps), dt, int(steps_per_frame), checkpoint, throw)
