"""Strong and weak scaling of `flowjax.parallel.sharded_advect` over 1, 2 and 4 processes.

Each run starts `P` local Python processes joined by `jax.distributed` (gloo collectives,
one CPU device each, as tests/test_distributed.py does), advects particles through a
spline-flow scene, and times the call on process 0 after a warm-up (the best of a few,
between barriers). Strong scaling: the same particles split over `P` processes (speed-up
`T_1 / T_P`). Weak scaling: `P` times the particles (efficiency `T_1 / T_P`). Every
figure of one run comes from the same machine in one sitting; on a machine with fewer
cores than processes the processes share cores, which the report says.

    python experiments/scaling_processes.py --out out/scaling --particles 100000

Writes `scaling_processes.json` (every time, the machine's cores and load) and prints
the table. One process alone already uses every core of its machine (XLA's CPU thread
pool), so on one machine more processes only share the same cores; `--pin` gives each
process one core, which measures what the processes themselves cost (start, collectives,
the particles split) as on a farm of one-core hosts.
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
count, frames, repeats, pin = (int(a) for a in sys.argv[4:8])
if pin:  # one core per process (before JAX sizes its thread pools)
    os.sched_setaffinity(0, {pid % os.cpu_count()})
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=n,
                           process_id=pid, initialization_timeout=120)
import numpy as np
import flowjax
from jax.experimental import multihost_utils

rng = np.random.default_rng(0)
flows = [flowjax.SplineFlow(flowjax.BSpline(rng.uniform(-1, 1, (6, 3)).astype(np.float32)),
                            strength=1.0, radius=0.3) for _ in range(4)]
field = flowjax.Superposition(flows) + flowjax.Uniform([0.2, 0.0, 0.0])
x = rng.uniform(-1, 1, (count, 3)).astype(np.float32)
mesh = flowjax.parallel.device_mesh()
def run():
    xs = flowjax.parallel.sharded_advect(field, x, 0.0, 1 / 30, frames, mesh=mesh)
    return jax.block_until_ready(xs)
run()
best = float("inf")
for _ in range(repeats):
    multihost_utils.sync_global_devices("start")
    t = time.perf_counter()
    run()
    multihost_utils.sync_global_devices("end")
    best = min(best, time.perf_counter() - t)
if pid == 0:
    print("RESULT", json.dumps({"processes": n, "particles": count, "seconds": best}))
jax.distributed.shutdown()
"""


def run_group(
    n: int, count: int, frames: int, repeats: int, pin: bool = False, timeout: float = 600
) -> float:
    """The best wall time of `sharded_advect` of `count` particles over `n` processes
    (each on a core of its own with `pin`)."""
    args = [str(count), str(frames), str(repeats), str(int(pin))]
    return run_local_processes(WORKER, n, args, timeout)["seconds"]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/scaling")
    parser.add_argument(
        "--particles",
        type=int,
        default=100_000,
        help="particles per process (weak) and in all (strong)",
    )
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--processes", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument(
        "--pin",
        action="store_true",
        help="one core per process (one process alone uses every core of its machine, "
        "so only pinned runs show what more processes add on one machine)",
    )
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    rows = []
    for n in args.processes:
        strong = run_group(n, args.particles, args.frames, args.repeats, args.pin)
        weak = run_group(n, args.particles * n, args.frames, args.repeats, args.pin)
        rows.append({"processes": n, "strong_seconds": strong, "weak_seconds": weak})
    base = rows[0]
    for r in rows:
        r["strong_speedup"] = base["strong_seconds"] / r["strong_seconds"]
        r["weak_efficiency"] = base["weak_seconds"] / r["weak_seconds"]
    report = {
        "what": "sharded_advect, 4 spline flows + a stream, RK4, one CPU device per process",
        "particles": args.particles,
        "frames": args.frames,
        "cores": os.cpu_count(),
        "pinned": args.pin,
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "when": time.strftime("%Y-%m-%d %H:%M:%S"),
        "rows": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scaling_processes.json").write_text(json.dumps(report, indent=2))
    print(f"{'processes':>9} {'strong s':>9} {'speed-up':>9} {'weak s':>9} {'efficiency':>10}")
    for r in rows:
        print(
            f"{r['processes']:>9} {r['strong_seconds']:>9.3f} {r['strong_speedup']:>9.2f} "
            f"{r['weak_seconds']:>9.3f} {r['weak_efficiency']:>10.2f}"
        )
    print(f"{os.cpu_count()} cores; load {load_before} before, {report['load_after']} after")
    return report


if __name__ == "__main__":
    main()
