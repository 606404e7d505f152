"""One process of tests/test_distributed.py: joins a `jax.distributed` run over local CPU
processes (gloo collectives), runs the sharded calls over the global devices, and writes
what it gathered to `OUT/process_<i>.npz`.

Run as `python tests/distributed_worker.py PROCESS_ID NUM_PROCESSES PORT OUT`.
"""

import sys

import jax

process_id, num_processes, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(
    coordinator_address=f"127.0.0.1:{port}",
    num_processes=num_processes,
    process_id=process_id,
    initialization_timeout=60,
)

import numpy as np  # noqa: E402

import flowjax  # noqa: E402

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
from distributed_scene import grid, scene  # noqa: E402

field, x = scene()
assert jax.process_count() == num_processes and jax.device_count() == num_processes
mesh = flowjax.parallel.device_mesh()
assert mesh.shape["particles"] == num_processes
gather = flowjax.parallel.gather
results = {
    "sample": gather(flowjax.parallel.sharded_sample(field, x, 0.3, mesh=mesh)),
    "advect": gather(flowjax.parallel.sharded_advect(field, x, 0.0, 0.05, 6, mesh=mesh)),
    "bake": np.asarray(flowjax.parallel.sharded_bake(field, grid(), 0.3, mesh=mesh).values),
}
traj = gather(flowjax.parallel.sharded_advect_particles(field, x, 0.0, 0.05, 6, mesh=mesh))
results.update(positions=traj.positions, alive=traj.alive, status=traj.status)
np.savez(f"{out}/process_{process_id}.npz", **results)
jax.distributed.shutdown()
