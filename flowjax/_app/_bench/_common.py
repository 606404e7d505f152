"""What every benchmark suite shares: timing, the machine's peak and the row format.

A row is a dict with the keys of `ROW_KEYS` (the `flowjax bench` contract): `value` in
`unit`, `ratio` our speed over the same-run `baseline_value` (> 1: faster), and
`peak_fraction` the achieved FLOP/s over the float32 matrix-product peak measured in
this run. Timings are wall-clock minima over repeats, so a machine shared with other
work gives noisy absolute figures; the ratios to baselines measured in the same run are
the robust ones.
"""

import concurrent.futures
import functools
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..._kernels import _backend

ROW_KEYS = (
    "suite",
    "name",
    "value",
    "unit",
    "baseline",
    "baseline_value",
    "ratio",
    "peak_fraction",
    "goal",
    "met",
    "notes",
)


def row(
    suite: str,
    name: str,
    value: float,
    unit: str,
    *,
    baseline: str | None = None,
    baseline_value: float | None = None,
    ratio: float | None = None,
    peak_fraction: float | None = None,
    goal: str | None = None,
    met: bool | None = None,
    notes: str = "",
) -> dict[str, Any]:
    """One row of the benchmark table (see the module docstring for the keys)."""
    return dict(
        suite=suite,
        name=name,
        value=float(value),
        unit=unit,
        baseline=baseline,
        baseline_value=None if baseline_value is None else float(baseline_value),
        ratio=None if ratio is None else float(ratio),
        peak_fraction=None if peak_fraction is None else float(peak_fraction),
        goal=goal,
        met=None if met is None else bool(met),
        notes=notes,
    )


def block(x: Any) -> Any:
    """Wait for every array in `x` (JAX dispatch is asynchronous)."""
    return jax.block_until_ready(x)


def best_time(fn: Callable[[], Any], repeats: int = 3, min_seconds: float = 0.0) -> float:
    """The fastest of `repeats` wall-clock runs of `fn` (which must block), in seconds;
    more runs while their total is under `min_seconds`."""
    times = []
    total = 0.0
    while len(times) < repeats or total < min_seconds:
        start = time.perf_counter()
        fn()
        dt = time.perf_counter() - start
        times.append(dt)
        total += dt
        if len(times) >= 50:
            break
    return min(times)


# Calls back to back per round and run in the suites that judge a goal in every round
# (the fastest of them is the round's figure).
REPEATS = 3


def interleaved_times(
    runs: dict[str, Callable[[], Any]], rounds: int, repeats: int = 1
) -> dict[str, list[float]]:
    """Wall-clock seconds of each of `runs` (functions that block) in each of `rounds`
    rounds, every one run in turn in each round, so that a shared machine's load
    changing over the run skews no ratio between them. A round's figure of a run is the
    fastest of `repeats` calls back to back (on a shared host one call can take twice
    as long as the next)."""
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(rounds):
        for k, go in runs.items():
            times[k].append(best_time(go, repeats))
    return times


def spread(values: Sequence[float]) -> str:
    """`"min / median / max"` of `values`, three significant digits each."""
    return " / ".join(f"{v:.3g}" for v in (min(values), statistics.median(values), max(values)))


@functools.cache
def peak_flops(n: int = 2048, repeats: int = 5) -> float:
    """The machine's float32 peak, FLOP/s, measured with an `n x n` matrix product (the
    fastest of `repeats`, `2 n^3` FLOPs each). Measured once per process."""
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n)), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    block(f(a))
    return 2.0 * n**3 / best_time(lambda: block(f(a)), repeats)


def peak_fraction(flop_per_second: float) -> float:
    """`flop_per_second` as a fraction of [`peak_flops`][]."""
    return flop_per_second / peak_flops()


def machine() -> dict[str, Any]:
    """What ran the benchmark: backend, device, cores, versions."""
    import os
    import platform

    dev = jax.devices()[0]
    return dict(
        backend=jax.default_backend(),
        device=str(getattr(dev, "device_kind", dev.platform)),
        devices=jax.device_count(),
        cores=os.cpu_count(),
        processor=platform.processor() or platform.machine(),
        jax=jax.__version__,
        load_average=list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        # Whether XLA compiled every program of the run with 16-lane CPU vectors
        # (`flowjax/_kernels/_backend.py`), and the flags it read.
        wide_vectors="process-wide" if _backend._process_wide else "top-level sample only",
        xla_flags=os.environ.get("XLA_FLAGS", ""),
    )


def on_threads(fn: Callable[[np.ndarray], np.ndarray], x: np.ndarray, threads: int = 2):
    """`fn` of `threads` contiguous parts of the points `x` at once, concatenated (NumPy
    releases the GIL in its array loops and matrix products, so the parts run in
    parallel): the multi-threaded form of a NumPy baseline."""
    bounds = np.linspace(0, x.shape[0], threads + 1).astype(int)
    with concurrent.futures.ThreadPoolExecutor(threads) as pool:
        parts = pool.map(lambda i: fn(x[bounds[i] : bounds[i + 1]]), range(threads))
        return np.concatenate(list(parts))


def run_local_processes(
    worker: str, n: int, args: Sequence[str], timeout: float = 600
) -> dict[str, Any]:
    """Run the Python source `worker` in `n` local processes (one for `n = 0`), each
    called as `worker <process id> <n> <port> *args` with a free coordinator port on
    127.0.0.1 and one CPU device, as a `jax.distributed` run over processes; return the
    JSON that process 0 printed on its line starting `RESULT `. Every process is stopped
    at the end; one that failed is named with the tail of its output."""
    import json
    import os
    import socket
    import subprocess
    import sys

    env = dict(os.environ, JAX_PLATFORMS="cpu")
    flags = env.get("XLA_FLAGS", "").split()
    env["XLA_FLAGS"] = " ".join(f for f in flags if "host_platform_device_count" not in f)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", worker, str(i), str(n), port, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        for i in range(max(n, 1))
    ]
    try:
        outs = [p.communicate(timeout=timeout)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for i, (p, out) in enumerate(zip(procs, outs)):
        if p.returncode != 0:
            raise RuntimeError(f"process {i} of {n} exited {p.returncode}:\n{out[-2000:]}")
    line = next(ln for ln in outs[0].splitlines() if ln.startswith("RESULT "))
    return json.loads(line.split(" ", 1)[1])
