"""The grid fluid solver against independent references: exact Navier-Stokes solutions,
the discrete continuity equation, exact advection, finite differences, and published
benchmark data (Gates 1994, sections 1.2.3 and 4.6)."""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax
from flowjax._simulate._solve import _cg

from .helpers import parametrize

NU = 0.05
TWO_PI = 2 * np.pi


class TaylorGreen(flowjax.AbstractField):
    """The decaying 2D Taylor-Green vortex on `[0, 2 pi]^2`, an exact Navier-Stokes flow:
    `u = sin x cos y e^(-2 nu t)`, `v = -cos x sin y e^(-2 nu t)`."""

    nu: float = eqx.field(static=True)

    def __call__(self, x, t=0.0):
        decay = jnp.exp(-2 * self.nu * t)
        return jnp.stack(
            [
                jnp.sin(x[0]) * jnp.cos(x[1]) * decay,
                -jnp.cos(x[0]) * jnp.sin(x[1]) * decay,
                jnp.zeros_like(x[0]),
            ]
        )


def rms_error(sim, faces, field, t):
    exact = sim.sample_faces(field, t)
    diff = np.concatenate([np.ravel(np.asarray(a) - np.asarray(b)) for a, b in zip(faces, exact)])
    return float(np.sqrt(np.mean(diff**2)))


def taylor_green_error(n, time_order=2, advection="maccormack", t_end=1.0):
    grid = flowjax.MACGrid([0.0, 0.0], [TWO_PI, TWO_PI], (n, n))
    sim = flowjax.Simulation(
        grid,
        flowjax.Boundary.periodic(2),
        viscosity=NU,
        viscosity_scheme="crank-nicolson",
        advection=advection,
        time_order=time_order,
    )
    field = TaylorGreen(NU)
    steps = n // 2  # dt proportional to h: CFL about 0.58
    record = flowjax.simulate(sim, sim.init(field), n_steps=steps, dt=t_end / steps)
    assert int(record.status) == 0
    return rms_error(sim, record.state.velocity, field, t_end), record


# -- Taylor-Green ------------------------------------------------------------------------------


@pytest.mark.slow
def test_taylor_green_decay(x64):
    err16, _ = taylor_green_error(16)
    err32, record = taylor_green_error(32)
    # The flow keeps its shape and decays at the exact rate: kinetic energy ~ e^(-4 nu t).
    energy = [sum(float(jnp.sum(u[k] ** 2)) for u in record.velocity) for k in (0, -1)]
    assert energy[1] / energy[0] == pytest.approx(np.exp(-4 * NU * 1.0), rel=2e-3)
    assert err32 < 5e-4
    order = np.log2(err16 / err32)
    print(f"Taylor-Green rms error: n=16 {err16:.3e}, n=32 {err32:.3e}, order {order:.2f}")
    assert order > 1.7
    assert float(jnp.max(record.divergence)) < 1e-12


@pytest.mark.slow
def test_taylor_green_order(x64):
    # dt proportional to h, so this is the order in space and time together.
    errors = {n: taylor_green_error(n)[0] for n in (16, 32, 64, 128)}
    orders = [np.log2(errors[a] / errors[b]) for a, b in ((16, 32), (32, 64), (64, 128))]
    print("second-order path:", errors, orders)
    assert min(orders) >= 1.8
    # The Stable Fluids splitting (time_order=1) is first order in time, as its theory says:
    # the pressure acts only at the end of each step.
    first = {n: taylor_green_error(n, time_order=1)[0] for n in (32, 64, 128)}
    orders1 = [np.log2(first[a] / first[b]) for a, b in ((32, 64), (64, 128))]
    print("Stable Fluids splitting:", first, orders1)
    assert 0.8 <= min(orders1) and max(orders1) <= 1.3


# -- projection --------------------------------------------------------------------------------


BOUNDARIES = {
    "periodic": lambda dim: flowjax.Boundary.periodic(dim),
    "free-slip": lambda dim: flowjax.Boundary.closed(dim, "free-slip"),
    "no-slip": lambda dim: flowjax.Boundary.closed(dim, "no-slip"),
    "lid": lambda dim: flowjax.Boundary.lid_driven(dim, 1.0),
    "open": lambda dim: flowjax.Boundary(["free-slip"] * (dim - 1) + [("no-slip", "open")]),
    "mixed": lambda dim: flowjax.Boundary(["periodic"] + ["no-slip"] * (dim - 1)),
}


def _max_abs(a) -> float:
    # In NumPy: an eager `jnp.max(jnp.abs(...))` compiles two programs per shape.
    return float(np.max(np.abs(np.asarray(a))))


