"""Particles per second of one RK4 step through a baked 128^3 lattice (Gates 1994, section 4.6).

Compares, in the same run and on the same node values:

- `flowjax.bake(..., method="trilinear")` advected with `flowjax._advect.rk4_step` under
  `jax.vmap` + `jit`;
- a straightforward vectorized NumPy trilinear RK4 step over all particles;

and, for context, the analytic mean flow itself and the divergence-free `method="curl"`
lattice (baked at half the resolution to keep the run short).

Run with `python experiments/bench_grid.py` (under 2 minutes on 2 CPU cores).
"""

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import flowjax
from flowjax._advect import rk4_step


def mean_flow() -> flowjax.AbstractField:
    # A designed mean flow in the spirit of Gates (1994), section 4.6: two spline flow
    # primitives (section 4.4.3), a vortex and a uniform drift.
    s = np.linspace(0.0, 1.0, 8)
    curve_a = np.stack([1.6 * s - 0.8, 0.4 * np.sin(3 * s), 0.2 * np.cos(2 * s)], -1)
    curve_b = np.stack([0.3 * np.cos(4 * s), 1.4 * s - 0.7, 0.5 * s - 0.3], -1)
    splines = [
        flowjax.SplineFlow(flowjax.BSpline(jnp.asarray(c, jnp.float32)), strength=1.0, radius=0.3)
        for c in (curve_a, curve_b)
    ]
    vortex = flowjax.LineVortex(
        [0.1, 0.2, -0.1], [0.3, 0.2, 1.0], 0.8, core_radius=0.5, core="lamb-oseen"
    )
    return splines[0] + splines[1] + vortex + flowjax.Uniform([0.1, -0.2, 0.3])


def numpy_trilinear(values, lower, upper, x):
    # What one would write by hand: the cell, the 8 corners by fancy indexing, weights.
    shape = np.asarray(values.shape[:3])
    u = (np.clip(x, lower, upper) - lower) * ((shape - 1) / (upper - lower))
    i = np.clip(np.floor(u), 0, shape - 2).astype(np.int64)
    f = (u - i).astype(values.dtype)
    out = np.zeros_like(x)
    for a in (0, 1):
        wa = f[:, 0] if a else 1 - f[:, 0]
        for b in (0, 1):
            wb = f[:, 1] if b else 1 - f[:, 1]
            for c in (0, 1):
                wc = f[:, 2] if c else 1 - f[:, 2]
                corner = values[i[:, 0] + a, i[:, 1] + b, i[:, 2] + c]
                out += (wa * wb * wc)[:, None] * corner
    return out


def numpy_rk4(values, lower, upper, x, dt):
    k1 = numpy_trilinear(values, lower, upper, x)
    k2 = numpy_trilinear(values, lower, upper, x + 0.5 * dt * k1)
    k3 = numpy_trilinear(values, lower, upper, x + 0.5 * dt * k2)
    k4 = numpy_trilinear(values, lower, upper, x + dt * k3)
    return x + (dt / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


def best_of(fn, repeats: int) -> float:
    fn()  # warm up (and compile)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=128, help="nodes per axis")
    parser.add_argument("--particles", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    dt = np.float32(1 / 30)
    grid = flowjax.Grid([-1.0] * 3, [1.0] * 3, (args.n,) * 3)
    field = mean_flow()
    t0 = time.perf_counter()
    baked = jax.block_until_ready(flowjax.bake(field, grid))
    bake_s = time.perf_counter() - t0
    x = jax.random.uniform(jax.random.key(0), (args.particles, 3), minval=-0.9, maxval=0.9)

    step = eqx.filter_jit(jax.vmap(lambda f, p: rk4_step(f, p, 0.0, dt), in_axes=(None, 0)))
    values = np.asarray(baked.values)
    lower, upper = np.asarray(grid.lower), np.asarray(grid.upper)
    x_np = np.asarray(x)

    jax_s = best_of(lambda: step(baked, x).block_until_ready(), args.repeats)
    np_s = best_of(lambda: numpy_rk4(values, lower, upper, x_np, dt), args.repeats)
    reference = numpy_rk4(values, lower, upper, x_np, dt)
    agree = float(np.max(np.abs(np.asarray(step(baked, x)) - reference)))
    analytic_s = best_of(lambda: step(field, x).block_until_ready(), args.repeats)
    # The curl lattice costs 2 * 4 field evaluations per node to bake; at half the
    # resolution it keeps this script under two minutes, and a step reads the same
    # 4^3 stencil whatever the resolution.
    curl_n = max(args.n // 2, 2)
    curl_grid = flowjax.Grid(grid.lower, grid.upper, (curl_n,) * 3)
    t0 = time.perf_counter()
    curl = jax.block_until_ready(flowjax.bake(field, curl_grid, method="curl"))
    curl_bake_s = time.perf_counter() - t0
    curl_s = best_of(lambda: step(curl, x).block_until_ready(), args.repeats)

    n = args.particles
    print(
        f"lattice {args.n}^3, {n} particles, one RK4 step (4 field evaluations), CPU: "
        f"{jax.devices()[0].device_kind}, {jax.device_count()} device(s)"
    )
    print(f"  bake trilinear            {bake_s:8.2f} s (includes compilation)")
    print(f"  bake curl at {curl_n}^3        {curl_bake_s:8.2f} s (includes compilation)")
    rows = [
        ("flowjax trilinear (jit)", jax_s),
        ("NumPy trilinear", np_s),
        (f"flowjax curl {curl_n}^3 (jit)", curl_s),
        ("analytic mean flow (jit)", analytic_s),
    ]
    for name, s in rows:
        print(f"  {name:26s}{s * 1e3:8.1f} ms  {n / s:12.3e} particles/s")
    print(
        f"  ratio flowjax trilinear / NumPy trilinear: {np_s / jax_s:.1f}x "
        f"(max |difference| {agree:.1e})"
    )


if __name__ == "__main__":
    main()
