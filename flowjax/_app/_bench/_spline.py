"""Spline-field evaluation: 8 spline flows, 24 quadrature nodes each, at 10^6 points.

The same field (Gates 1994, eq. 4.17 after quadrature) three ways: flowjax's batched sum
(`flowjax.sample`), a straightforward `jax.vmap` over points of the per-point sum, and
the fastest NumPy formulation of the sum we could write, the baseline. Figures are
point-node pairs per second.

**The NumPy formulations** (`FORMULATIONS`), all float32 throughout for float32 input
(the node constants are cast to the points' dtype; no float64 scalar or array enters):

- `(chunk, nodes, 3)`, straightforward: the formula as written, `r = x - p` with the
  components on the minor axis (`numpy_reference`, which the tests also use in float64);
- `(chunk, nodes, 3)`, einsum and products: the same layout, the dot products by
  `np.einsum` and the weighted sums by matrix products;
- per component, `(chunk, nodes)`: one array per component, in place (`out=`), the
  weighted sums as matrix products, as flowjax's kernel arranges them;
- the same on two threads (NumPy releases the GIL in its loops, so two halves of the
  points run on the two cores, as flowjax's do).

Each run measures all of them, interleaved with flowjax in each of its rounds (a
round's figure of each is the fastest of `REPEATS` calls back to back); the
baseline is the one with the highest median rate in that run, and the notes give each
one's rate against it. Chunks of `COMPONENT_CHUNK` points were measured fastest
(128-8192 tried, on a 2-core CPU): the `(chunk, nodes)` temporaries stay in the cache
and each weighted sum is one single-threaded BLAS product.

**FLOPs per point-node pair** (`FLOP_PER_PAIR`), counted from
`flowjax/_kernels/_directed.py` as written, a multiply-add counting 2 as in the peak's
`2 n^3`: the offsets `x - p` (3), `z = r.d` (5), `z^2` (1), `|r|^2` (5), the exponent
`|r|^2 m + z^2 k` (3), `2^arg` (16: clamp 1, round 1, fraction 1, the degree-6
polynomial by Horner 12, the scale 1; its integer bit operations not counted), `c1 = E z
w/a^2` (2), `c2 = E (w + arg w ln 2)` (3), and the weighted sums as products with the
`(4, q)` and `(3, q)` node matrices (14): 52. With the exponential as one operation, 37.
"""

import statistics

import numpy as np

from ..._kernels import _backend
from ._common import (
    REPEATS,
    best_time,
    block,
    interleaved_times,
    on_threads,
    peak_fraction,
    row,
    spread,
)

SUITE = "spline"
FLOP_PER_PAIR = 52
# Points per chunk of the per-component formulations: with 192 nodes, a `(chunk, nodes)`
# array of 196 KB, and the `(chunk, nodes) @ (nodes, 4)` product below the size at which
# OpenBLAS splits a product over its threads (from 768 points: a split product waited
# about 4 ms for the other core, and chunks of 1024 points were 6 times slower on the
# shared 2-core CPU, measured).
COMPONENT_CHUNK = 256
ROUNDS = 5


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
    import equinox as eqx

    # One program for every flow's nodes (eagerly, each operation would compile alone).
    parts = eqx.filter_jit(lambda fs: [f.nodes() for f in fs])(field.fields)
    return [np.concatenate([np.asarray(p[i], np.float32) for p in parts]) for i in range(5)]


def numpy_reference(x, nodes, chunk: int = 2048):
    """`sum_q w_q v_dir(x - p_q)` (smooth profile), straightforward vectorized NumPy on
    `(chunk, nodes, 3)` arrays."""
    p, d, w, a, b = (np.asarray(v, x.dtype) for v in nodes)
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


def _node_constants(nodes, dtype):
    # As flowjax's kernel prepares them (`smooth_node_data`), in natural-log form: with
    # `arg = |r|^2 m + z^2 k = -rho^2 / b^2 - z^2 / a^2` (`m = -1/b^2`, `k = 1/b^2 -
    # 1/a^2`) and `E = e^arg`, the term is `c1 r + c2 d`, `c1 = E z w / a^2`, `c2 = E w (1
    # + arg)`, and `sum_q c1 r = x sum_q c1 - c1 @ P`: one product with `[-P, 1]`.
    p, d, w, a, b = (np.asarray(v, dtype) for v in nodes)
    ia2, ib2 = 1 / (a * a), 1 / (b * b)
    columns = [np.ascontiguousarray(c) for c in (*p.T, *d.T)]
    return dict(
        p=columns[:3],
        d=columns[3:],
        p3=p,
        m=-ib2,
        k=ib2 - ia2,
        w=w,
        wia2=w * ia2,
        p4=np.concatenate([-p, np.ones_like(p[:, :1])], axis=1),
        d3=np.ascontiguousarray(d),
    )