# The obstacle's cells, in one program (eagerly, a program per operation).
_solid = eqx.filter_jit(lambda obstacles, grid, t: obstacles.solid(grid, t))


# Every boundary kind, with and without an obstacle, in 2D and 3D: by default a covering
# subset chosen for cost (each kind once, one obstacle, whose CG solve is a program of
# several seconds, and one 3D box); the rest of the product in the slow suite. No-slip walls
# are projected by default in the lid's case (the lid is a no-slip box with a moving wall)
# and by the steps of the no-slip box below (test_nan_force_with_viscosity_between_walls_
# is_reported checks their divergence); their closed box without an obstacle is slow.
@parametrize(
    "obstacle, kind, dim",
    list(itertools.product([False, True], BOUNDARIES, [2, 3])),
    default=[
        (False, "periodic", 3),
        (False, "free-slip", 2),
        (False, "open", 2),
        (True, "lid", 2),
        (False, "mixed", 2),
    ],
)
def test_projection_divergence(x64, dim, kind, obstacle):
    shape = (12, 10, 8)[:dim]
    grid = flowjax.MACGrid(np.zeros(dim), [1.0, 1.2, 0.9][:dim], shape)
    obstacles = None
    if obstacle:
        center = np.array([0.45, 0.6, 0.45])[:dim]
        obstacles = flowjax.Obstacle(
            lambda x, t: jnp.linalg.norm(x[:dim] - center) - 0.25,
            velocity=np.full((dim,), 0.3),
        )
    sim = flowjax.Simulation(grid, BOUNDARIES[kind](dim), obstacles=obstacles)
    expected = flowjax.CGPressure if obstacle or kind == "open" else flowjax.SpectralPressure
    assert isinstance(sim.pressure, expected)
    rng = np.random.default_rng(0)
    faces = tuple(jax.device_put(rng.normal(size=grid.face_shape(d))) for d in range(dim))
    before = _max_abs(sim.divergence(faces))
    projected = sim.project(faces)
    div = np.asarray(sim.divergence(projected))
    if obstacle:
        solid = np.asarray(_solid(obstacles, grid, jax.device_put(np.float64(0.0))))
        assert 0 < int(np.sum(solid)) < solid.size
        div = np.where(solid, 0.0, div)
    # FFT/DCT: exact to round-off; CG: its 1e-12 relative tolerance.
    tol = 1e-13 if isinstance(sim.pressure, flowjax.SpectralPressure) else 1e-11
    assert _max_abs(div) < tol * before
    # Projecting twice changes nothing (a projection), and the walls' normal velocity is
    # the walls'.
    again = sim.project(projected)
    for a, b in zip(again, projected):
        np.testing.assert_allclose(a, b, atol=1e-9)
    lid = BOUNDARIES[kind](dim)
    for d in range(dim):
        if not lid.is_periodic(d):
            low, high = lid.kinds[d]
            u = np.asarray(projected[d])
            if low != "open":
                np.testing.assert_allclose(np.take(u, 0, axis=d), 0.0, atol=1e-12)
            if high != "open":
                np.testing.assert_allclose(np.take(u, -1, axis=d), 0.0, atol=1e-12)


def test_projection_of_divergence_free_field_is_identity(x64):
    # The projection removes gradients only: a discretely divergence-free field (the curl
    # of a stream function on the nodes) is returned unchanged. (The box and lattice of
    # test_projection_divergence's free-slip case: the same compiled programs.)
    nx, ny = 12, 10
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.2], (nx, ny))
    sim = flowjax.Simulation(grid, flowjax.Boundary.closed(2))
    hx, hy = 1.0 / nx, 1.2 / ny
    xs, ys = np.linspace(0, 1.0, nx + 1), np.linspace(0, 1.2, ny + 1)
    # Zero on the walls.
    psi = np.outer(np.sin(np.pi * xs) ** 2, np.sin(np.pi * ys / 1.2) ** 2)
    u = np.diff(psi, axis=1) / hy  # u = d psi / dy on x-faces
    v = -np.diff(psi, axis=0) / hx
    faces = (jax.device_put(u), jax.device_put(v))
    assert _max_abs(sim.divergence(faces)) < 1e-12
    for a, b in zip(sim.project(faces), faces):
        np.testing.assert_allclose(a, b, atol=1e-12)


