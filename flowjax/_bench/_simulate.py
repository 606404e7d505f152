"""Benchmark suite `simulate`: the grid fluid solver (Gates 1994, sections 1.2.3, 4.6).

- `taylor_green_<n>`: the decaying 2D Taylor-Green vortex on a periodic `n^2` grid
  (`nu = 0.05`, to `t = 1`), one step of flowjax's solver (MacCormack, Crank-Nicolson,
  `time_order=2`, float32) against one step of jax-cfd 0.2.1's
  `semi_implicit_navier_stokes` on the same problem, each with its own error against
  the exact solution in the notes. jax-cfd is never a flowjax dependency: it is
  installed on first use into a cache folder (`pip install --no-deps --target`), and if
  that fails the row says so. jax-cfd's explicit diffusion needs a smaller step; each
  code runs at the step its stability allows (the notes give both), and the ratio is
  per step.
- `smoke_64`: one step of the buoyant 3D smoke plume at `64^3` (closed box, MacCormack,
  DCT pressure), against the goal of 100 ms.

Timings are wall-clock minima; on a shared machine the absolute numbers are noisy.
"""

import importlib
import os
import pathlib
import subprocess
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._common import best_time, block, row

SUITE = "simulate"
NU = 0.05
T_END = 1.0
JAX_CFD = "jax-cfd==0.2.1"


def _cache_dir() -> pathlib.Path:
    root = os.environ.get("XDG_CACHE_HOME", str(pathlib.Path.home() / ".cache"))
    return pathlib.Path(root) / "flowjax-bench" / "jax-cfd-0.2.1"


def load_jax_cfd() -> tuple[Any, str]:
    """Import jax-cfd from the benchmark's cache folder, installing it there first.

    **Returns:** the `jax_cfd.base` module (or `None`) and a note.
    """
    target = _cache_dir()
    if not (target / "jax_cfd").exists():
        cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target",
               str(target), JAX_CFD, "tree-math"]  # fmt: skip
        try:
            subprocess.run(cmd, check=True, capture_output=True, timeout=600)
        except (subprocess.SubprocessError, OSError) as e:
            return None, f"could not install {JAX_CFD}: {e}"
    if str(target) not in sys.path:
        sys.path.insert(0, str(target))
    try:
        base = importlib.import_module("jax_cfd.base")
        importlib.import_module("jax_cfd.base.validation_problems")
    except Exception as e:  # any import-time incompatibility with this JAX
        return None, f"{JAX_CFD} does not import with jax {jax.__version__}: {e}"
    return base, f"{JAX_CFD} from {target}"


def _flowjax_taylor_green(n: int):
    import flowjax

    grid = flowjax.MACGrid([0.0, 0.0], [2 * np.pi, 2 * np.pi], (n, n))
    sim = flowjax.Simulation(
        grid,
        flowjax.Boundary.periodic(2),
        viscosity=NU,
        viscosity_scheme="crank-nicolson",
        time_order=2,
    )

    def exact(x, t):
        decay = jnp.exp(-2 * NU * t)
        return (
            jnp.stack([jnp.sin(x[0]) * jnp.cos(x[1]), -jnp.cos(x[0]) * jnp.sin(x[1]), 0.0 * x[0]])
            * decay
        )

    steps = n // 2
    dt = T_END / steps
    state = sim.init(exact)
    run = jax.jit(lambda s: flowjax.simulate(sim, s, n_frames=steps, dt=dt, checkpoint=False))
    record = block(run(state))
    seconds = best_time(lambda: block(run(state)), repeats=3)
    target = sim.sample_faces(exact, T_END)
    diff = np.concatenate(
        [np.ravel(np.asarray(a) - np.asarray(b)) for a, b in zip(record.state.velocity, target)]
    )
    return seconds / steps, float(np.sqrt(np.mean(diff**2))), dt


