"""The scene of tests/test_distributed.py, shared by the test and its worker processes."""

import numpy as np

import flowjax


def scene():
    """A spline flow, a vortex and a stream, and 1001 points (not a multiple of 2 or 4)."""
    rng = np.random.default_rng(0)
    cp = rng.uniform(-1.0, 1.0, (5, 3)).astype(np.float32)
    field = (
        flowjax.SplineFlow(flowjax.BSpline(cp), strength=1.0, radius=0.4)
        + flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.5, core_radius=0.3)
        + flowjax.Uniform([0.2, 0.0, 0.1])
    )
    return field, rng.uniform(-1.0, 1.0, (1001, 3)).astype(np.float32)


def grid():
    return flowjax.Grid(lower=[-1.0] * 3, upper=[1.0] * 3, shape=(7, 6, 5))
