"""Turbulence as stochastic vortices carried by the mean flow (Gates 1994, section 4.5).

References are independent of the code: the vortex blob's velocity and circulation are
computed here from the formula in NumPy; spawn counts are compared with Poisson
statistics, sampled wavenumbers with the analytic CDF of `k^-5/3`, axes with the mean
cosine of the von Mises-Fisher distribution, and advection by a uniform flow with `U t`.

Nearly all of the cost is compiling, so every evaluation goes through a few compiled
programs shared by the tests: `sample` pads its points to a multiple of `PAD` (one program
per field structure and dtype), draws and Jacobians are jitted, and data is made in NumPy.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import flowjax

from .helpers import DIV_RTOL, default_float, product

DT = 0.05
N_STEPS = 40
CAPACITY = 64
U = np.array([0.1, -0.2, 0.5])
R_LOW, R_HIGH, GROWTH = 0.1, 0.3, 1.5
LIFE_LOW, LIFE_HIGH = 0.5, 1.0


def make_source(
    rate=30.0,
    start=0.0,
    stop=math.inf,
    strength=(-4.0, 4.0),
    lifetime=(LIFE_LOW, LIFE_HIGH),
    radius=(R_LOW, R_HIGH),
    axis=None,
    center=(0.0, 0.0, 0.0),
    region_radius=0.3,
):
    # One structure for every test (only values change), so the simulation compiles once.
    return flowjax.TurbulentSource(
        flowjax.Sphere(center=list(center), radius=region_radius),
        rate=rate,
        lifetime=flowjax.UniformRange(*lifetime),
        radius=flowjax.UniformRange(*radius),
        strength=flowjax.UniformRange(*strength),
        axis=flowjax.AxisDistribution() if axis is None else axis,
        growth=GROWTH,
        start=start,
        stop=stop,
    )


def simulate(source=None, key=0, mean=None, n_steps=N_STEPS, capacity=CAPACITY):
    source = make_source() if source is None else source
    mean = flowjax.Uniform(U) if mean is None else mean
    return flowjax.simulate_turbulence(
        source, mean, jr.key(key), 0.0, DT, n_steps, capacity=capacity
    )


@pytest.fixture(scope="module")
def history():
    return simulate()


# Points per compiled `sample` program: every evaluation of one field structure (and
# dtype) pads its points to a multiple of this, so the tests share one program for it.
# (Host data goes to the device by `jax.device_put`: `jnp.asarray` of it compiles a small
# program per shape and dtype.)
PAD = 4096


def sample(field, pts, t=0.0):
    """`flowjax.sample(field, pts, t)` as NumPy (points of the default float dtype),
    through the shared padded program."""
    pts = np.asarray(pts, default_float())
    n = pts.shape[0]
    padded = np.zeros((-(-n // PAD) * PAD, 3), pts.dtype)
    padded[:n] = pts
    return np.asarray(flowjax.sample(field, jax.device_put(padded), t))[:n]


@eqx.filter_jit
def step(turb, state, mean, key):
    """`turb.step` by `DT`, compiled once per population structure (the population is an
    argument, so new rates and ranges share the program)."""
    return turb.step(state, mean, DT, key)


@eqx.filter_jit
def draw(sampler, key, shape):
    return sampler.draw(key, shape)


@eqx.filter_jit
def init(turb):
    """`turb.init(0.0)`, as one compiled program (eagerly, a small program per leaf)."""
    return turb.init(0.0)


@eqx.filter_jit
def wavenumbers(spectrum, key, shape):
    return spectrum.wavenumbers(key, shape)


def frame(states, i):
    # In NumPy: indexing the arrays eagerly compiles a program per leaf.
    return jax.tree.map(lambda a: np.asarray(a)[i], states)


def num_alive(states):
    return np.sum(np.asarray(states.alive), axis=-1)


def blob_reference(x, p, axis, radius, strength):
    """The blob velocity `s (e x r) (1 - |r|^2/R^2)^3` (zero outside), in float64 NumPy."""
    e = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    r = np.asarray(x, np.float64) - np.asarray(p, np.float64)
    q2 = np.sum(r * r, axis=-1) / radius**2
    phi = np.where(q2 < 1.0, (1.0 - np.minimum(q2, 1.0)) ** 3, 0.0)
    return strength * phi[..., None] * np.cross(e, r)


@eqx.filter_jit
def jacobians(field, pts, t=0.0):
    """`J = dv/dx` at each point by forward-mode autodiff, compiled once per structure
    (calling a field op by op outside `jit` is slow for a whole vortex population)."""
    return jax.vmap(lambda x: jax.jacfwd(lambda y: field(y, t))(x))(pts)


@eqx.filter_jit
def evaluate(field, pts, ts):
    """The velocity at each point `pts[i]` and time `ts[i]`."""
    return jax.vmap(field)(pts, ts)


def assert_divergence_free(field, pts, t=0.0):
    """`|tr J| <= rtol |J|_F` at every point, with `rtol` a few ulps of the dtype."""
    assert_traceless(jacobians(field, pts, t), pts.dtype)


def assert_traceless(jac, dtype):
    """`|tr J| <= rtol |J|_F` for each Jacobian `J` of `jac`, with `rtol` a few ulps of
    `dtype`."""
    jac = np.asarray(jac, np.float64)
    div = np.abs(np.trace(jac, axis1=-2, axis2=-1))
    scale = np.linalg.norm(jac, axis=(-2, -1))
    assert np.all(np.isfinite(jac))
    assert np.all(div <= DIV_RTOL[jnp.dtype(dtype)] * scale), (div / (scale + 1e-300)).max()


# ---------------------------------------------------------------------------------------
# The vortex blob.


def test_blob_velocity_matches_formula():
    p, axis, radius, s = np.array([0.3, -0.2, 1.0]), np.array([1.0, 2.0, -0.5]), 0.7, -2.5
    blob = flowjax.VortexBlob(p, axis, radius, s)
    xs = (p + np.random.default_rng(0).uniform(-1.0, 1.0, (64, 3))).astype(np.float32)
    # The blob turns right-handedly about its axis: at p + d (d normal to the axis), the
    # velocity is along axis x d.
    e = axis / np.linalg.norm(axis)
    d = np.cross(e, [0.0, 0.0, 1.0])
    d = 0.2 * d / np.linalg.norm(d)
    got = sample(blob, np.concatenate([xs, (p + d)[None]]))
    want = blob_reference(xs, p, axis, radius, s)
    np.testing.assert_allclose(got[:-1], want, rtol=1e-5, atol=1e-6)
    assert np.dot(got[-1], np.cross(e, d)) * s > 0


def test_blob_circulation_and_vorticity(x64):
    p, axis, radius, s = np.array([0.1, 0.2, -0.3]), np.array([0.3, -1.0, 0.6]), 1.2, 1.7
    blob = flowjax.VortexBlob(p, axis, radius, s)
    e = axis / np.linalg.norm(axis)
    e1 = np.cross(e, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(e, e1)
    theta = np.linspace(0.0, 2 * np.pi, 400, endpoint=False)
    circles = [(0.3, 0.0), (0.5, 0.4), (0.9, -0.6), (1.1, 0.7)]
    # Every circle in one evaluation.
    pts = [
        p + h * e + rho * (np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2)
        for rho, h in circles
    ]
    vs = sample(blob, np.concatenate(pts)).reshape(len(circles), theta.size, 3)
    for (rho, h), v in zip(circles, vs):
        tangent = rho * (-np.sin(theta)[:, None] * e1 + np.cos(theta)[:, None] * e2)
        # The trapezoid rule is spectrally accurate for a smooth periodic integrand.
        circulation = np.sum(v * tangent) * (2 * np.pi / theta.size)
        q2 = (rho**2 + h**2) / radius**2
        want = 2 * np.pi * s * rho**2 * max(1.0 - q2, 0.0) ** 3
        np.testing.assert_allclose(circulation, want, rtol=1e-10, atol=1e-12)
    # Solid-body rotation at the centre: vorticity 2 s e (`flowjax.curl`, compiled).
    curl = eqx.filter_jit(flowjax.curl)(blob, jnp.asarray(p))
    np.testing.assert_allclose(curl, 2 * s * e, rtol=1e-12)


def test_blob_peak_speed():
    radius, s = 0.8, 3.0
    blob = flowjax.VortexBlob([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], radius, s)
    rho = np.linspace(0.0, radius, 4001)
    pts = np.stack([rho, np.zeros_like(rho), np.zeros_like(rho)], -1)
    speed = np.linalg.norm(sample(blob, pts), axis=-1)
    # max_q q (1 - q^2)^3 at q = 1/sqrt(7), from d/dq = (1 - q^2)^2 (1 - 7 q^2) = 0.
    q = 1 / np.sqrt(7)
    np.testing.assert_allclose(speed.max(), s * radius * q * (1 - q * q) ** 3, rtol=1e-5)
    np.testing.assert_allclose(rho[np.argmax(speed)], radius * q, atol=2 * radius / 4000)


# Divergence-free to round-off: one blob and a whole population, in both precisions (a
# blob in float64 and the population in float32 by default, the others in the slow suite).
@product(field=["blob", "population"], precision=["float64", "float32"])
def test_divergence_free(request, field, precision):
    if precision == "float64":
        request.getfixturevalue("x64")
    precision = jnp.dtype(precision)
    assert default_float() == precision
    if field == "blob":
        _check_blob_divergence(precision)
    else:
        _check_population_divergence(precision)


def _check_blob_divergence(precision):
    blob = flowjax.VortexBlob([0.2, 0.1, -0.4], [1.0, 1.0, 0.3], 0.6, 5.0)
    # Points inside the ball, at the centre and just inside the edge.
    d = np.random.default_rng(1).normal(size=(32, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    scale = np.concatenate([np.linspace(0.0, 0.999, 30), [1e-6, 0.9999]])[:, None]
    pts = jax.device_put(np.asarray(np.array([0.2, 0.1, -0.4]) + 0.6 * scale * d, precision))
    assert sample(blob, pts).dtype == precision
    assert_divergence_free(blob, pts)


def test_blob_compact_support():
    p, radius = np.array([1.0, -1.0, 0.5]), 0.4
    blob = flowjax.VortexBlob(p, [0.0, 1.0, 1.0], radius, 10.0)
    rng = np.random.default_rng(2)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    dist = radius * rng.uniform(1.0, 3.0, (200, 1))
    pts = np.asarray(p + dist * d * (1 + 1e-6), jnp.float32)
    assert np.all(sample(blob, pts) == 0.0)
    # (Sliced in NumPy: slicing a device array eagerly compiles a program.)
    assert np.all(np.asarray(jacobians(blob, jax.device_put(pts[:32]))) == 0.0)


def test_blob_bad_input():
    with pytest.raises(ValueError, match="radius"):
        flowjax.VortexBlob([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 2.0], 1.0)
    with pytest.raises(ValueError, match="axis"):
        flowjax.VortexBlob([0.0, 0.0, 0.0], [0.0, 1.0], 1.0, 1.0)
    # The value checks, compiled (one program for both blobs).
    call = eqx.filter_jit(lambda blob, x: blob(x))
    x0, x1 = np.zeros(3, np.float32), np.ones(3, np.float32)  # (not eager `jnp.zeros`)
    with pytest.raises(Exception, match="radius"):
        call(flowjax.VortexBlob([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.0, 1.0), jax.device_put(x0))
    with pytest.raises(Exception, match="axis"):
        call(flowjax.VortexBlob([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 1.0, 1.0), jax.device_put(x1))


# ---------------------------------------------------------------------------------------
# Samplers.


def test_kolmogorov_wavenumbers_match_cdf():
    import scipy.stats

    k_min, k_max, n = 2.0, 50.0, 20000
    spectrum = flowjax.KolmogorovSpectrum(k_min, k_max, velocity=0.7)
    k = np.asarray(wavenumbers(spectrum, jr.key(0), (n,)), np.float64)
    assert k.min() >= k_min * (1 - 1e-6) and k.max() <= k_max * (1 + 1e-6)

    # The density is proportional to k^(-5/3), so the CDF is
    # (k^(-2/3) - k_min^(-2/3)) / (k_max^(-2/3) - k_min^(-2/3)).
    def cdf(x):
        x = np.clip(x, k_min, k_max)
        return (x ** (-2 / 3) - k_min ** (-2 / 3)) / (k_max ** (-2 / 3) - k_min ** (-2 / 3))

    result = scipy.stats.kstest(k, cdf)
    # The 1% critical value of the KS statistic is 1.63 / sqrt(n).
    assert result.statistic < 1.63 / np.sqrt(n), result
    # The inverted CDF is not the wrong power law: k^-1 and k^-2 are rejected.
    for p in (-1.0, -2.0):
        wrong = scipy.stats.kstest(k, lambda x: _power_cdf(x, p, k_min, k_max))
        assert wrong.statistic > 5 / np.sqrt(n)


def _power_cdf(x, p, k_min, k_max):
    x = np.clip(x, k_min, k_max)
    if p == -1.0:
        return np.log(x / k_min) / np.log(k_max / k_min)
    q = p + 1
    return (x**q - k_min**q) / (k_max**q - k_min**q)


def test_log_uniform_spectrum_limit():
    import scipy.stats

    # As many draws as above: the same compiled program (the exponent is a value).
    spectrum = flowjax.KolmogorovSpectrum(1.0, 100.0, exponent=-1.0)
    k = np.asarray(wavenumbers(spectrum, jr.key(1), (20000,)), np.float64)
    result = scipy.stats.kstest(k, lambda x: _power_cdf(x, -1.0, 1.0, 100.0))
    assert result.statistic < 1.63 / np.sqrt(k.size)


def test_kolmogorov_radius_and_peak_speed():
    k_min, u0 = 2.0, 0.7
    spectrum = flowjax.KolmogorovSpectrum(k_min, 50.0, velocity=u0)
    radius, strength = (np.asarray(a) for a in draw(spectrum, jr.key(2), (6,)))
    for r, s in zip(radius, strength):
        blob = flowjax.VortexBlob([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], r, s)
        rho = np.linspace(0.0, r, 2001)
        pts = np.stack([rho, np.zeros_like(rho), np.zeros_like(rho)], -1)
        v = sample(blob, pts)
        speed = np.linalg.norm(v, axis=-1)
        # u(k) ~ (k E(k))^(1/2) = k^(-1/3), with u(k_min) = velocity and k = 1 / radius.
        np.testing.assert_allclose(speed.max(), u0 * (1 / r / k_min) ** (-1 / 3), rtol=1e-4)


def test_axis_distribution():
    n = 20000
    iso = np.asarray(draw(flowjax.AxisDistribution(), jr.key(3), n), np.float64)
    np.testing.assert_allclose(np.linalg.norm(iso, axis=-1), 1.0, atol=1e-6)
    # Uniform on the sphere: zero mean, second moments I / 3 (standard error ~ 0.3/sqrt(n)).
    np.testing.assert_allclose(iso.mean(0), 0.0, atol=5 / np.sqrt(3 * n))
    np.testing.assert_allclose(iso.T @ iso / n, np.eye(3) / 3, atol=5 * 0.3 / np.sqrt(n))
    mean = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    for kappa in (0.5, 4.0, 50.0):
        axes = draw(flowjax.AxisDistribution(2 * mean, kappa), jr.key(4), n)
        cos = np.asarray(axes, np.float64) @ mean
        # von Mises-Fisher in 3D: E[cos] = coth(kappa) - 1/kappa.
        want = 1 / np.tanh(kappa) - 1 / kappa
        assert abs(cos.mean() - want) < 5 * cos.std() / np.sqrt(n)
    sym = np.asarray(draw(flowjax.AxisDistribution(mean, 50.0, symmetric=True), jr.key(5), n))
    frac = np.mean(sym @ mean > 0)
    assert abs(frac - 0.5) < 5 * 0.5 / np.sqrt(n)


# Slow: deprecated names; the samplers' distributions are checked by default.
@pytest.mark.slow
def test_sample_is_the_deprecated_name_of_draw():
    # `.sample` was a random draw while `flowjax.sample` evaluates a field.
    # Both names of every sampler in one compiled program, traced afresh here (so each
    # warning is raised).
    samplers = [
        (flowjax.UniformRange(-1.0, 3.0), (5,)),
        (flowjax.LogNormal(0.3, 0.5), (5,)),
        (flowjax.AxisDistribution(), 5),
        (flowjax.KolmogorovSpectrum(4.0, 16.0), (5,)),
    ]

    @eqx.filter_jit
    def both(samplers, key):
        return [(s.sample(key, arg), s.draw(key, arg)) for s, arg in samplers]

    with pytest.warns(DeprecationWarning) as warned:
        draws = both(samplers, jr.key(8))
    messages = [str(w.message) for w in warned]
    for sampler, _ in samplers:
        name = type(sampler).__name__
        assert any(f"{name}.sample is now {name}.draw" in m for m in messages), messages
    for old, new in draws:
        for a, b in zip(jax.tree.leaves(old), jax.tree.leaves(new), strict=True):
            np.testing.assert_array_equal(a, b)


def test_scalar_distributions():
    import scipy.stats

    u = np.asarray(draw(flowjax.UniformRange(-1.0, 3.0), jr.key(6), (20000,)), np.float64)
    assert scipy.stats.kstest(u, scipy.stats.uniform(-1.0, 4.0).cdf).statistic < 0.0115
    ln = np.asarray(draw(flowjax.LogNormal(0.3, 0.5), jr.key(7), (20000,)), np.float64)
    ref = scipy.stats.lognorm(s=0.5, scale=0.3)
    assert scipy.stats.kstest(ln, ref.cdf).statistic < 0.0115
    with pytest.raises(ValueError, match="low <= high"):
        flowjax.UniformRange(2.0, 1.0)
    with pytest.raises(ValueError, match="median"):
        flowjax.LogNormal(-1.0, 0.5)


# ---------------------------------------------------------------------------------------
# The population.


@eqx.filter_jit
def _population_checks(flow, frozen, pts, t):
    # The velocities and the Jacobians of the three fields, as one compiled program.
    return (
        flowjax.sample(flow, pts, t),
        jacobians(flow, pts, t),
        jacobians(frozen, pts),
        jacobians(flowjax.Uniform(U) + 0.5 * flow, pts, t),
    )


def _check_population_divergence(precision):
    states = simulate()
    assert states.position.dtype == precision
    i = int(np.argmax(num_alive(states)))
    f = frame(states, i)
    centres = f.position[f.alive]
    assert centres.shape[0] >= 5
    rng = np.random.default_rng(0)
    pts = centres[:8, None, :] + rng.uniform(-0.2, 0.2, (min(8, centres.shape[0]), 4, 3))
    pts = jax.device_put(np.asarray(pts.reshape(-1, 3), precision))
    # Between frames (interpolated), frozen at one frame, and superposed with the mean.
    flow = flowjax.TurbulentFlow(states)
    frozen = flowjax.TurbulentField(jax.tree.map(jax.device_put, f))
    t = jax.device_put(np.asarray(float(f.time) - 0.4 * DT, precision))
    v, j_flow, j_frozen, j_sum = _population_checks(flow, frozen, pts, t)
    assert v.dtype == precision and np.any(np.asarray(v) != 0.0)
    for jac in (j_flow, j_frozen, j_sum):
        assert_traceless(jac, precision)


def test_localized_in_space(history):
    flow = flowjax.TurbulentFlow(history)
    reach = R_HIGH * GROWTH  # the largest support radius any vortex can have
    rng = np.random.default_rng(1)
    bounds = np.asarray(eqx.filter_jit(lambda s: s.current_radius())(history))
    checked = 0
    for i in (10, 25, 40):
        f = frame(history, i)
        centres = f.position[f.alive]
        pts = rng.uniform(-1.5, 1.5, (4000, 3)) + np.array([0.0, 0.0, 0.8])
        dist = np.linalg.norm(pts[:, None, :] - centres[None], axis=-1).min(axis=1)
        v = sample(flow, pts, float(f.time))
        far = dist > reach * (1 + 1e-5)
        assert np.all(v[far] == 0.0)
        assert np.any(v[~far] != 0.0)
        # The state's own bound agrees with (and is no looser than) the source's.
        assert np.all(bounds[i] <= reach * (1 + 1e-6))
        checked += int(far.sum())
    assert checked > 1000


def test_localized_in_time():
    start, stop = 0.5, 1.0
    states = simulate(make_source(rate=60.0, start=start, stop=stop))
    flow = flowjax.TurbulentFlow(states)
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.6, 0.6, (600, 3)) + np.array([0.0, 0.0, 0.5])
    for t in np.arange(0.0, start + 1e-6, DT / 3):
        assert np.all(sample(flow, pts, float(t)) == 0.0), t
    # After the last birth (at most at `stop`, rounded up to a step) plus the lifetime.
    last = stop + DT + LIFE_HIGH
    for t in np.arange(last, 2.0, DT / 3):
        assert np.all(sample(flow, pts, float(t)) == 0.0), t
    alive = num_alive(states)
    times = np.asarray(states.time)
    assert np.all(alive[times <= start + 1e-6] == 0)
    assert np.all(alive[times > last] == 0)
    assert sample(flow, pts, 1.0).any()


def test_deterministic_for_a_key(history):
    again = simulate(key=0)
    other = simulate(key=1)
    for a, b in zip(jax.tree.leaves(history), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(history.position), np.asarray(other.position))
    pts = np.random.default_rng(4).uniform(-0.5, 0.5, (64, 3)) + [0, 0, 0.5]
    assert not np.array_equal(
        sample(flowjax.TurbulentFlow(history), pts, 1.0),
        sample(flowjax.TurbulentFlow(other), pts, 1.0),
    )


def test_poisson_counts():
    import scipy.stats

    rate, runs = 40.0, 10
    source = make_source(rate=rate, lifetime=(0.1, 0.1))
    births = []
    for key in range(runs):
        states = simulate(source, key=100 + key)
        assert int(states.overflow[-1]) == 0
        # Births are the slots alive with age 0, counted frame by frame.
        born = np.sum(np.asarray(states.alive) & (np.asarray(states.age) == 0.0), axis=1)[1:]
        assert born.sum() == int(states.spawned[-1])
        births.append(born)
    births = np.concatenate(births)
    n_steps = births.size
    lam = rate * DT
    total_mean = lam * n_steps
    assert abs(births.sum() - total_mean) < 4 * np.sqrt(total_mean)
    # The counts per step follow Poisson(rate dt): a chi-square test over 0..5+.
    edges = np.arange(7)
    observed = np.array([np.sum(births == k) for k in edges[:-1]] + [np.sum(births >= 6)])
    pmf = scipy.stats.poisson(lam).pmf(edges[:-1])
    expected = n_steps * np.append(pmf, 1 - pmf.sum())
    assert scipy.stats.chisquare(observed, expected).pvalue > 1e-3


def test_carried_by_uniform_flow_exactly(history):
    pos = np.asarray(history.position, np.float64)
    age = np.asarray(history.age, np.float64)
    alive = np.asarray(history.alive)
    times = np.asarray(history.time, np.float64)
    tracked = 0
    for i, j in [(5, 13), (15, 23), (25, 33), (30, 38)]:
        # The same vortex: alive from frame i to j, ageing by the elapsed time.
        same = np.all(alive[i : j + 1], axis=0) & np.isclose(
            age[j] - age[i], times[j] - times[i], atol=1e-5
        )
        np.testing.assert_allclose(
            pos[j, same] - pos[i, same],
            np.outer(np.ones(same.sum()), U) * (times[j] - times[i]),
            atol=2e-6,
        )
        tracked += int(same.sum())
    assert tracked >= 10


def test_envelope_and_growth_of_one_vortex():
    # Births in the first step only, all identical: at one point (a tiny ball), with one
    # axis, radius, strength and lifetime. Their sum is `spawned` times one vortex.
    p0, lifetime, radius, strength = np.array([0.2, 0.0, -0.1]), 0.5, 0.3, 3.0
    source = make_source(
        rate=40.0,
        stop=DT,
        strength=(strength, strength),
        lifetime=(lifetime, lifetime),
        radius=(radius, radius),
        axis=[0.0, 0.0, 1.0],
        center=p0,
        region_radius=1e-9,
    )
    states = simulate(source, key=5)
    count = int(states.spawned[-1])
    assert count >= 1 and num_alive(states)[1] == count
    flow = flowjax.TurbulentFlow(states)
    born = DT  # the vortex appears, with age 0, at the end of the first step
    offset = np.array([0.1, 0.05, 0.02])
    age = np.linspace(0.0, lifetime, 23)
    centre = p0 + U * age[:, None]
    env = np.sin(np.pi * age / lifetime) ** 2
    r_now = radius * (1 + (GROWTH - 1) * age / lifetime)
    want = np.stack(
        [
            count * e * blob_reference(c + offset, c, [0, 0, 1], r, strength)
            for e, c, r in zip(env, centre, r_now)
        ]
    )
    pts = jax.device_put(np.asarray(centre + offset, jnp.float32))
    got = np.asarray(evaluate(flow, pts, jax.device_put(np.asarray(born + age, jnp.float32))))
    np.testing.assert_allclose(got, want, atol=2e-5 * count)
    assert np.abs(want).max() > 0.1
    # Exactly zero at the end of life and after.
    t = born + np.linspace(lifetime, 2 * lifetime, 23)
    pts = jax.device_put(np.asarray(p0 + U * (t - born)[:, None] + offset, jnp.float32))
    assert np.all(
        np.asarray(evaluate(flow, pts, jax.device_put(np.asarray(t, jnp.float32)))) == 0.0
    )


def test_overflow_is_counted():
    rate = 2000.0
    with pytest.warns(UserWarning, match="dropped"):
        states = simulate(make_source(rate=rate))
    assert np.all(num_alive(states) <= CAPACITY)
    assert num_alive(states).max() == CAPACITY
    assert int(states.overflow[-1]) > 0
    # Births plus drops: about rate * T, since all are Poisson draws.
    total = int(states.spawned[-1]) + int(states.overflow[-1])
    expected = rate * N_STEPS * DT
    assert abs(total - expected) < 4 * np.sqrt(expected)


def test_a_rate_far_beyond_the_capacity_fills_it_and_counts_the_rest():
    # Expected births per step far past what is counted exactly (2 capacity + 16): every
    # term of the Poisson CDF underflows unless scaled, which once gave no births at all.
    turb = flowjax.Turbulence(make_source(rate=5000.0 * CAPACITY / DT), capacity=CAPACITY)
    # A fluid at rest (the structure of test_step_api_matches_simulation: one compiled
    # step for both).
    state = step(turb, init(turb), flowjax.Uniform([0.0, 0.0, 0.0]), jr.key(0))
    assert int(np.sum(np.asarray(state.alive))) == CAPACITY
    assert int(state.spawned) == CAPACITY
    assert int(state.overflow) > CAPACITY


def test_step_api_matches_simulation(history):
    turb = flowjax.Turbulence(make_source(), capacity=CAPACITY)
    state = init(turb)
    # One compiled program for every step (the population is an argument of `step`).
    for k in jr.split(jr.key(0), N_STEPS)[:5]:
        state = step(turb, state, flowjax.Uniform(U), k)
    # The same draws; positions to round-off (the scan may fuse arithmetic differently).
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(frame(history, 5))):
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-6, atol=1e-6)
    pts = frame(history, 5).position[frame(history, 5).alive] + 0.05
    np.testing.assert_allclose(
        sample(turb.field(state), pts),
        sample(flowjax.TurbulentFlow(history), pts, 5 * DT),
        rtol=1e-5,
        atol=1e-6,
    )


def _traces(fn, name):
    """`fn()`, and how many times JAX traced a jitted function called `name` meanwhile."""
    names = []

    def listen(event, duration, **kwargs):
        if event.endswith("jaxpr_trace_duration"):
            names.append(kwargs.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        out = fn()
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return out, names.count(name)


def test_no_retrace_on_new_values():
    # New rates, strengths (integers too), mean flows, keys, start times and steps, with
    # the structure of the other tests (whose compiled program this shares): the
    # simulation is not traced again.
    def run(i, rate, strength, u):
        source = make_source(rate=rate, strength=(-strength, strength))
        mean = flowjax.Uniform([0.0, 0.0, u])
        args = (jr.key(i), 0.1 * i, DT * (1 + i), N_STEPS)
        return flowjax.simulate_turbulence(source, mean, *args, capacity=CAPACITY)

    def probe(x):
        return x + 1

    # The count sees a trace when there is one.
    assert _traces(lambda: jax.jit(probe)(1.0), "probe")[1] == 1
    cases = [(10.0, 1.0, 0.5), (20.0, 2.0, -0.3), (5, 3, 1)]
    run(0, *cases[0])
    for i, case in enumerate(cases[1:], 1):
        states, traced = _traces(lambda: run(i, *case), "_simulate")
        assert traced == 0
        assert states.position.shape == (N_STEPS + 1, CAPACITY, 3)


def test_bad_input():
    sphere = flowjax.Sphere([0.0, 0.0, 0.0], 0.5)
    with pytest.raises(ValueError, match="spectrum"):
        flowjax.TurbulentSource(sphere, rate=1.0, radius=0.2)
    with pytest.raises(ValueError, match="not both"):
        flowjax.TurbulentSource(
            sphere,
            rate=1.0,
            radius=0.2,
            strength=1.0,
            spectrum=flowjax.KolmogorovSpectrum(1.0, 2.0),
        )
    with pytest.raises(ValueError, match="rate"):
        flowjax.TurbulentSource(sphere, rate=-1.0, radius=0.2, strength=1.0)
    with pytest.raises(ValueError, match="fade_in"):
        flowjax.TurbulentSource(sphere, 1.0, radius=0.2, strength=1.0, fade_in=0.8, fade_out=0.5)
    with pytest.raises(ValueError, match="radius"):
        flowjax.TurbulentSource(sphere, 1.0, radius=0.0, strength=1.0)
    with pytest.raises(ValueError, match="lifetime"):
        flowjax.TurbulentSource(sphere, 1.0, lifetime=-1.0, radius=0.1, strength=1.0)
    with pytest.raises(ValueError, match="region"):
        flowjax.TurbulentSource([0.0, 1.0], 1.0, radius=0.1, strength=1.0)
    with pytest.raises(ValueError, match="k_min"):
        flowjax.KolmogorovSpectrum(3.0, 2.0)
    with pytest.raises(ValueError, match="capacity"):
        flowjax.Turbulence(make_source(), capacity=0)
    with pytest.raises(ValueError, match="n_steps"):
        flowjax.simulate_turbulence(make_source(), None, jr.key(0), 0.0, DT, 0)
    with pytest.raises(ValueError, match="dt"):
        flowjax.simulate_turbulence(make_source(), None, jr.key(0), 0.0, -DT, 3)
    turb = flowjax.Turbulence(make_source(), capacity=8)
    state = eqx.filter_jit(turb.init)()
    with pytest.raises(ValueError, match="stacked"):
        flowjax.TurbulentFlow(state)
    with pytest.raises(ValueError, match="shape"):
        turb.field(state)(np.zeros(2, np.float32))