def numpy_einsum(x, nodes, chunk: int = COMPONENT_CHUNK):
    """The sum on `(chunk, nodes, 3)` arrays, `z` and `|r|^2` by `np.einsum` and the
    weighted sums by matrix products."""
    c = _node_constants(nodes, x.dtype)
    p, d = c["p3"], c["d3"]
    out = np.empty_like(x)
    for s in range(0, x.shape[0], chunk):
        xs = x[s : s + chunk]
        r = xs[:, None, :] - p
        z = np.einsum("nqc,qc->nq", r, d)
        arg = np.einsum("nqc,nqc->nq", r, r) * c["m"] + z * z * c["k"]
        e = np.exp(arg)
        o = (e * z * c["wia2"]) @ c["p4"]
        out[s : s + chunk] = o[:, :3] + xs * o[:, 3:] + (e * (arg + 1) * c["w"]) @ c["d3"]
    return out


def numpy_components(x, nodes, chunk: int = COMPONENT_CHUNK, constants=None):
    """The sum on one `(chunk, nodes)` array per component, in place, the weighted sums
    as matrix products (the arrangement of flowjax's kernel)."""
    c = _node_constants(nodes, x.dtype) if constants is None else constants
    q = c["m"].shape[0]
    out = np.empty_like(x)
    ra, rb, rc, tmp = (np.empty((chunk, q), x.dtype) for _ in range(4))
    for s in range(0, x.shape[0], chunk):
        xs = x[s : s + chunk]
        n = xs.shape[0]
        rx, ry, rz, t = ra[:n], rb[:n], rc[:n], tmp[:n]
        np.subtract(xs[:, 0:1], c["p"][0], out=rx)
        np.subtract(xs[:, 1:2], c["p"][1], out=ry)
        np.subtract(xs[:, 2:3], c["p"][2], out=rz)
        z = np.multiply(rx, c["d"][0])
        z += np.multiply(ry, c["d"][1], out=t)
        z += np.multiply(rz, c["d"][2], out=t)
        r2 = np.multiply(rx, rx, out=rx)
        r2 += np.multiply(ry, ry, out=ry)
        r2 += np.multiply(rz, rz, out=rz)
        arg = np.multiply(r2, c["m"], out=r2)
        np.multiply(z, z, out=t)
        t *= c["k"]
        arg += t
        e = np.exp(arg, out=ry)
        c1 = np.multiply(z, c["wia2"], out=z)
        c1 *= e
        c2 = np.add(arg, 1, out=arg)
        c2 *= e
        c2 *= c["w"]
        o = c1 @ c["p4"]
        v = c2 @ c["d3"]
        v += o[:, :3]
        v += xs * o[:, 3:]
        out[s : s + n] = v
    return out


def numpy_components_threaded(x, nodes, threads: int = 2):
    """`numpy_components` on `threads` parts of the points at once."""
    constants = _node_constants(nodes, x.dtype)
    return on_threads(lambda part: numpy_components(part, nodes, constants=constants), x, threads)


# Label -> `fn(points, nodes)`; see the module docstring.
FORMULATIONS = {
    "(chunk, nodes, 3), straightforward": numpy_reference,
    "(chunk, nodes, 3), einsum and products": numpy_einsum,
    "per component (chunk, nodes)": numpy_components,
    "per component (chunk, nodes), 2 threads": numpy_components_threaded,
}


