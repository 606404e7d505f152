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


def fit_scene():
    """A small data-parallel fit: a uniform wind's velocity and a fixed vortex's
    strength, fitted to a keyframed path (7 particles: not a multiple of 2 or 4) and a
    bucket (3 of them, again), with a magnitude penalty (3 residuals); float64.

    **Returns:** `(field, targets, kwargs)` for `flowjax.fit(field, targets, **kwargs)`.
    """
    rng = np.random.default_rng(1)
    seeds = rng.uniform(-0.5, 0.5, (7, 3))
    field = flowjax.Uniform([0.0, 0.0, 0.0]) + flowjax.LineVortex(
        [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.2, core_radius=0.3
    )
    times = np.array([0.1, 0.2])
    targets = [
        flowjax.PathTarget([[0.1, 0.0, 0.05], [0.2, 0.0, 0.1]], seeds, times=times, name="path"),
        flowjax.ReachTarget(flowjax.Sphere([0.3, 0.0, 0.1], 0.1), seeds[:3], name="bucket"),
    ]
    kwargs = dict(
        dt=0.1,
        n_steps=2,
        max_steps=5,
        params=lambda f: (f.fields[0].velocity, f.fields[1].strength),
        regularizers=[flowjax.Magnitude(lambda f: f.fields[0].velocity, weight=1e-3)],
    )
    return field, targets, kwargs


def fit_record(sol) -> dict:
    """What the tests compare of a `FitSolution`, as NumPy arrays (for `np.savez`)."""
    out = {
        "params": np.concatenate(
            [np.ravel(sol.field.fields[0].velocity), np.ravel(sol.field.fields[1].strength)]
        ),
        "loss_history": np.asarray(sol.loss_history),
        "iterations": np.asarray(sol.iterations),
        "num_residuals": np.asarray(sol.num_residuals),
        "result": np.asarray(sol.result),
    }
    for i, t in enumerate(sol.targets):
        out[f"target_{i}"] = np.asarray(
            [t.rms_error, t.max_error, t.target_size, t.relative_rms_error]
        )
        out[f"flagged_{i}"] = np.asarray(t.flagged, int)
        out[f"runaway_{i}"] = np.asarray(t.runaway, int)
    return out


def jacobian_programs() -> list:
    """The compiled Jacobian programs of the fits this process ran (least squares)."""
    from flowjax._design._fit import _PROGRAMS

    return [programs["jac"] for programs in _PROGRAMS.values() if "jac" in programs]


def split_of(program) -> dict:
    """How a compiled Jacobian program lays out the particles and residuals: the seeds'
    (the one input split along the particles) and the residuals' shapes, whole and on
    one device, and the flops one device runs."""
    import jax

    # (`None` for an input the program does not read.)
    shardings = jax.tree.leaves(program.input_shardings, is_leaf=lambda x: x is None)
    seeds = [
        (arg.shape, s.shard_shape(arg.shape))
        for arg, s in zip(jax.tree.leaves(program.args_info), shardings)
        if getattr(s, "spec", None) == jax.sharding.PartitionSpec("particles")
    ]
    residuals = jax.tree.leaves(program.out_info)[0]
    cost = program.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    return {
        "seeds": np.asarray(seeds[0] if seeds else ((0, 0), (0, 0))),
        "residuals": np.asarray(
            [residuals.shape[0], residuals.sharding.shard_shape(residuals.shape)[0]]
        ),
        "flops": np.asarray(float(cost.get("flops", np.nan))),
    }
