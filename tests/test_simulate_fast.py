"""The grid solver's fast paths against independent references: multilinear interpolation
against SciPy's `map_coordinates`, the real-FFT/DCT pressure and viscosity solves against
a dense NumPy solve of the same operator, and the struct-of-arrays grid points against
the grid's own `face_centers` / `cell_centers`.

The solver runs these inside its compiled step, so they are checked jitted too: one
program per array shape (eager dispatch would compile a small program for every
operation of every call, which was nearly all of this file's time)."""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

import flowjax
from flowjax._kernels._fusion import materialize
from flowjax._simulate._mac import interpolate, point_axes
from flowjax._simulate._solve import spectral_solve

from .helpers import FAST_COMPILE

_interpolate = jax.jit(interpolate, static_argnums=2, compiler_options=FAST_COMPILE)
# `shift` and `scale` are traced: the Poisson (singular) and Helmholtz-like solves of one
# shape share a program, and the zero eigenvalue is then found at run time, as in the step.
_spectral_solve = jax.jit(spectral_solve, static_argnums=2, compiler_options=FAST_COMPILE)


@pytest.mark.parametrize("dim", [2, 3])
def test_interpolate_matches_scipy(x64, dim):
    rng = np.random.default_rng(dim)
    shape = (7, 6, 5)[:dim]
    values = rng.standard_normal(shape)
    # Points over the whole array, its last cells and its faces included.
    idx = [rng.uniform(0.0, n - 1, 300) for n in shape]
    idx[0][:3] = [0.0, shape[0] - 1, 2.0]
    total, lo, hi = _interpolate(jax.device_put(values), [jax.device_put(i) for i in idx], True)
    want = scipy.ndimage.map_coordinates(values, np.stack(idx), order=1, mode="nearest")
    np.testing.assert_allclose(np.asarray(total), want, rtol=0, atol=1e-13)
    # The range is the extremes of the 2^dim values the interpolant reads.
    i0 = [np.clip(np.floor(i), 0, n - 2).astype(int) for i, n in zip(idx, shape)]
    corners = np.stack(
        [
            values[tuple(i + c for i, c in zip(i0, cs))]
            for cs in itertools.product((0, 1), repeat=dim)
        ]
    )
    np.testing.assert_array_equal(np.asarray(lo), corners.min(0))
    np.testing.assert_array_equal(np.asarray(hi), corners.max(0))


def _laplacian_1d(n: int, h: float, periodic: bool) -> np.ndarray:
    """The cell Laplacian along one axis: periodic, or zero normal gradient at walls."""
    m = -2.0 * np.eye(n) + np.eye(n, k=1) + np.eye(n, k=-1)
    if periodic:
        m[0, -1] = m[-1, 0] = 1.0
    else:
        m[0, 0] = m[-1, -1] = -1.0
    return m / h**2


@pytest.mark.parametrize(
    "shape, periodic",
    [
        ((8, 6), (True, True)),
        ((7, 5), (True, True)),  # odd sizes: the real FFT's last bin is not a Nyquist bin
        ((6, 5, 4), (True, False, True)),
        ((5, 4, 6), (False, False, False)),
    ],
)
def test_spectral_solve_matches_dense(x64, shape, periodic):
    rng = np.random.default_rng(0)
    h = rng.uniform(0.5, 1.5, len(shape))
    eyes = [np.eye(n) for n in shape]
    lap = 0.0
    for a, n in enumerate(shape):
        mats = list(eyes)
        mats[a] = _laplacian_1d(n, h[a], periodic[a])
        term = mats[0]
        for m in mats[1:]:
            term = np.kron(term, m)
        lap = lap + term
    # The pressure solve (singular: L alone) and the implicit viscosity solve (shift > 0).
    for shift, scale in [(0.0, -1.0), (1.0, 0.3)]:
        op = shift * np.eye(lap.shape[0]) - scale * lap
        rhs = rng.standard_normal(shape)
        if shift == 0.0:
            rhs -= rhs.mean()  # the Poisson problem needs a zero-mean right-hand side
        got = _spectral_solve(jax.device_put(rhs), jax.device_put(h), periodic, shift, scale)
        # The solver returns the solution with no constant mode when the operator is singular.
        want = np.linalg.lstsq(op, rhs.ravel(), rcond=None)[0].reshape(shape)
        np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-11)


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _points_both_ways(grid):
    """For the cells and each face component: the stacked `point_axes` and the grid's own."""
    return [
        (
            jnp.stack(point_axes(grid, component), axis=-1),
            grid.cell_centers() if component is None else grid.face_centers(component),
        )
        for component in [None, *range(grid.dim)]
    ]


@pytest.mark.parametrize("dim", [2, 3])
def test_point_axes_are_the_grid_points(dim):
    grid = flowjax.MACGrid([0.1, -0.2, 0.3][:dim], [1.1, 0.7, 2.0][:dim], (5, 4, 3)[:dim])
    pairs = _points_both_ways(grid)
    assert len(pairs) == dim + 1
    for got, want in pairs:
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_materialize_is_an_identity():
    # Checked where the solver uses it, inside a compiled program: the conditional's
    # predicate is then a run-time value, as in the step.
    @jax.jit
    def everything(tree, with_nan, x):
        grad = jax.grad(lambda x: jnp.sum(materialize([x * x])[0]))(x)
        batched = jax.vmap(lambda x: materialize([2 * x])[0])(x)
        return materialize(tree), materialize([with_nan])[0], grad, batched

    tree = (np.arange(5.0), [np.arange(3), np.full((2, 2), np.nan)])
    # (`jax.device_put`: `jnp.asarray` of host data compiles a small program per shape.)
    tree = jax.tree.map(jax.device_put, tree)
    out, with_nan, grad, batched = everything(
        tree, jax.device_put(np.array([np.nan, 1.0])), jax.device_put(np.arange(4.0))
    )
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(out)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # NaN in the first leaf takes the other branch, with the same values.
    np.testing.assert_array_equal(np.asarray(with_nan), [np.nan, 1.0])
    np.testing.assert_array_equal(np.asarray(grad), [0.0, 2.0, 4.0, 6.0])
    np.testing.assert_array_equal(np.asarray(batched), [0.0, 2.0, 4.0, 6.0])
