"""The lattice kernels (`flowjax/_kernels/_lattice.py`) against references that share no
code with them: SciPy's `RegularGridInterpolator` for the trilinear read, and forward-mode
autodiff of a plain sum over all 64 cubic B-splines of the potential for the curl. Both
lattice fields read one point with the same kernel as many (`__call__` is the kernel at
`n = 1`), so these checks cover `__call__`, `evaluate_many` and their derivatives.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.interpolate

import flowjax


def _box_points(rng, lower, upper, n):
    # Points inside the box, with the corners, a face and an edge of it among them (the
    # last cell is closed at the top).
    inner = lower + (upper - lower) * rng.uniform(size=(n, 3))
    edges = np.array([lower, upper, [upper[0], lower[1], upper[2]], [lower[0], 0.3, upper[2]]])
    return np.concatenate([inner, edges])


def test_trilinear_matches_scipy(x64):
    rng = np.random.default_rng(0)
    shape = (5, 4, 6)
    lower, upper = np.array([-1.0, 0.0, 0.5]), np.array([1.0, 1.5, 2.0])
    values = rng.normal(size=(*shape, 3))
    grid = flowjax.Grid(lower, upper, shape)
    field = flowjax.GridField(grid, values)
    axes = [np.linspace(lower[d], upper[d], shape[d]) for d in range(3)]
    x = _box_points(rng, lower, upper, 64)
    want = scipy.interpolate.RegularGridInterpolator(axes, values, method="linear")(x)

    @jax.jit
    def both(f, x):
        return f.evaluate_many(x), jax.vmap(f)(x)

    many, one_by_one = both(field, jax.device_put(x))
    np.testing.assert_allclose(np.asarray(many), want, rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(one_by_one), want, rtol=0, atol=1e-13)


def _cubic_bspline(s):
    # The uniform cubic B-spline centred on 0, support [-2, 2] (an independent piecewise
    # form, not the kernel's per-cell weights).
    a = jnp.abs(s)
    inner = (4.0 - 6.0 * a**2 + 3.0 * a**3) / 6.0
    outer = (2.0 - a) ** 3 / 6.0
    return jnp.where(a < 1.0, inner, jnp.where(a < 2.0, outer, 0.0))


# Slow: the curl kernel against autodiff of the potential in float64; the batched curl
# against the per-point curl lattice is checked by default (tests/test_preview_fast.py's
# test_lattice_batched_equals_per_point), and the curl on exact flows by tests/test_grid.py.
@pytest.mark.slow
def test_curl_matches_autodiff_of_the_potential(x64):
    rng = np.random.default_rng(1)
    shape = (5, 6, 4)
    lower, upper = np.array([0.0, -1.0, 0.0]), np.array([2.0, 1.5, 1.0])
    coeffs = rng.normal(size=(shape[0] + 2, shape[1] + 2, shape[2] + 2, 2))
    grid = flowjax.Grid(lower, upper, shape)
    field = flowjax.CurlGridField(grid, coeffs)
    h = (upper - lower) / (np.array(shape) - 1)
    # Coefficient (i, j, k) belongs to the B-spline centred on node (i - 1, j - 1, k - 1).
    centres = [lower[d] + (np.arange(shape[d] + 2) - 1) * h[d] for d in range(3)]

    def potential(x):
        bx, by, bz = (_cubic_bspline((x[d] - centres[d]) / h[d]) for d in range(3))
        a = jnp.einsum("i,j,k,ijkc->c", bx, by, bz, coeffs)
        return jnp.array([0.0, a[0], a[1]])

    def curl(x):
        j = jax.jacfwd(potential)(x)  # j[c, d] = dA_c / dx_d
        return jnp.array([j[2, 1] - j[1, 2], j[0, 2] - j[2, 0], j[1, 0] - j[0, 1]])

    @jax.jit
    def all_three(f, x):
        return f.evaluate_many(x), jax.vmap(f)(x), jax.vmap(curl)(x)

    x = _box_points(rng, lower, upper, 64)
    many, one_by_one, want = all_three(field, jax.device_put(x))
    scale = np.abs(np.asarray(want)).max()
    np.testing.assert_allclose(np.asarray(many), want, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(np.asarray(one_by_one), want, rtol=0, atol=1e-12 * scale)
