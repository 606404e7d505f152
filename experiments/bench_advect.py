"""Benchmark: RK4 particle advection through an analytic scene, flowjax against plain NumPy.

The scene is 8 point primitives (a uniform stream, two cored sources, a sink, a dipole,
a Rankine and a Lamb-Oseen line vortex, a directed flow) plus 2 spline flows. Both
implementations take the same fixed RK4 steps through the same field, in float32; the
NumPy one is the straightforward vectorized code (one array operation per primitive over
all particles), and the spline flows use the same quadrature nodes. The script checks
that they agree, then prints particle-steps per second for each and their ratio.

Run: `python experiments/bench_advect.py [--particles 100000] [--steps 10] [--repeats 3]`.
Not a test; takes well under two minutes on a laptop CPU.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import flowjax


def build_scene():
    point = [
        flowjax.Uniform([0.2, 0.0, 0.1]),
        flowjax.Source([1.0, 0.5, 0.0], 0.05, core_radius=0.2),
        flowjax.Source([-1.0, -0.5, 0.3], 0.03, core_radius=0.15),
        # A sink, as a source of negative strength (the same field as flowjax.Sink).
        flowjax.Source([0.0, 1.5, -0.2], -0.04, core_radius=0.2),
        flowjax.Dipole([0.5, -1.0, 0.5], [0.0, 0.02, 0.01]),
        flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.5, 0.3, core="rankine"),
        flowjax.LineVortex([1.0, 1.0, 0.0], [1.0, 0.0, 0.2], 0.3, 0.25, core="lamb-oseen"),
        flowjax.DirectedFlow([-0.5, 0.5, 0.0], [0.0, 1.0, 1.0], a=0.5, b=0.4, c=0.8),
    ]
    s1 = flowjax.BSpline(
        jnp.array([[-2, -1, 0], [-1, 0, 0.5], [0, 0.5, 0], [1, 0, -0.5], [2, 1, 0.0]])
    )
    s2 = flowjax.BSpline(
        jnp.array([[0, -2, -1], [0.5, -1, 0], [0, 0, 1], [-0.5, 1, 0], [0, 2, -1.0]])
    )
    splines = [
        flowjax.SplineFlow(s1, strength=1.0, radius=0.4),
        flowjax.SplineFlow(s2, strength=0.7, radius=0.5),
    ]
    return point, splines


# -- the same field in NumPy -----------------------------------------------------------------


def _dot(a, b):
    return np.sum(a * b, axis=-1, keepdims=True)


def np_uniform(f, x):
    return np.broadcast_to(np.asarray(f.velocity, np.float32), x.shape)


def np_source(f, x):
    r = x - np.asarray(f.position, np.float32)
    m, a = np.float32(f.strength), np.float32(f.core_radius)
    r2 = _dot(r, r)
    outside = r2 > a * a
    inv = np.where(outside, 1.0 / np.maximum(r2, 1e-30) ** 1.5, 1.0 / a**3)
    return (m * r * inv).astype(np.float32)


def np_dipole(f, x):
    r = x - np.asarray(f.position, np.float32)
    m = np.asarray(f.moment, np.float32)
    r2 = np.maximum(_dot(r, r), 1e-30)
    return -m / r2**1.5 + 3.0 * _dot(m, r) * r / r2**2.5


def np_line_vortex(f, x):
    axis = np.asarray(f.axis, np.float32)
    e = axis / np.linalg.norm(axis)
    r = x - np.asarray(f.position, np.float32)
    r_perp = r - _dot(r, e) * e
    swirl = np.cross(e, r_perp)
    rho2 = np.maximum(_dot(r_perp, r_perp), 1e-30)
    a2 = np.float32(f.core_radius) ** 2
    if f.core == "rankine":
        factor = np.where(rho2 < a2, 1.0 / a2, 1.0 / rho2)
    else:
        factor = -np.expm1(-rho2 / a2) / rho2
    return np.float32(f.strength) * swirl * factor


def np_directed(r, d, a, b, c):
    z = _dot(r, d)
    r_perp = r - z * d
    rho2 = _dot(r_perp, r_perp)
    e = np.exp(-rho2 / (b * b) - z * z / (a * a))
    return c * e * ((z / (a * a)) * r_perp + (1.0 - rho2 / (b * b)) * d)


def np_directed_flow(f, x):
    d = np.asarray(f.direction, np.float32)
    d = d / np.linalg.norm(d)
    r = x - np.asarray(f.position, np.float32)
    return np_directed(r, d, np.float32(f.a), np.float32(f.b), np.float32(f.c))


def np_spline_flow(nodes, x):
    out = np.zeros_like(x)
    for p, d, w, a, b in zip(*nodes):
        out += w * np_directed(x - p, d, a, b, np.float32(1.0))
    return out


NUMPY = {
    flowjax.Uniform: np_uniform,
    flowjax.Source: np_source,
    flowjax.Dipole: np_dipole,
    flowjax.LineVortex: np_line_vortex,
    flowjax.DirectedFlow: np_directed_flow,
}


def make_numpy_field(point, splines):
    nodes = [tuple(np.asarray(a, np.float32) for a in s.nodes()) for s in splines]

    def field(x):
        v = np.zeros_like(x)
        for f in point:
            v += NUMPY[type(f)](f, x)
        for n in nodes:
            v += np_spline_flow(n, x)
        return v

    return field


def numpy_advect(field, x, dt, n_steps):
    # The field is steady, so the stage times do not matter.
    for _ in range(n_steps):
        k1 = field(x)
        k2 = field(x + 0.5 * dt * k1)
        k3 = field(x + 0.5 * dt * k2)
        k4 = field(x + dt * k3)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def best_of(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=100_000)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    n, steps, dt = args.particles, args.steps, np.float32(1 / 30)

    point, splines = build_scene()
    field = flowjax.Superposition(point + splines)
    x0 = np.random.default_rng(0).uniform(-2, 2, (n, 3)).astype(np.float32)
    print(
        f"{jax.devices()[0].platform} ({jax.devices()[0].device_kind}), {n} particles, "
        f"{steps} RK4 steps, {sum(s.nodes()[0].shape[0] for s in splines)} spline nodes"
    )

    t = time.perf_counter()
    jax_out = flowjax.advect(field, x0, 0.0, dt, steps)[-1].block_until_ready()
    print(f"flowjax first call (compile + run): {time.perf_counter() - t:.2f} s")

    def run_jax():
        flowjax.advect(field, x0, 0.0, dt, steps)[-1].block_until_ready()

    t_jax = best_of(run_jax, args.repeats)
    np_field = make_numpy_field(point, splines)
    np_out = numpy_advect(np_field, x0, dt, steps)
    t_np = best_of(lambda: numpy_advect(np_field, x0, dt, steps), max(1, args.repeats - 1))

    # One field evaluation agrees to float32 round-off; the trajectories to a little more.
    v_jax = np.asarray(flowjax.sample(field, x0[:1000]))
    v_np = np_field(x0[:1000])
    scale = np.max(np.abs(v_np))
    print(f"max |v_jax - v_numpy| / max |v| = {np.max(np.abs(v_jax - v_np)) / scale:.2e}")
    # A few particles pass close to the dipole's singular point and are flung away,
    # amplifying round-off; the bulk agrees to float32 precision.
    err = np.max(np.abs(np.asarray(jax_out) - np_out), axis=-1)
    p50, p999, worst = np.percentile(err, [50, 99.9, 100])
    print(
        f"|x_jax - x_numpy| after {steps} steps: median {p50:.1e}, 99.9% {p999:.1e}, "
        f"max {worst:.1e}"
    )

    rate_jax = n * steps / t_jax
    rate_np = n * steps / t_np
    print(f"flowjax: {t_jax:.3f} s  -> {rate_jax:,.0f} particle-steps/s")
    print(f"NumPy:   {t_np:.3f} s  -> {rate_np:,.0f} particle-steps/s")
    print(f"speed-up (flowjax / NumPy): {rate_jax / rate_np:.1f}x")


if __name__ == "__main__":
    main()
