"""Multi-process runs on JAX's own multi-controller runtime (`jax.distributed`), on local
CPU processes with gloo collectives: the sharded calls span every process's devices and
give what one process gives.

Each worker (tests/distributed_worker.py) is a separate Python process, as on a farm or a
multi-GPU machine: it joins the run through a coordinator on 127.0.0.1, shards the scene
of tests/distributed_scene.py over the global devices (one CPU device per process), and
writes what it gathered. Slow: each process starts JAX and compiles its programs.
"""

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import flowjax

from .distributed_scene import grid, scene

HERE = Path(__file__).parent
# Every process must have joined and finished well within this (seconds).
TIMEOUT = 300


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(n: int, out: Path) -> list[subprocess.CompletedProcess]:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), env.get("PYTHONPATH", "")])
    # One CPU device per process, whatever this process was started with.
    flags = env.get("XLA_FLAGS", "").split()
    env["XLA_FLAGS"] = " ".join(f for f in flags if "host_platform_device_count" not in f)
    port = str(_free_port())
    logs = [open(out / f"log_{i}.txt", "w+") for i in range(n)]
    procs = [
        subprocess.Popen(
            [sys.executable, str(HERE / "distributed_worker.py"), str(i), str(n), port, str(out)],
            stdout=logs[i],
            stderr=subprocess.STDOUT,
            env=env,
        )
        for i in range(n)
    ]
    try:
        for p in procs:
            p.wait(timeout=TIMEOUT)
    finally:
        for p in procs:  # every process stopped, whatever happened
            if p.poll() is None:
                p.kill()
                p.wait()
    texts = []
    for f in logs:
        f.seek(0)
        texts.append(f.read())
        f.close()
    for i, p in enumerate(procs):
        assert p.returncode == 0, f"process {i} of {n} exited {p.returncode}:\n{texts[i][-3000:]}"
    return texts


@pytest.mark.slow
@pytest.mark.parametrize("n", [2, 4])
def test_sharded_calls_over_processes_equal_one_process(n, tmp_path):
    _run(n, tmp_path)
    field, x = scene()
    ref = {
        "sample": np.asarray(flowjax.sample(field, x, 0.3)),
        "advect": np.asarray(flowjax.advect(field, x, 0.0, 0.05, 6)),
        "bake": np.asarray(flowjax.bake(field, grid(), 0.3).values),
    }
    traj = flowjax.advect_particles(field, x, 0.0, 0.05, 6)
    ref.update(
        positions=np.asarray(traj.positions),
        alive=np.asarray(traj.alive),
        status=np.asarray(traj.status),
    )
    for i in range(n):  # every process holds the whole result
        got = np.load(tmp_path / f"process_{i}.npz")
        assert sorted(got.files) == sorted(ref)
        for name, want in ref.items():
            assert got[name].shape == want.shape, (i, name)
            # Each particle's (and node's) arithmetic is one process's, but a shard's size
            # (1001 points over 2 or 4 processes) changes how XLA blocks the vectorized sums:
            # the same to float32 round-off (measured: bit for bit for `sample`, `bake` and
            # the particles on 2 processes, not for `advect`, nor `bake` on 4). Flags and
            # status are exact.
            if np.issubdtype(want.dtype, np.floating):
                scale = max(1.0, float(np.max(np.abs(want))))
                np.testing.assert_allclose(got[name], want, rtol=0, atol=1e-6 * scale, err_msg=name)
            else:
                np.testing.assert_array_equal(got[name], want, err_msg=f"{name}, process {i}")