def run(*, quick: bool = False) -> list[dict]:
    import jax
    import jax.numpy as jnp

    import flowjax

    n = 100_000 if quick else 1_000_000
    rounds = 2 if quick else ROUNDS
    n_np = 4_000 if quick else 20_000
    field = scene()
    nodes = numpy_nodes(field)
    q = nodes[0].shape[0]
    x = np.random.default_rng(1).uniform(-1.2, 1.2, (n, 3)).astype(np.float32)
    xj = jnp.asarray(x)

    # Every formulation against flowjax at the first points (the program that is timed).
    check = slice(0, 2048)
    want = np.asarray(flowjax.sample(field, xj))[check]
    err = max(
        float(np.max(np.abs(fn(x[check], nodes) - want)) / np.max(np.abs(want)))
        for fn in FORMULATIONS.values()
    )

    # flowjax and every NumPy formulation once per round, in turn (the straightforward
    # one, ten times slower, on fewer points).
    sizes = {k: n_np // 4 if "straightforward" in k else n_np for k in FORMULATIONS}
    # And `sample` inside a user's own `jit` (as in a notebook's or a fit's program), where
    # the options `sample` compiles with at top level do not apply.
    import equinox as eqx

    inside = eqx.filter_jit(lambda f, p: flowjax.sample(f, p))
    block(inside(field, xj))
    runs = {
        "flowjax": lambda: block(flowjax.sample(field, xj)),
        "inside jit": lambda: block(inside(field, xj)),
    }
    runs |= {k: (lambda fn=fn, m=sizes[k]: fn(x[:m], nodes)) for k, fn in FORMULATIONS.items()}
    times = interleaved_times(runs, rounds, 1 if quick else REPEATS)
    whole = ("flowjax", "inside jit")
    rates = {k: [(n if k in whole else sizes[k]) * q / t for t in v] for k, v in times.items()}
    ours = rates.pop("flowjax")
    in_jit = rates.pop("inside jit")
    in_jit_share = [a / b for a, b in zip(in_jit, ours)]
    median = {k: statistics.median(v) for k, v in rates.items()}
    best = max(median, key=median.__getitem__)
    rate, rate_np = statistics.median(ours), median[best]
    tried = "; ".join(
        f"{k} {median[k]:.3g} "
        + ("(the baseline)" if k == best else f"({median[k] / rate_np:.2f})")
        for k in sorted(median, key=median.__getitem__, reverse=True)
    )

    vm = jax.jit(jax.vmap(lambda p: field(p, 0.0)))
    n_vm = min(n, 200_000)
    block(vm(xj[:n_vm]))
    rate_vm = n_vm * q / best_time(lambda: block(vm(xj[:n_vm])), 2)

    return [
        row(
            SUITE,
            "spline field, flowjax.sample",
            rate,
            "point-node/s",
            baseline=f"NumPy, {best}",
            baseline_value=rate_np,
            ratio=rate / rate_np,
            peak_fraction=peak_fraction(rate * FLOP_PER_PAIR),
            goal=f">= 1e9 point-node/s in the slowest of {ROUNDS} rounds",
            # A quick run's smaller problem and fewer rounds do not measure the goal.
            met=None if quick else min(ours) >= 1e9,
            notes=(
                f"{n} points x {q} nodes, {FLOP_PER_PAIR} FLOP per pair; median of "
                f"{rounds} rounds (each the fastest of {1 if quick else REPEATS} calls), min / "
                f"median / max {spread(ours)} point-node/s; "
                f"x NumPy per round {spread([a / b for a, b in zip(ours, rates[best])])}; "
                f"NumPy formulations, median point-node/s (share of the fastest), each "
                f"on {n_np} points or a quarter: {tried}; NumPy baseline at "
                f"{peak_fraction(rate_np * FLOP_PER_PAIR):.2g} of peak; max rel. "
                f"difference of the NumPy formulations to flowjax {err:.1e}"
            ),
        ),
        row(
            SUITE,
            "spline field, flowjax.sample inside a user's jit",
            statistics.median(in_jit),
            "point-node/s",
            baseline="flowjax.sample at top level",
            baseline_value=rate,
            ratio=statistics.median(in_jit_share),
            peak_fraction=peak_fraction(statistics.median(in_jit) * FLOP_PER_PAIR),
            goal=">= 0.95 of top level in every round",
            met=None if quick else min(in_jit_share) >= 0.95,
            notes=(
                f"`eqx.filter_jit(lambda f, x: flowjax.sample(f, x))`, the same points, in "
                f"the same rounds; share of top level per round {spread(in_jit_share)}; "
                "16-lane CPU vectors "
                + ("process-wide" if _backend._process_wide else "at top level only")
            ),
        ),
        row(
            SUITE,
            "spline field, jax.vmap per point",
            rate_vm,
            "point-node/s",
            baseline=f"NumPy, {best}",
            baseline_value=rate_np,
            ratio=rate_vm / rate_np,
            peak_fraction=peak_fraction(rate_vm * FLOP_PER_PAIR),
            notes=f"the straightforward arrangement, {n_vm} points (best of 2)",
        ),
    ]