# -- advection ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_gaussian_carried_by_uniform_flow():
    n = 48
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.0], (n, n))
    sim = flowjax.Simulation(grid, flowjax.Boundary.periodic(2))
    c0, sigma, speed = np.array([0.3, 0.4]), 0.07, np.array([0.8, 0.5])
    x = np.asarray(grid.cell_centers())

    def gaussian(center):
        d = x - center
        d = d - np.round(d)  # periodic distance
        return np.exp(-np.sum(d**2, axis=-1) / (2 * sigma**2))

    state = sim.init(lambda p, t: jnp.array([0.8, 0.5, 0.0]), density=gaussian(c0))
    t_end = 1.25  # one full turn in x plus a bit, 0.625 of a turn in y
    record = flowjax.simulate(sim, state, n_steps=50, dt=t_end / 50)
    rho = np.asarray(record.state.density)
    expected = gaussian(c0 + speed * t_end)
    # Centroid (circular mean, for the periodic box).
    angles = 2 * np.pi * x
    centroid = np.mod(
        np.arctan2(
            np.sum(rho[..., None] * np.sin(angles), axis=(0, 1)),
            np.sum(rho[..., None] * np.cos(angles), axis=(0, 1)),
        )
        / (2 * np.pi),
        1.0,
    )
    np.testing.assert_allclose(centroid, np.mod(c0 + speed * t_end, 1.0), atol=0.2 / n)
    # Shape: close to the exact translate after 50 steps of fractional-cell shifts
    # (MacCormack is not conservative: the limiter costs a little mass; plain
    # semi-Lagrangian would leave a peak of 0.64 and an rms error of 0.038 here).
    assert rho.sum() == pytest.approx(expected.sum(), rel=0.02)
    assert rho.max() > 0.88
    assert np.sqrt(np.mean((rho - expected) ** 2)) < 0.02
    # The velocity itself stays uniform (it is advected by itself and projected).
    np.testing.assert_allclose(record.state.velocity[0], 0.8, atol=1e-5)


# -- guidance (the continuum of control) -------------------------------------------------------


@pytest.mark.slow
def test_guidance_continuum(x64):
    n = 16
    grid = flowjax.MACGrid([0.0, 0.0], [TWO_PI, TWO_PI], (n, n))
    boundary = flowjax.Boundary.periodic(2)
    designed = TaylorGreen(0.0)  # divergence-free, steady

    def initial(p, t):
        return jnp.array([jnp.cos(p[1]), 0.5 * jnp.sin(p[0]), 0.0])

    free = flowjax.Simulation(grid, boundary, viscosity=0.02)
    record_free = flowjax.simulate(free, free.init(initial), n_steps=4, dt=0.1)

    def guided(w):
        sim = flowjax.Simulation(
            grid, boundary, viscosity=0.02, guidance=flowjax.Guidance(designed, weight=w)
        )
        return sim, flowjax.simulate(sim, sim.init(initial), n_steps=4, dt=0.1)

    # w = 0: the free run, to round-off (the guided run is another compiled program, and
    # XLA promises no bit-identity across programs: they may contract a product and a sum
    # into one rounding in one and not the other).
    _, record0 = guided(0.0)
    for a, b in zip(record0.velocity, record_free.velocity):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14)
    # w = 1: exactly the projection of the designed flow on the grid, which is the
    # designed flow to the discretisation error.
    sim1, record1 = guided(1.0)
    target = sim1.project(sim1.sample_faces(designed, 0.4))
    for a, b in zip(record1.state.velocity, target):
        np.testing.assert_allclose(a, b, atol=1e-12)
    assert rms_error(sim1, record1.state.velocity, designed, 0.4) < 0.02
    # In between: the distance to the designed flow falls as w rises, and every frame is
    # divergence-free to round-off.
    distances = []
    for w in (0.0, 0.25, 0.5, 0.75, 1.0):
        sim, record = guided(w)
        distances.append(rms_error(sim, record.state.velocity, designed, 0.4))
        assert float(jnp.max(record.divergence)) < 1e-13
    assert np.all(np.diff(distances) < 0)
    # A weight that varies in space: follow the design in the left half only.
    sim_half = flowjax.Simulation(
        grid,
        boundary,
        viscosity=0.02,
        guidance=flowjax.Guidance(designed, weight=lambda x, t: (x[0] < np.pi).astype(float)),
    )
    rec = flowjax.simulate(sim_half, sim_half.init(initial), n_steps=4, dt=0.1)
    assert float(jnp.max(rec.divergence)) < 1e-13


