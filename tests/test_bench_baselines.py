"""The NumPy baselines of `flowjax bench`'s spline and turbulence suites.

Every NumPy formulation a suite measures computes flowjax's values in float32, returns
the points' dtype, and in float64 equals the straightforward formula to round-off (so
that a rearrangement that is faster because it computes something else cannot become a
baseline). The inputs are drawn with NumPy; 301 points are not a whole number of any
formulation's chunks.
"""

import numpy as np
import pytest

import flowjax
from flowjax._app._bench import _spline, _turbulence


def relative(got, want):
    return float(np.max(np.abs(got - want)) / np.max(np.abs(want)))


@pytest.fixture(scope="module")
def spline_case():
    # Two of the suite's spline flows at a lower order: the same sum, a smaller program.
    field = _spline.scene(n_splines=2, order=4)
    nodes = _spline.numpy_nodes(field)
    x = np.random.default_rng(0).uniform(-1.2, 1.2, (301, 3)).astype(np.float32)
    return nodes, x, np.asarray(flowjax.sample(field, x))


@pytest.mark.parametrize("name", list(_spline.FORMULATIONS))
def test_spline_formulations_compute_flowjax_values(spline_case, name):
    nodes, x, want = spline_case
    fn = _spline.FORMULATIONS[name]
    got = fn(x, nodes)
    assert got.dtype == np.float32 and got.shape == x.shape
    assert relative(got, want) < 2e-6
    # In float64, with directions of unit length (the rearranged formulations write
    # `rho^2 = |r|^2 - z^2`), against the formula as written.
    nodes64 = [v.astype(np.float64) for v in nodes]
    nodes64[1] /= np.linalg.norm(nodes64[1], axis=1, keepdims=True)
    x64 = x.astype(np.float64)
    got64 = fn(x64, nodes64)
    assert got64.dtype == np.float64
    assert relative(got64, _spline.numpy_reference(x64, nodes64)) < 1e-12


def test_spline_node_constants_keep_the_points_dtype(spline_case):
    nodes, _, _ = spline_case
    constants = _spline._node_constants([v.astype(np.float64) for v in nodes], np.float32)
    for value in constants.values():
        for array in value if isinstance(value, list) else [value]:
            assert array.dtype == np.float32


@pytest.fixture(scope="module")
def vortex_case():
    # Larger vortices than the suite's, so that most points see several.
    state = _turbulence.vortex_state(64, radius=(0.1, 0.25))
    vortices = _turbulence.numpy_vortices(state)
    x = np.random.default_rng(1).uniform(0.0, 1.0, (301, 3)).astype(np.float32)
    field = flowjax.TurbulentField(state, cull=False)
    return vortices, x, np.asarray(flowjax.sample(field, x))


@pytest.mark.parametrize("name", list(_turbulence.FORMULATIONS))
def test_turbulence_formulations_compute_flowjax_values(vortex_case, name):
    vortices, x, want = vortex_case
    fn = _turbulence.FORMULATIONS[name]
    got = fn(x, vortices)
    assert got.dtype == np.float32 and got.shape == x.shape
    # The cross product taken out of the sum cancels to about 3e-6 (module docstring).
    assert relative(got, want) < 1e-5
    vortices64, x64 = [v.astype(np.float64) for v in vortices], x.astype(np.float64)
    got64 = fn(x64, vortices64)
    assert got64.dtype == np.float64
    assert relative(got64, _turbulence.numpy_cross(x64, vortices64)) < 1e-12


@pytest.mark.slow
def test_the_spline_and_turbulence_benchmarks_report_every_rate_against_peak():
    from flowjax._app._bench._common import ROW_KEYS

    rows = _spline.run(quick=True) + _turbulence.run(quick=True)
    rates = [r for r in rows if r["unit"] in ("point-node/s", "particle/s")]
    assert len(rates) == 3 + 6
    for r in rows:
        assert set(ROW_KEYS) <= set(r)
    for r in rates:
        assert r["value"] > 0 and r["baseline_value"] > 0 and 0 < r["peak_fraction"]
        inside = "inside a user's jit" in r["name"]  # against `sample` at top level
        assert r["baseline"].startswith("flowjax.sample at top level" if inside else "NumPy")
    # The headline rows give their spread and every formulation tried.
    assert "min / median / max" in rates[0]["notes"] and rates[0]["met"] is None
    for label in _spline.FORMULATIONS:
        assert label in rates[0]["notes"]
    dense = next(r for r in rates if r["name"] == "256 vortices, dense")
    for label in _turbulence.FORMULATIONS:
        assert label in dense["notes"]
