"""Spline-field evaluation: 8 spline flows, 24 quadrature nodes each, at 10^6 points.

Three implementations of the same field (Gates 1994, eq. 4.17 after quadrature): flowjax's
batched sum (`flowjax.sample`), a straightforward `jax.vmap` over points of the per-point
sum, and the reference, vectorized NumPy over `(points, nodes, 3)` arrays in chunks of
points. Figures are point-node evaluations per second.
"""

import numpy as np

from ._common import best_time, block, peak_fraction, row

SUITE = "spline"
# FLOPs per point-node pair of the smooth directed-flow term, counting exp as one: the
# offset (3), axial distance (5), squared radius (6), exponent (4), exp (1), weight (1),
# the two coefficients (7) and the two output products and row sum (13).
FLOP_PER_PAIR = 40


def scene(n_splines: int = 8, order: int = 8):
    import jax.numpy as jnp

    import flowjax

    rng = np.random.default_rng(0)
    flows = []
    for i in range(n_splines):
        cp = rng.uniform(-1.0, 1.0, (6, 3)).astype(np.float32)
        flows.append(
            flowjax.SplineFlow(
                flowjax.BSpline(jnp.asarray(cp)), strength=1.0 + 0.1 * i, radius=0.3, order=order
            )
        )
    return flowjax.Superposition(flows)


def numpy_nodes(field):
    """The merged quadrature nodes as float32 NumPy arrays (what both sides sum over)."""
    parts = [f.nodes() for f in field.fields]
    return [np.concatenate([np.asarray(p[i], np.float32) for p in parts]) for i in range(5)]


def numpy_reference(x, nodes, chunk: int = 2048):
    """`sum_q w_q v_dir(x - p_q)` (smooth profile), straightforward vectorized NumPy."""
    p, d, w, a, b = nodes
    out = np.empty_like(x)
    for s in range(0, x.shape[0], chunk):
        r = x[s : s + chunk, None, :] - p  # (n, q, 3)
        z = np.sum(r * d, axis=-1, keepdims=True)
        r_perp = r - z * d
        rho2 = np.sum(r_perp * r_perp, axis=-1, keepdims=True)
        a2, b2 = (a * a)[:, None], (b * b)[:, None]
        e = np.exp(-rho2 / b2 - z * z / a2)
        v = e * ((z / a2) * r_perp + (1.0 - rho2 / b2) * d)
        out[s : s + chunk] = np.einsum("q,nqc->nc", w, v)
    return out


def run(*, quick: bool = False) -> list[dict]:
    import jax
    import jax.numpy as jnp

    import flowjax

    n = 100_000 if quick else 1_000_000
    field = scene()
    nodes = numpy_nodes(field)
    q = nodes[0].shape[0]
    x = np.random.default_rng(1).uniform(-1.2, 1.2, (n, 3)).astype(np.float32)
    xj = jnp.asarray(x)

    block(flowjax.sample(field, xj))
    t_fast = best_time(lambda: block(flowjax.sample(field, xj)), 3)
    rate = n * q / t_fast

    vm = jax.jit(jax.vmap(lambda p: field(p, 0.0)))
    n_vm = min(n, 200_000)
    block(vm(xj[:n_vm]))
    t_vm = best_time(lambda: block(vm(xj[:n_vm])), 2)
    rate_vm = n_vm * q / t_vm

    n_np = min(n, 50_000)
    t_np = best_time(lambda: numpy_reference(x[:n_np], nodes), 2)
    rate_np = n_np * q / t_np

    check = slice(0, 4096)
    ref = numpy_reference(x[check], nodes)
    got = np.asarray(flowjax.sample(field, xj[check]))
    err = float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))
    notes = f"{n} points x {q} nodes; max rel. difference to NumPy {err:.1e}"
    return [
        row(
            SUITE,
            "spline field, flowjax.sample",
            rate,
            "point-node/s",
            baseline="NumPy (vectorized)",
            baseline_value=rate_np,
            ratio=rate / rate_np,
            peak_fraction=peak_fraction(rate * FLOP_PER_PAIR),
            goal=">= 1e9 point-node/s and >= 100x NumPy",
            met=rate >= 1e9 and rate / rate_np >= 100,
            notes=notes,
        ),
        row(
            SUITE,
            "spline field, jax.vmap per point",
            rate_vm,
            "point-node/s",
            baseline="NumPy (vectorized)",
            baseline_value=rate_np,
            ratio=rate_vm / rate_np,
            peak_fraction=peak_fraction(rate_vm * FLOP_PER_PAIR),
            notes=f"the straightforward arrangement, {n_vm} points",
        ),
    ]