# -- gradients ---------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("with_obstacle", [False, True])
def test_gradient_matches_finite_differences(x64, with_obstacle):
    # With the obstacle: CG pressure and CG viscosity (implicit differentiation through
    # `lax.custom_linear_solve`); without (the quick default): the DCT pressure solve.
    n = 12
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.0], (n, n))
    obstacles = None
    if with_obstacle:
        obstacles = flowjax.Obstacle(flowjax.Sphere(jnp.array([0.6, 0.55, 0.0]), 0.15))

    def loss(params):
        beta, rate = params
        sim = flowjax.Simulation(
            grid,
            flowjax.Boundary.closed(2, "no-slip"),
            viscosity=0.01 if with_obstacle else None,
            advection="semi-lagrangian",
            sources=flowjax.SmokeSource(
                flowjax.Sphere(jnp.array([0.4, 0.2, 0.0]), 0.12), density=rate, temperature=1.0
            ),
            buoyancy=flowjax.Buoyancy(alpha=0.1, beta=beta),
            obstacles=obstacles,
        )
        record = flowjax.simulate(sim, sim.init(), n_steps=3, dt=0.05, checkpoint=2)
        u = record.state.velocity
        return jnp.sum(u[1] ** 2) + jnp.sum(record.state.density * grid.cell_centers()[..., 1])

    params = jnp.array([1.3, 0.7])
    grad = jax.grad(loss)(params)
    eps = 1e-6
    fd = jnp.stack(
        [(loss(params + eps * e) - loss(params - eps * e)) / (2 * eps) for e in jnp.eye(2)]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-5)
    assert float(jnp.abs(grad[0])) > 0


# -- schemes as objects ------------------------------------------------------------------------


class _Upwind(flowjax.AbstractAdvection):
    # A scheme of a user's own: plain semi-Lagrangian written through the protocol.
    needs_forward = False

    def __call__(self, q, back, forward, read):
        return read(q, back)


class _Jacobi(flowjax.AbstractPressure):
    # A pressure solver of a user's own: the CG solve with a tighter tolerance of its own.
    def solve(self, rhs, h, boundary, solid, face_open, cg):
        return flowjax.CGPressure().solve(
            rhs, h, boundary, solid, face_open, flowjax.CGSettings(rtol=1e-7)
        )


# A run of a lid-driven cavity, which the tests below share: each simulation structure is
# one compiled program of several seconds, and every value here is an array leaf of it
# (`test_values_do_not_retrace`), so runs of other speeds, viscosities and time steps reuse
# it. With viscosity between walls, both the viscosity and the pressure solves are CG.
_LID_GRID = ([0.0, 0.0], [1.0, 1.0], (12, 12))
_LID_STEPS = 3


def _lid_simulation(viscosity=0.01, speed=1.0, advection="semi-lagrangian", pressure="cg"):
    return flowjax.Simulation(
        flowjax.MACGrid(*_LID_GRID),
        flowjax.Boundary.lid_driven(2, speed),
        viscosity=viscosity,
        advection=advection,
        pressure=pressure,
    )


# Slow: schemes as objects (one's own is a new program); the built-in schemes' runs and
# their projection are checked by default (test_projection_divergence,
# test_values_do_not_retrace), and the names' errors by test_bad_input_errors.
@pytest.mark.slow
def test_advection_and_pressure_schemes_are_objects():
    # The names are shorthands for the objects, and a scheme of one's own is taken as a
    # built-in one: the same run, and a divergence-free projection.
    grid = flowjax.MACGrid(*_LID_GRID)
    lid = flowjax.Boundary.lid_driven(2)

    # The three runs start from one initial state (the fluid at rest), made once: each
    # scheme's `init` would compile its own projection.
    start = _lid_simulation().init()

    def run(**kw):
        sim = _lid_simulation(**kw)
        return sim, flowjax.simulate(sim, start, n_steps=_LID_STEPS, dt=0.02)

    _, by_name = run(advection="semi-lagrangian", pressure="cg")
    sim, by_object = run(advection=flowjax.SemiLagrangian(), pressure=flowjax.CGPressure())
    for a, b in zip(by_name.state.velocity, by_object.state.velocity):
        np.testing.assert_array_equal(a, b)
    # The schemes of one's own are a new structure, hence a new program: its step (a
    # program of less than half the size of a whole run's, and the code that `simulate`
    # loops over), twice, against the run's second frame. (From rest the first step
    # advects nothing; the second advects the lid's flow.)
    own_sim = _lid_simulation(advection=_Upwind(), pressure=_Jacobi())
    own = _step(own_sim, _step(own_sim, start, 0.02), 0.02)
    for a, b in zip(by_name.velocity, own.velocity):
        np.testing.assert_allclose(np.asarray(a)[2], b, atol=1e-5)  # (indexed in NumPy)
    assert int(own.status) == 0 and isinstance(own_sim.pressure, _Jacobi)
    with pytest.raises(ValueError, match="`advection` must be one of .*AbstractAdvection"):
        flowjax.Simulation(grid, lid, advection="upwind")
    with pytest.raises(ValueError, match="`pressure` must be .*AbstractPressure"):
        flowjax.Simulation(grid, lid, pressure=object())


