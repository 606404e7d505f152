"""Multi-process runs on JAX's own multi-controller runtime (`jax.distributed`), on local
CPU processes with gloo collectives: the sharded calls span every process's devices and
give what one process gives.

Each worker (tests/distributed_worker.py) is a separate Python process, as on a farm or a
multi-GPU machine: it joins the run through a coordinator on 127.0.0.1, shards the scene
of tests/distributed_scene.py over the global devices (one CPU device per process), and
writes what it gathered; or runs a data-parallel fit (with a checkpoint, then resumed from
it), whose solution every process holds. Slow: each process starts JAX and compiles its
programs.
"""

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import flowjax
from flowjax._files._checkpoint import load_checkpoint

from .distributed_scene import fit_record, fit_scene, grid, scene

HERE = Path(__file__).parent
# Every process must have joined and finished well within this (seconds).
TIMEOUT = 300


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(n: int, out: Path, mode: str = "calls") -> list[str]:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), env.get("PYTHONPATH", "")])
    # One CPU device per process, whatever this process was started with.
    flags = env.get("XLA_FLAGS", "").split()
    env["XLA_FLAGS"] = " ".join(f for f in flags if "host_platform_device_count" not in f)
    port = str(_free_port())
    logs = [open(out / f"log_{mode}_{i}.txt", "w+") for i in range(n)]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(HERE / "distributed_worker.py"),
                str(i),
                str(n),
                port,
                str(out),
                mode,
            ],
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


def _assert_same_fit(got, want, what: str) -> None:
    # The same steps: only the order of the sums over particles (and over the processes'
    # shares of them) differs.
    for name, value in want.items():
        if np.issubdtype(value.dtype, np.floating):
            np.testing.assert_allclose(
                got[name], value, rtol=1e-11, atol=1e-14, err_msg=f"{name}, {what}"
            )
        else:
            np.testing.assert_array_equal(got[name], value, err_msg=f"{name}, {what}")


@pytest.mark.slow
def test_data_parallel_fit_over_processes_equals_one_process(x64, tmp_path):
    # Two processes fit the scene with the particles split between them, checkpointing;
    # then resume from the checkpoint with more steps. Each equals one process's fit.
    _run(2, tmp_path, "fit")
    field, targets, kwargs = fit_scene()
    ref = flowjax.fit(field, targets, **kwargs)
    want = fit_record(ref)
    assert want["iterations"] == kwargs["max_steps"]
    velocity = np.asarray(flowjax.sample(ref.field, np.zeros((2, 3))))
    for i in range(2):  # every process holds the whole solution
        got = np.load(tmp_path / f"fit_{i}.npz")
        _assert_same_fit(got, want, f"process {i}")
        np.testing.assert_allclose(got["velocity"], velocity, rtol=1e-11)
        # Each process held half of the (padded) particles: 7 + 3 seeds as 8 + 4.
        (n, _), (per_process, _) = got["seeds"]
        assert (n, per_process) == (12, 6)
        rows, rows_per_process = got["residuals"]
        assert rows == 2 * rows_per_process and rows >= want["num_residuals"]
    # Process 0 alone wrote the checkpoint, with the fit's progress.
    assert not (tmp_path / "p1" / "checkpoint.npz").exists()
    ck = load_checkpoint(tmp_path / "p0" / "checkpoint.npz")
    assert ck["step"] == kwargs["max_steps"]
    np.testing.assert_allclose(ck["history"], want["loss_history"], rtol=1e-11)

    # Resumed (every process reads the checkpoint: on one host, a copy for process 1),
    # the state split over the processes as the programs lay it out.
    shutil.copy(tmp_path / "p0" / "checkpoint.npz", tmp_path / "p1" / "checkpoint.npz")
    _run(2, tmp_path, "resume")
    want = fit_record(flowjax.fit(field, targets, **{**kwargs, "max_steps": 7}))
    for i in range(2):
        _assert_same_fit(np.load(tmp_path / f"resume_{i}.npz"), want, f"resumed, process {i}")