def _jax_cfd_taylor_green(cfd, n: int):
    from jax_cfd.base import equations, funcutils, validation_problems

    problem = validation_problems.TaylorGreen((n, n), viscosity=NU)
    grid = problem.grid
    # The smaller of jax-cfd's advective limit and half its explicit-diffusion limit (its
    # stable_time_step raises when the latter is the smaller one; at the limit itself the
    # Taylor-Green run slowly goes unstable, NaN by t = 1).
    from jax_cfd.base import advection, diffusion

    dt = min(
        float(advection.stable_time_step(1.0, 0.5, grid)),
        0.5 * float(diffusion.stable_time_step(NU, grid)),
    )
    steps = int(np.ceil(T_END / dt))
    dt = T_END / steps
    step = equations.semi_implicit_navier_stokes(density=1.0, viscosity=NU, dt=dt, grid=grid)
    run = jax.jit(funcutils.repeated(step, steps))
    v0 = problem.velocity(0.0)
    v = block(run(v0))
    seconds = best_time(lambda: block(run(v0)), repeats=3)
    exact = problem.velocity(T_END)
    diff = np.concatenate(
        [np.ravel(np.asarray(a.array.data) - np.asarray(b.array.data)) for a, b in zip(v, exact)]
    )
    return seconds / steps, float(np.sqrt(np.mean(diff**2))), dt


def _smoke_step(n: int):
    import flowjax

    grid = flowjax.MACGrid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], (n, n, n))
    sim = flowjax.Simulation(
        grid,
        flowjax.Boundary.closed(3, "free-slip"),
        sources=flowjax.SmokeSource(
            flowjax.Sphere(jnp.array([0.5, 0.5, 0.12]), 0.07), density=2.0, temperature=6.0
        ),
        buoyancy=flowjax.Buoyancy(alpha=0.2, beta=1.0),
    )
    step = jax.jit(lambda s: sim.step(s, 1.0 / 30.0))
    state = sim.init()
    for _ in range(10):  # a plume under way, not a fluid at rest
        state = step(state)
    block(state)
    return best_time(lambda: block(step(state)), repeats=5)


def run(*, quick: bool = False) -> list[dict]:
    rows = []
    cfd, note = load_jax_cfd()
    for n in (64, 128) if quick else (128, 256):
        start = time.perf_counter()
        ours, err, dt = _flowjax_taylor_green(n)
        notes = f"flowjax dt={dt:.4g}, rms error {err:.2e} at t=1"
        if cfd is None:
            rows.append(
                row(SUITE, f"taylor_green_{n}", 1e3 * ours, "ms/step", notes=notes + "; " + note)
            )
            continue
        try:
            theirs, err_c, dt_c = _jax_cfd_taylor_green(cfd, n)
        except Exception as e:  # jax-cfd broken under this JAX: report, do not crash
            rows.append(row(SUITE, f"taylor_green_{n}", 1e3 * ours, "ms/step",
                            notes=f"{notes}; jax-cfd failed: {e!r}"))  # fmt: skip
            continue
        notes += (
            f"; jax-cfd dt={dt_c:.4g} (half its explicit-diffusion limit), rms error {err_c:.2e}; "
            f"time to t=1: flowjax {ours * T_END / dt:.3g} s, jax-cfd {theirs * T_END / dt_c:.3g} s"
            f"; {time.perf_counter() - start:.0f} s with compilation"
        )
        rows.append(
            row(
                SUITE,
                f"taylor_green_{n}",
                1e3 * ours,
                "ms/step",
                baseline="jax-cfd step",
                baseline_value=1e3 * theirs,
                ratio=theirs / ours,
                notes=notes,
            )  # fmt: skip
        )
    n3 = 32 if quick else 64
    seconds = _smoke_step(n3)
    rows.append(
        row(
            SUITE,
            f"smoke_{n3}",
            1e3 * seconds,
            "ms/step",
            goal="<= 100 ms per step at 64^3",
            met=(seconds <= 0.1) if n3 == 64 else None,
            notes="3D buoyant smoke, MacCormack, DCT pressure, dt=1/30",
        )  # fmt: skip
    )
    return rows