# -- bad input ---------------------------------------------------------------------------------


def test_n_frames_is_the_deprecated_name_of_n_steps():
    # One vocabulary with advect, simulate_particles and simulate_turbulence: `n_steps`
    # recorded steps after the initial state. (The shared cavity run: no new program.)
    sim = _lid_simulation()
    n = _LID_STEPS
    new = flowjax.simulate(sim, sim.init(), n_steps=n, dt=0.02)
    with pytest.warns(DeprecationWarning, match="simulate's `n_frames` is now `n_steps`"):
        old = flowjax.simulate(sim, sim.init(), n_frames=n, dt=0.02)
    np.testing.assert_array_equal(old.times, new.times)
    assert old.times.shape == (n + 1,)
    with pytest.warns(DeprecationWarning, match="Simulation.run's `n_frames` is now `n_steps`"):
        ran = sim.run(sim.init(), n_frames=n, dt=0.02)
    np.testing.assert_array_equal(ran.times, new.times)
    with pytest.raises(TypeError, match="not both `n_steps` and `n_frames`"):
        flowjax.simulate(sim, sim.init(), n_steps=n, n_frames=n)


def test_bad_input_errors():
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.0], (8, 8))
    sim = flowjax.Simulation(grid, flowjax.Boundary.periodic(2))
    # (Arrays made in NumPy: an eager `jnp.zeros` compiles a program per shape.)
    zeros = lambda shape: jax.device_put(np.zeros(shape))  # noqa: E731
    with pytest.raises(ValueError, match=r"`velocity\[1\]` must have shape \(8, 9\)"):
        sim.init((zeros((9, 8)), zeros((8, 8))))
    with pytest.raises(ValueError, match="`density` must have the grid's cell shape"):
        sim.init(density=zeros((8, 7)))
    with pytest.raises(ValueError, match=r"initial `velocity\[0\]` holds NaN"):
        sim.init((jax.device_put(np.full((9, 8), np.nan)), zeros((8, 9))))
    state = sim.init()
    bad = eqx.tree_at(lambda s: s.velocity, state, (zeros((8, 8)), zeros((8, 9))))
    with pytest.raises(ValueError, match=r"`state.velocity\[0\]` must have shape \(9, 8\)"):
        flowjax.simulate(sim, bad, n_steps=1)
    with pytest.raises(ValueError, match="MACGrid: `lower` must have shape"):
        flowjax.MACGrid([0.0, 0.0, 0.0], [1.0, 1.0], (8, 8))
    with pytest.raises(ValueError, match="Boundary: `kinds\\[0\\]` is periodic on one side"):
        flowjax.Boundary([("periodic", "no-slip"), "no-slip"])
    with pytest.raises(ValueError, match="`boundary` must be a flowjax.Boundary with 2 axes"):
        flowjax.Simulation(grid, flowjax.Boundary.periodic(3))
    with pytest.raises(ValueError, match="`dt` must be a positive finite"):
        flowjax.simulate(sim, state, n_steps=1, dt=-0.1)
    with pytest.raises(ValueError, match="`n_steps` must be a positive Python int"):
        flowjax.simulate(sim, state, n_steps=0)
    with pytest.raises(ValueError, match="pressure='spectral'` needs a box without obstacles"):
        flowjax.Simulation(
            grid,
            pressure="spectral",
            obstacles=flowjax.Obstacle(jax.device_put(np.zeros((8, 8), bool))),
        )


