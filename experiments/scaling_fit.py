"""A data-parallel `flowjax.fit` over 1 and 2 processes, against the fit without a mesh.

Each run starts `P` local Python processes joined by `jax.distributed` (gloo collectives,
one CPU device each, as tests/test_distributed.py does); every process calls
`flowjax.fit(..., mesh=flowjax.parallel.device_mesh())` with the same arguments, so the
particles are split between them and the solver's sums are collectives. The scene: a
spline flow's 6 control points (18 parameters) fitted with Levenberg-Marquardt (forward-
mode Jacobian) to a keyframed path for `--particles` particles over `--frames` frames,
`--steps` solver steps (not stopping when reached). Each process fits twice: the first
fit compiles (`first_seconds`, compilation included), the second reuses its programs
(`steps_seconds`: the solver's steps alone, between barriers). "0 processes" is the
fit without a mesh in one plain process, the baseline.

    python experiments/scaling_fit.py --out out/scaling_fit --particles 4000 --frames 30

Writes `scaling_fit.json` (every time, the loss histories, the machine's cores and load)
and prints the table. As for experiments/scaling_processes.py, one process alone uses
every core of its machine; `--pin` gives each process one core.
"""

import argparse
import json
import os
import time
from pathlib import Path

from flowjax._app._bench._common import run_local_processes

WORKER = r"""
import os, sys, time, json
pid, n, port = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
count, frames, steps, pin = (int(a) for a in sys.argv[4:8])
if pin:  # one core per process (before JAX sizes its thread pools)
    os.sched_setaffinity(0, {pid % os.cpu_count()})
import jax
if n:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=n,
                               process_id=pid, initialization_timeout=120)
import numpy as np
import flowjax
from jax.experimental import multihost_utils

rng = np.random.default_rng(0)
cp = rng.uniform(-1, 1, (6, 3)).astype(np.float32)
field = flowjax.SplineFlow(flowjax.BSpline(cp), strength=1.0, radius=0.5) + flowjax.Uniform(
    [0.2, 0.0, 0.0])
seeds = rng.uniform(-0.3, 0.3, (count, 3)).astype(np.float32)
end = (frames - 1) / 30  # within the simulated interval, in float32 too
times = np.asarray([end / 3, 2 * end / 3, end])
path = np.asarray([[0.2, 0.1, 0.0], [0.4, 0.3, 0.1], [0.6, 0.3, 0.2]])
target = flowjax.PathTarget(path, seeds, times=times, name="path")
mesh = flowjax.parallel.device_mesh() if n else None
def where(f):
    return f.fields[0].spline.control_points
kwargs = dict(dt=1 / 30, n_steps=frames, params=where, solver="levenberg-marquardt",
              jacobian="fwd", max_steps=steps, stop_when_reached=False, mesh=mesh)
def barrier(name):
    if n:
        multihost_utils.sync_global_devices(name)
barrier("first")
t = time.perf_counter()
first = flowjax.fit(field, [target], **kwargs)
first_seconds = time.perf_counter() - t
barrier("second")
t = time.perf_counter()
second = flowjax.fit(field, [target], **kwargs)
barrier("end")
steps_seconds = time.perf_counter() - t
if pid == 0:
    print("RESULT", json.dumps({
        "processes": n, "particles": count, "first_seconds": first_seconds,
        "steps_seconds": steps_seconds, "iterations": second.iterations,
        "loss_history": [float(x) for x in second.loss_history],
    }))
if n:
    jax.distributed.shutdown()
"""


def run_group(
    n: int, count: int, frames: int, steps: int, pin: bool = False, timeout: float = 900
) -> dict:
    """One fit (twice) over `n` processes (`0`: one process, no mesh)."""
    return run_local_processes(
        WORKER, n, [str(count), str(frames), str(steps), str(int(pin))], timeout
    )


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/scaling_fit")
    parser.add_argument("--particles", type=int, default=4000)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--processes", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--pin", action="store_true", help="one core per process")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    rows = [run_group(n, args.particles, args.frames, args.steps, args.pin) for n in args.processes]
    base = rows[0]
    for r in rows:
        r["speedup"] = base["steps_seconds"] / r["steps_seconds"]
        # Every run takes the same steps: its losses differ from the baseline's by the
        # round-off of sums taken in another order.
        r["loss_rel_diff"] = max(
            abs(x - y) / abs(y) for x, y in zip(r["loss_history"], base["loss_history"])
        )
    report = {
        "what": "flowjax.fit with mesh=, LM fwd, 18 parameters, one CPU device per process",
        "particles": args.particles,
        "frames": args.frames,
        "steps": args.steps,
        "cores": os.cpu_count(),
        "pinned": args.pin,
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "when": time.strftime("%Y-%m-%d %H:%M:%S"),
        "rows": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scaling_fit.json").write_text(json.dumps(report, indent=2))
    print(f"{'processes':>9} {'first s':>9} {'steps s':>9} {'speed-up':>9} {'loss diff':>10}")
    for r in rows:
        print(
            f"{r['processes']:>9} {r['first_seconds']:>9.2f} {r['steps_seconds']:>9.3f} "
            f"{r['speedup']:>9.2f} {r['loss_rel_diff']:>10.1e}"
        )
    print(f"{os.cpu_count()} cores; load {load_before} before, {report['load_after']} after")
    return report


if __name__ == "__main__":
    main()
