"""One process of tests/test_distributed.py: joins a `jax.distributed` run over local CPU
processes (gloo collectives) and, by `MODE`:

- `calls` (the default): runs the sharded calls over the global devices and writes what
  it gathered to `OUT/process_<i>.npz`;
- `fit`: runs the data-parallel fit of `distributed_scene.fit_scene` (float64) with a
  checkpoint at `OUT/p<i>/checkpoint.npz`, every 2 steps, and writes what the tests
  compare (and how its Jacobian program split the particles) to `OUT/fit_<i>.npz`;
- `resume`: the same fit resumed from that checkpoint with `max_steps` 7.

Run as `python tests/distributed_worker.py PROCESS_ID NUM_PROCESSES PORT OUT [MODE]`.
"""

import sys
from pathlib import Path

import jax

process_id, num_processes, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
mode = sys.argv[5] if len(sys.argv) > 5 else "calls"
jax.config.update("jax_cpu_collectives_implementation", "gloo")
if mode != "calls":
    jax.config.update("jax_enable_x64", True)
jax.distributed.initialize(
    coordinator_address=f"127.0.0.1:{port}",
    num_processes=num_processes,
    process_id=process_id,
    initialization_timeout=60,
)

import numpy as np  # noqa: E402

import flowjax  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from distributed_scene import (  # noqa: E402
    fit_record,
    fit_scene,
    grid,
    jacobian_programs,
    scene,
    split_of,
)

assert jax.process_count() == num_processes and jax.device_count() == num_processes
mesh = flowjax.parallel.device_mesh()
assert mesh.shape["particles"] == num_processes
if mode == "calls":
    field, x = scene()
    gather = flowjax.parallel.gather
    results = {
        "sample": gather(flowjax.parallel.sharded_sample(field, x, 0.3, mesh=mesh)),
        "advect": gather(flowjax.parallel.sharded_advect(field, x, 0.0, 0.05, 6, mesh=mesh)),
        "bake": np.asarray(flowjax.parallel.sharded_bake(field, grid(), 0.3, mesh=mesh).values),
    }
    traj = gather(flowjax.parallel.sharded_advect_particles(field, x, 0.0, 0.05, 6, mesh=mesh))
    results.update(positions=traj.positions, alive=traj.alive, status=traj.status)
    np.savez(f"{out}/process_{process_id}.npz", **results)
else:
    field, targets, kwargs = fit_scene()
    # A checkpoint path of each process's own, to see which of them writes.
    checkpoint = Path(out) / f"p{process_id}" / "checkpoint.npz"
    checkpoint.parent.mkdir(exist_ok=True)
    if mode == "resume":
        kwargs.update(max_steps=7, resume=True)
    sol = flowjax.fit(
        field, targets, mesh=mesh, checkpoint=checkpoint, checkpoint_every=2, **kwargs
    )
    # The fitted field is this process's own: usable with its arrays.
    velocity = np.asarray(flowjax.sample(sol.field, np.zeros((2, 3)), 0.0))
    (program,) = jacobian_programs()
    np.savez(
        f"{out}/{mode}_{process_id}.npz",
        **fit_record(sol),
        **split_of(program),
        velocity=velocity,
        seconds=np.asarray(sol.wall_seconds),
    )
jax.distributed.shutdown()