@pytest.mark.slow
def test_cfl_policies():
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.0], (16, 16))

    def swirl(p, t):
        return jnp.array([jnp.sin(2 * np.pi * p[1]), jnp.sin(2 * np.pi * p[0]), 0.0])

    dt = 1.0  # about 30 cells per step
    flag = flowjax.Simulation(grid, flowjax.Boundary.periodic(2), max_cfl=4.0)
    record = flowjax.simulate(flag, flag.init(swirl), n_steps=2, dt=dt)
    assert int(record.status) == flowjax.SimulationStatus.CFL_EXCEEDED
    assert float(record.cfl[1]) > 20
    error = flowjax.Simulation(grid, flowjax.Boundary.periodic(2), max_cfl=4.0, cfl="error")
    message = r"CFL number of 3\d\.\d on the initial state, past `max_cfl` = 4"
    with pytest.raises(ValueError, match=message):
        flowjax.simulate(error, error.init(swirl), n_steps=2, dt=dt)
    sub = flowjax.Simulation(
        grid, flowjax.Boundary.periodic(2), max_cfl=4.0, cfl="substep", max_substeps=10
    )
    record = flowjax.simulate(sub, sub.init(swirl), n_steps=2, dt=dt)
    assert int(record.status) == 0
    assert float(record.cfl[1]) > 20  # the step's CFL number, split into substeps below 4


@pytest.mark.slow
def test_nonfinite_state_is_reported():
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.0], (8, 8))

    def blows_up(p, t):
        return jnp.where(t > 0.15, jnp.nan, 0.0) * jnp.ones(3)

    sim = flowjax.Simulation(grid, flowjax.Boundary.closed(2), forces=blows_up)
    with pytest.raises(Exception, match="the velocity became NaN or inf"):
        jax.block_until_ready(flowjax.simulate(sim, sim.init(), n_steps=5, dt=0.1))
    record = flowjax.simulate(sim, sim.init(), n_steps=5, dt=0.1, throw=False)
    assert int(record.status) == flowjax.SimulationStatus.NONFINITE_VELOCITY
    assert np.all(np.isfinite(np.asarray(record.velocity[0][:2])))


def test_values_do_not_retrace():
    # The shared cavity run (compiled once, whichever test runs first), then the same
    # structure with another viscosity, lid speed and time step.
    sim = _lid_simulation(0.01, 1.0)
    flowjax.simulate(sim, sim.init(), n_steps=_LID_STEPS, dt=0.02)
    traced = flowjax._simulate._sim._simulate._cached._cache_size()
    for nu, speed, dt in ((0.02, 0.5, 0.04), (0.005, 2.0, 0.01)):
        sim = _lid_simulation(nu, speed)
        flowjax.simulate(sim, sim.init(), n_steps=_LID_STEPS, dt=dt)
    assert flowjax._simulate._sim._simulate._cached._cache_size() == traced


# -- the lid-driven cavity ---------------------------------------------------------------------

# Ghia, Ghia and Shin (1982), J. Comput. Phys. 48, Table I, Re = 100: u along the vertical
# centreline x = 1/2 of the unit cavity (lid speed 1), typed in from the paper.
GHIA_Y = [1.0, 0.9766, 0.9688, 0.9609, 0.9531, 0.8516, 0.7344, 0.6172, 0.5, 0.4531, 0.2813,
          0.1719, 0.1016, 0.0703, 0.0625, 0.0547, 0.0]  # fmt: skip
GHIA_U = [1.0, 0.84123, 0.78871, 0.73722, 0.68717, 0.23151, 0.00332, -0.13641, -0.20581,
          -0.21090, -0.15662, -0.10150, -0.06434, -0.04775, -0.04192, -0.03717, 0.0]  # fmt: skip


