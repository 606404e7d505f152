"""Sharded sampling, advection, baking and fitting over 4 CPU devices equal one device.

The device count is fixed when JAX starts, so the check runs in a subprocess with
`XLA_FLAGS=--xla_force_host_platform_device_count=4`. Each particle's arithmetic is the
same on every device; only the blocking of sums over quadrature nodes may differ with the
shard size, so float64 results agree to 1e-13 and float32 ones to round-off.
"""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import flowjax

from .distributed_scene import fit_record, fit_scene, jacobian_programs, split_of

HERE = Path(__file__).parent

SCRIPT = textwrap.dedent(
    """
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import flowjax

    assert jax.device_count() == 4, jax.devices()
    rng = np.random.default_rng(0)
    cp = jnp.asarray(rng.uniform(-1, 1, (5, 3)))
    field = (
        flowjax.SplineFlow(flowjax.BSpline(cp), strength=1.0, radius=0.4)
        + flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.5, core_radius=0.3)
        + flowjax.Uniform([0.2, 0.0, 0.1])
    )
    x = jnp.asarray(rng.uniform(-1, 1, (1001, 3)))  # not a multiple of 4
    mesh = flowjax.parallel.device_mesh()
    assert mesh.shape["particles"] == 4

    a, b = flowjax.sample(field, x), flowjax.parallel.sharded_sample(field, x, mesh=mesh)
    assert b.shape == a.shape
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-13)

    a = flowjax.advect(field, x, 0.0, 1 / 30, 6)
    b = flowjax.parallel.sharded_advect(field, x, 0.0, 1 / 30, 6, mesh=mesh)
    assert b.shape == a.shape
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-13)

    box = ([-1.05] * 3, [1.05] * 3)
    a = flowjax.advect_particles(field, x, 0.0, 1 / 30, 6, bounds=box)
    b = flowjax.parallel.sharded_advect_particles(field, x, 0.0, 1 / 30, 6, mesh=mesh, bounds=box)
    np.testing.assert_allclose(b.positions, a.positions, rtol=0, atol=1e-13)
    assert np.array_equal(b.status, a.status) and np.array_equal(b.alive, a.alive)
    assert int(a.count(flowjax.ParticleStatus.OUT_OF_BOUNDS)) > 0  # the box matters

    grid = flowjax.Grid(lower=[-1.0] * 3, upper=[1.0] * 3, shape=(9, 10, 11))
    a, b = flowjax.bake(field, grid), flowjax.parallel.sharded_bake(field, grid, mesh=mesh)
    np.testing.assert_allclose(b.values, a.values, rtol=0, atol=1e-13)

    # Two devices of the four: a mesh over a subset.
    two = flowjax.parallel.device_mesh(jax.devices()[:2])
    b = flowjax.parallel.sharded_sample(field, x, mesh=two)
    np.testing.assert_allclose(b, flowjax.sample(field, x), atol=1e-13)
    print("OK")
    """
)


def _four_devices() -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    return env


@pytest.mark.slow
def test_sharded_equals_one_device():
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        env=_four_devices(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    assert out.stdout.strip().endswith("OK")


def test_bad_mesh_is_named():
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh

    field = flowjax.Uniform([1.0, 0.0, 0.0])
    mesh = Mesh(np.asarray(jax.devices()), ("other",))
    with pytest.raises(ValueError, match="mesh"):
        flowjax.parallel.sharded_sample(field, jnp.zeros((4, 3)), mesh=mesh)
    with pytest.raises(ValueError, match="positions"):
        flowjax.parallel.sharded_advect(field, jnp.zeros((4, 2)), 0.0, 0.1, 2)
    # A fit's mesh, and a solver that cannot run over one, are named before anything runs.
    target = flowjax.ReachTarget(flowjax.Sphere([1.0, 0.0, 0.0], 0.1), np.zeros((2, 3)), time=0.1)
    with pytest.raises(ValueError, match="fit: `mesh` must be a jax.sharding.Mesh"):
        flowjax.fit(field, [target], mesh=mesh)
    with pytest.raises(ValueError, match="fit: `solver` 'lbfgsb' .*cannot run with `mesh`"):
        flowjax.fit(field, [target], solver="lbfgsb", mesh=flowjax.parallel.device_mesh())


def test_gather_is_numpy_on_one_process():
    # On one process every shard is here: `np.asarray` of each leaf (multi-process runs
    # gather from every process: tests/test_distributed.py).
    import jax.numpy as jnp
    import numpy as np

    tree = {"a": jnp.arange(6.0).reshape(2, 3), "b": (np.int32(3), jnp.ones(2, bool))}
    got = flowjax.parallel.gather(tree)
    assert isinstance(got["a"], np.ndarray) and isinstance(got["b"][1], np.ndarray)
    np.testing.assert_array_equal(got["a"], np.arange(6.0).reshape(2, 3))
    assert got["b"][0] == 3 and got["b"][1].dtype == bool


FIT_SCRIPT = textwrap.dedent(
    """
    import sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import flowjax
    sys.path.insert(0, sys.argv[1])
    from distributed_scene import fit_record, fit_scene, jacobian_programs, split_of

    assert jax.device_count() == 4, jax.devices()
    field, targets, kwargs = fit_scene()
    sol = flowjax.fit(field, targets, mesh=flowjax.parallel.device_mesh(), **kwargs)
    (program,) = jacobian_programs()
    np.savez(sys.argv[2], **fit_record(sol), **split_of(program))
    """
)


# Slow, as test_sharded_equals_one_device above: a JAX of 4 devices started in a subprocess
# (8-9 s). The mesh's errors are checked by default (test_bad_mesh_is_named), and the fit
# over 2 processes, with a checkpoint and a resume, by tests/test_distributed.py.
@pytest.mark.slow
def test_data_parallel_fit_equals_one_device(x64, tmp_path):
    # The fit over 4 devices runs in a subprocess (the device count is fixed when JAX
    # starts) while this process runs it on one: the two compile side by side.
    out = tmp_path / "split.npz"
    proc = subprocess.Popen(
        [sys.executable, "-c", FIT_SCRIPT, str(HERE), str(out)],
        env=_four_devices(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        before = {id(p) for p in jacobian_programs()}
        field, targets, kwargs = fit_scene()
        ref = flowjax.fit(field, targets, **kwargs)
        (one,) = [p for p in jacobian_programs() if id(p) not in before]
    finally:
        _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-4000:]
    got, want = np.load(out), fit_record(ref)
    # The same steps: only the order of the sums over particles differs.
    assert want["iterations"] >= 3 and want["loss_history"][-1] < 0.8 * want["loss_history"][0]
    for name, value in want.items():
        if np.issubdtype(value.dtype, np.floating):
            np.testing.assert_allclose(got[name], value, rtol=1e-11, atol=1e-14, err_msg=name)
        else:
            np.testing.assert_array_equal(got[name], value, err_msg=name)
    # The particles were split: 7 + 3 seeds padded to 8 + 4, a quarter on each device,
    # and the residuals with them; and a device's share of the Jacobian's work is about
    # a quarter of the whole (a fit that split nothing would run all of it on each).
    (n, _), (per_device, _) = got["seeds"]
    assert (n, per_device) == (12, 3)
    rows, rows_per_device = got["residuals"]
    assert rows == 4 * rows_per_device and rows >= ref.num_residuals
    assert got["flops"] < 0.5 * split_of(one)["flops"]