def cavity_centreline_error(n):
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.0], (n, n))
    sim = flowjax.Simulation(
        grid,
        flowjax.Boundary.lid_driven(2, 1.0),
        viscosity=0.01,  # Re = U L / nu = 100
        viscosity_scheme="crank-nicolson",
        time_order=2,
    )
    dt = 0.5 / n
    frames = 20
    steps = int(round(20.0 / dt)) // frames  # to t = 20: steady
    record = flowjax.simulate(
        sim, sim.init(), n_steps=frames, dt=dt, steps_per_frame=steps, checkpoint=False
    )
    u = np.asarray(record.state.velocity[0])
    change = np.max(np.abs(u - np.asarray(record.velocity[0][-2])))
    y = np.concatenate([[0.0], (np.arange(n) + 0.5) / n, [1.0]])
    profile = np.concatenate([[0.0], u[n // 2, :], [1.0]])  # x-faces at x = 1/2
    return float(np.max(np.abs(np.interp(GHIA_Y, y, profile) - GHIA_U))), change


@pytest.mark.slow
def test_lid_driven_cavity_re100():
    errors = {}
    for n in (16, 32, 64):
        errors[n], change = cavity_centreline_error(n)
        assert change < 1e-4  # steady
    print("lid-driven cavity, max |u - Ghia| on the centreline:", errors)
    assert errors[16] > errors[32] > errors[64]
    assert errors[64] < 0.005


@pytest.mark.slow
def test_record_to_simulated_field():
    # The record hands its frames to flowjax.SimulatedField: at a face centre and a frame
    # time the field reads back the stored face value.
    grid = flowjax.MACGrid([0.0, 0.0], [TWO_PI, TWO_PI], (16, 16))
    sim = flowjax.Simulation(grid, flowjax.Boundary.periodic(2), viscosity=NU)
    record = flowjax.simulate(sim, sim.init(TaylorGreen(NU)), n_steps=3, dt=0.1)
    field = record.to_field()
    assert isinstance(field, flowjax.SimulatedField)
    x_face = grid.face_centers(0)[5, 3]
    v = field(jnp.array([x_face[0], x_face[1], 0.0]), record.times[2])
    assert float(v[0]) == pytest.approx(float(record.velocity[0][2, 5, 3]), abs=1e-5)
    assert float(v[2]) == 0.0


# -- hostile values: NaN and inf wall speeds, forces and time steps ----------------------------


def _swirl_then_nan(p, t):
    swirl = jnp.array([jnp.sin(2 * np.pi * p[1]), jnp.sin(2 * np.pi * p[0]), 0.0])
    return jnp.where(t > 0.06, jnp.nan, 1.0) * swirl


def _walled(boundary):
    # No-slip walls with viscosity: the viscosity solve is CG, the pressure DCT.
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.0], (8, 8))
    return flowjax.Simulation(
        grid, boundary, viscosity=0.01, forces=_swirl_then_nan, advection="semi-lagrangian"
    )


# One compiled step for the tests below: the wall velocities are an array leaf of `sim`.
_jit_step = eqx.filter_jit(lambda sim, state, dt: sim.step(state, dt))


def _step(sim, state, dt=0.05):
    return _jit_step(sim, state, jnp.asarray(dt, jnp.float32))


def test_nonfinite_wall_speed_is_refused():
    good = flowjax.Boundary.lid_driven(2, 1.0)
    lid = eqx.filter_jit(lambda s: flowjax.Boundary.lid_driven(2, s).velocity)
    sim = _walled(good)
    state = sim.init()
    new = _step(sim, state)
    assert int(new.status) == 0
    assert _max_abs(sim.divergence(new.velocity)) < 1e-4
    for speed in (np.nan, np.inf):
        with pytest.raises(ValueError, match=r"Boundary.lid_driven: `speed` must be finite"):
            flowjax.Boundary.lid_driven(2, speed)
        velocity = np.zeros((2, 2, 2))
        velocity[1, 1, 0] = speed
        with pytest.raises(ValueError, match=r"Boundary: `velocity` must be finite.*\[1, 1, 0\]"):
            flowjax.Boundary("no-slip", velocity, dim=2)
        # Traced inside jit: a runtime error naming the parameter.
        with pytest.raises(Exception, match=r"`speed` holds NaN or inf"):
            jax.block_until_ready(lid(jnp.asarray(speed)))
        # Values replaced after construction are refused by `Simulation` and `simulate`...
        wall = np.array(good.velocity)
        wall[1, 1, 0] = speed
        bad = eqx.tree_at(lambda b: b.velocity, good, jax.device_put(wall))
        with pytest.raises(ValueError, match=r"Simulation: `boundary.velocity` must be finite"):
            flowjax.Simulation(sim.grid, bad, viscosity=0.01)
        sim_bad = eqx.tree_at(lambda s: s.boundary, sim, bad)
        with pytest.raises(ValueError, match=r"Simulation: `boundary.velocity` must be finite"):
            flowjax.simulate(sim_bad, state, n_steps=1, dt=0.05, throw=False)
        # ...and a step that meets one anyway (the lid reaches the viscosity solve) reports
        # it, where it used to return a fluid at rest with status OK.
        new = _step(sim_bad, state)
        assert int(new.status) == flowjax.SimulationStatus.NONFINITE_VELOCITY


def test_nan_force_with_viscosity_between_walls_is_reported():
    # Viscosity between walls is a CG solve: a NaN force came back as a resting fluid with
    # status OK. It must be reported as the velocity becoming non-finite, as without
    # viscosity, and the steps before it stay finite and divergence-free.
    sim = _walled(flowjax.Boundary.closed(2, "no-slip"))
    assert isinstance(sim.pressure, flowjax.SpectralPressure)  # only viscosity uses CG here
    state = sim.init()
    for _ in range(2):  # t = 0 and 0.05: the force is finite
        state = _step(sim, state)
        assert int(state.status) == 0
        assert all(np.all(np.isfinite(np.asarray(u))) for u in state.velocity)
        assert _max_abs(sim.divergence(state.velocity)) < 1e-4
    assert _max_abs(state.velocity[0]) > 1e-2  # the force moved the fluid
    state = _step(sim, state)  # t = 0.1: a NaN force
    assert int(state.status) == flowjax.SimulationStatus.NONFINITE_VELOCITY
    assert not np.all(np.isfinite(np.asarray(state.velocity[0])))
    state = _step(sim, state)  # the first problem is kept
    assert int(state.status) == flowjax.SimulationStatus.NONFINITE_VELOCITY


def test_cg_reports_a_nonfinite_right_hand_side():
    # A NaN or inf right-hand side made the tolerance NaN: CG stopped at its zero guess and
    # no comparison flagged it. The solve must return NaN (so the step's non-finite check
    # names it) and report failure; a finite one still solves the system.
    n = 6
    lap = 2.0 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1) + np.eye(n)

    def matvec(x):
        return jnp.asarray(lap, x.dtype) @ x

    # Compiled, as in the step that calls it: one program for the three right-hand sides.
    solve = jax.jit(lambda rhs: _cg(matvec, rhs, jnp.full((n,), 3.0), flowjax.CGSettings()))
    rhs = np.linspace(1.0, 2.0, n, dtype=np.float32)
    x, failed = solve(jax.device_put(rhs))
    assert not bool(failed)
    np.testing.assert_allclose(lap @ np.asarray(x), rhs, rtol=1e-4)
    for bad in (np.nan, np.inf):
        x, failed = solve(jax.device_put(np.where(np.arange(n) == 2, bad, rhs).astype(np.float32)))
        assert bool(failed)
        assert np.all(np.isnan(np.asarray(x)))


def test_hostile_simulation_values_are_refused(x64):
    # (The box and lattice of test_projection_divergence's free-slip case, in float64: the
    # projection below is its compiled program.)
    grid = flowjax.MACGrid([0.0, 0.0], [1.0, 1.2], (12, 10))
    with pytest.raises(ValueError, match=r"`viscosity` must be finite and >= 0, got inf"):
        flowjax.Simulation(grid, viscosity=np.inf)
    with pytest.raises(ValueError, match=r"`forces\[0\]` must be finite, got \[nan, 0.0\]"):
        flowjax.Simulation(grid, forces=[np.nan, 0.0])
    with pytest.raises(ValueError, match="CGSettings: `rtol` must be a positive finite"):
        flowjax.CGSettings(rtol=float("nan"))
    with pytest.raises(ValueError, match="CGSettings: `max_steps` must be a positive int"):
        flowjax.CGSettings(max_steps=0)
    # A closed box keeps its volume: walls pushing fluid in on one side only are refused.
    inflow = np.zeros((2, 2, 2))
    inflow[0, 0, 0] = 1.0
    with pytest.raises(ValueError, match=r"net volume of -1.2 per unit time"):
        flowjax.Simulation(grid, flowjax.Boundary("free-slip", inflow, dim=2))
    # Balanced walls (in on the left, out on the right) are a uniform through-flow, which
    # the projection reaches exactly; an open side may take any inflow.
    through = inflow.copy()
    through[0, 1, 0] = 1.0
    sim = flowjax.Simulation(grid, flowjax.Boundary("free-slip", through, dim=2))
    u, v = sim.project(tuple(jax.device_put(np.zeros(grid.face_shape(d))) for d in range(2)))
    np.testing.assert_allclose(u, 1.0, atol=1e-5)
    np.testing.assert_allclose(v, 0.0, atol=1e-5)
    flowjax.Simulation(grid, flowjax.Boundary([("free-slip", "open"), "free-slip"], inflow))


def test_step_refuses_nonpositive_dt():
    # `simulate` and `run` refused `dt <= 0`; `Simulation.step` ran the flow backwards.
    sim = _walled(flowjax.Boundary.closed(2, "no-slip"))
    state = sim.init()
    for dt in (0.0, -0.1, np.nan, np.inf):
        with pytest.raises(ValueError, match=r"Simulation.step: `dt` must be a positive finite"):
            sim.step(state, dt)
        # Traced inside jit: a runtime error.
        with pytest.raises(Exception, match=r"Simulation.step: `dt` must be a positive finite"):
            jax.block_until_ready(_step(sim, state, dt))
    new = _step(sim, state, 0.05)
    assert int(new.status) == 0
    assert float(new.time) == pytest.approx(0.05)
