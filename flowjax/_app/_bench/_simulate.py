"""Benchmark suite `simulate`: the grid fluid solver (Gates 1994, sections 1.2.3, 4.6).

- `taylor_green_<n>_per_step`: the decaying 2D Taylor-Green vortex on a periodic `n^2`
  grid (`nu = 0.05`, to `t = 1`), one step of flowjax's solver (MacCormack,
  Crank-Nicolson, `time_order=2`, spectral projection, float32) at its default step
  `dt = 2 / n` against one step of jax-cfd 0.2.1's `semi_implicit_navier_stokes` at its
  stable step. The two steps reach different accuracy (the notes give both errors).
- `taylor_green_<n>_equal_accuracy`: the goal's comparison. jax-cfd's step is explicit
  (forward Euler, explicit van Leer advection and explicit diffusion), so its step is
  bounded by its diffusion limit and its error at `t = 1` is first order in `dt`.
  jax-cfd runs at its stable step (its cheapest run); flowjax runs at a ladder of
  steps (semi-Lagrangian advection and implicit viscosity are stable at any step), and
  the fewest steps whose rms error is at most jax-cfd's are timed. The row is each
  code's wall time to `t = 1` at that matched accuracy, and the ratio jax-cfd / flowjax
  (at least 1 meets the goal at `256^2`). jax-cfd is also run at half (and a quarter
  of) its step to show how far a smaller step takes its error.
- `smoke_64`: one step of the buoyant 3D smoke plume at `64^3` (closed box, MacCormack,
  DCT pressure), against the goal of 100 ms; `smoke_64_semi_lagrangian`, the same with
  first-order semi-Lagrangian advection (no forward traces), for comparison.

jax-cfd is never a flowjax dependency: it is installed on first use into a cache folder
(`pip install --no-deps --target`), and if that fails the rows say so. Timings are
wall-clock minima; on a shared machine the absolute numbers are noisy.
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


def _taylor_green_exact(x, t):
    decay = jnp.exp(-2 * NU * t)
    return (
        jnp.stack([jnp.sin(x[0]) * jnp.cos(x[1]), -jnp.cos(x[0]) * jnp.sin(x[1]), 0.0 * x[0]])
        * decay
    )


class _FlowjaxTaylorGreen:
    """flowjax's solver on the Taylor-Green problem: one compiled loop for every step
    count (the step count and `dt` are traced, so trying many steps compiles once)."""

    def __init__(self, n: int):
        import flowjax

        grid = flowjax.MACGrid([0.0, 0.0], [2 * np.pi, 2 * np.pi], (n, n))
        self.sim = flowjax.Simulation(
            grid,
            flowjax.Boundary.periodic(2),
            viscosity=NU,
            viscosity_scheme="crank-nicolson",
            time_order=2,
        )
        self.state = self.sim.init(_taylor_green_exact)
        self.target = self.sim.sample_faces(_taylor_green_exact, T_END)

        def loop(state, dt, steps):
            return jax.lax.fori_loop(0, steps, lambda i, s: self.sim.step(s, dt), state)

        self.loop = jax.jit(loop)

    def run(self, steps: int):
        """**Returns:** the final state after `steps` steps to `t = 1`."""
        dt = jnp.asarray(T_END / steps, jnp.float32)
        return block(self.loop(self.state, dt, jnp.asarray(steps, jnp.int32)))

    def error(self, state) -> tuple[float, int]:
        diff = np.concatenate(
            [np.ravel(np.asarray(a) - np.asarray(b)) for a, b in zip(state.velocity, self.target)]
        )
        return float(np.sqrt(np.mean(diff**2))), int(state.status)

    def seconds(self, steps: int, repeats: int) -> float:
        return best_time(lambda: self.run(steps), repeats=repeats)


class _JaxCfdTaylorGreen:
    """jax-cfd's `semi_implicit_navier_stokes` on the same problem (its own validation
    problem, the same grid, viscosity and exact solution)."""

    def __init__(self, n: int):
        from jax_cfd.base import advection, diffusion, validation_problems

        self.problem = validation_problems.TaylorGreen((n, n), viscosity=NU)
        grid = self.problem.grid
        # The smaller of jax-cfd's advective limit and half its explicit-diffusion limit
        # (its stable_time_step raises when the latter is the smaller one; at the limit
        # itself the Taylor-Green run slowly goes unstable, NaN by t = 1).
        dt = min(
            float(advection.stable_time_step(1.0, 0.5, grid)),
            0.5 * float(diffusion.stable_time_step(NU, grid)),
        )
        self.stable_steps = int(np.ceil(T_END / dt))
        self._runs = {}

    def _compiled(self, steps: int):
        from jax_cfd.base import equations, funcutils

        if steps not in self._runs:
            step = equations.semi_implicit_navier_stokes(
                density=1.0, viscosity=NU, dt=T_END / steps, grid=self.problem.grid
            )
            self._runs[steps] = jax.jit(funcutils.repeated(step, steps))
        return self._runs[steps]

    def run(self, steps: int):
        return block(self._compiled(steps)(self.problem.velocity(0.0)))

    def error(self, v) -> float:
        exact = self.problem.velocity(T_END)
        diff = np.concatenate(
            [
                np.ravel(np.asarray(a.array.data) - np.asarray(b.array.data))
                for a, b in zip(v, exact)
            ]
        )
        return float(np.sqrt(np.mean(diff**2)))

    def seconds(self, steps: int, repeats: int) -> float:
        return best_time(lambda: self.run(steps), repeats=repeats)


def _taylor_green_rows(cfd, n: int, quick: bool) -> list[dict]:
    """The per-step and the equal-accuracy comparison on the `n^2` Taylor-Green vortex.

    - Per step, each code at its own default step: flowjax `dt = 2 / n` (CFL about 0.6),
      jax-cfd at its stable step.
    - Equal accuracy: jax-cfd runs at its stable step (its cheapest run) with rms error
      `e_c` at `t = 1`. flowjax runs at `n/2, n/4, ...` steps to `t = 1` (its
      semi-Lagrangian advection and implicit viscosity are stable at any step), and the
      cheapest run whose error is at most `e_c` is timed. The row is the wall time to
      `t = 1` (seconds per unit simulated time) of each, and the ratio jax-cfd / flowjax.
      jax-cfd is also run at half (and a quarter of) its step, to show whether a smaller
      step brings it to flowjax's default error (it does not if its error is spatial).
    """
    repeats = 2 if quick else 3
    start = time.perf_counter()
    ours = _FlowjaxTaylorGreen(n)
    default_steps = n // 2
    ladder = {}
    # Steps to t = 1 in ratios of sqrt(2), fewer and fewer, until the CFL number passes
    # the solver's `max_cfl` (flagged in the status).
    for k in range(12):
        steps = int(round(default_steps * 2 ** (-k / 2)))
        if steps < 2:
            break
        if steps in ladder:
            continue
        ladder[steps] = ours.error(ours.run(steps))
        if ladder[steps][1] != 0:
            break
    err_f, _ = ladder[default_steps]
    sec_f = ours.seconds(default_steps, repeats)
    notes = (
        f"flowjax (MacCormack, Crank-Nicolson, time_order=2, spectral projection, float32) "
        f"dt={T_END / default_steps:.4g}, rms error {err_f:.2e} at t=1"
    )
    name = f"taylor_green_{n}"
    if cfd is None:
        return [row(SUITE, name, 1e3 * sec_f / default_steps, "ms/step", notes=notes)]
    try:
        theirs = _JaxCfdTaylorGreen(n)
        steps_c = theirs.stable_steps
        err_c = theirs.error(theirs.run(steps_c))
        sec_c = theirs.seconds(steps_c, repeats)
        finer = {}
        for k in (2,) if quick else (2, 4):
            finer[k] = theirs.error(theirs.run(k * steps_c))
    except Exception as e:  # jax-cfd broken under this JAX: report, do not crash
        notes += f"; jax-cfd failed: {e!r}"
        return [row(SUITE, name, 1e3 * sec_f / default_steps, "ms/step", notes=notes)]
    cfd_notes = (
        f"jax-cfd 0.2.1 semi_implicit_navier_stokes (forward Euler; explicit van Leer "
        f"advection and explicit diffusion, so its step is limited by nu dt / h^2; FFT "
        f"pressure solve) dt={T_END / steps_c:.4g} (half its explicit-diffusion limit), "
        f"rms error {err_c:.2e}"
    )
    per_step = row(
        SUITE,
        f"{name}_per_step",
        1e3 * sec_f / default_steps,
        "ms/step",
        baseline="jax-cfd step",
        baseline_value=1e3 * sec_c / steps_c,
        ratio=(sec_c / steps_c) / (sec_f / default_steps),
        notes=f"each at its own default step, different accuracy: {notes}; {cfd_notes}",
    )
    # The cheapest flowjax run at least as accurate as jax-cfd's.
    matched = [k for k, (e, status) in ladder.items() if e <= err_c and status == 0]
    ladder_text = ", ".join(
        f"{k} steps {e:.2e}" + ("" if status == 0 else f" (status {status})")
        for k, (e, status) in ladder.items()
    )
    finer_text = ", ".join(f"dt/{k} {e:.2e}" for k, e in finer.items())
    reach = "reaches" if min(finer.values()) <= err_f else "does not reach"
    # jax-cfd's observed order in dt, and the steps it would need for flowjax's error.
    k_max = max(finer)
    order = np.log(err_c / finer[k_max]) / np.log(k_max)
    need = ""
    if order > 0.3 and err_c > err_f:
        need = (
            f"; its observed order in dt is {order:.2f}, so reaching {err_f:.2e} would take "
            f"about {steps_c * (err_c / err_f) ** (1 / order):.3g} steps"
        )
    common = (
        f"flowjax errors to t=1 by step count: {ladder_text}; {cfd_notes}; jax-cfd at a "
        f"smaller step: {finer_text} ({reach} flowjax's default error {err_f:.2e}{need})"
    )
    if not matched:
        equal = row(
            SUITE, f"{name}_equal_accuracy", float("nan"), "s per unit time",
            baseline="jax-cfd to t=1", baseline_value=sec_c,
            goal="flowjax at least as fast as jax-cfd at equal accuracy",
            met=False if n == 256 else None,
            notes=f"no flowjax run in the ladder reached jax-cfd's error; {common}",
        )  # fmt: skip
        return [per_step, equal]
    steps_m = min(matched)
    sec_m = sec_f if steps_m == default_steps else ours.seconds(steps_m, repeats)
    equal = row(
        SUITE,
        f"{name}_equal_accuracy",
        sec_m / T_END,
        "s per unit time",
        baseline="jax-cfd to t=1",
        baseline_value=sec_c / T_END,
        ratio=sec_c / sec_m,
        goal="flowjax at least as fast as jax-cfd at equal accuracy" if n == 256 else None,
        met=(sec_c >= sec_m) if n == 256 else None,
        notes=(
            f"wall time to t=1 at matched error: flowjax at {steps_m} steps "
            f"(dt={T_END / steps_m:.4g}, the fewest steps with error <= jax-cfd's), rms error "
            f"{ladder[steps_m][0]:.2e}, {1e3 * sec_m / steps_m:.3g} ms/step; jax-cfd at "
            f"{steps_c} steps, rms error {err_c:.2e}, {1e3 * sec_c / steps_c:.3g} ms/step; "
            f"{common}; {time.perf_counter() - start:.0f} s with compilation"
        ),
    )
    return [per_step, equal]


def _smoke_steps(n: int, repeats: int) -> dict[str, float]:
    """Seconds per step of the buoyant plume at `n^3`, MacCormack and semi-Lagrangian
    advection, timed interleaved (A, B, A, B, best of each)."""
    import flowjax

    grid = flowjax.MACGrid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], (n, n, n))
    steps, states = {}, {}
    for method in ("maccormack", "semi-lagrangian"):
        sim = flowjax.Simulation(
            grid,
            flowjax.Boundary.closed(3, "free-slip"),
            sources=flowjax.SmokeSource(
                flowjax.Sphere(jnp.array([0.5, 0.5, 0.12]), 0.07), density=2.0, temperature=6.0
            ),
            buoyancy=flowjax.Buoyancy(alpha=0.2, beta=1.0),
            advection=method,
        )
        step = jax.jit(lambda s, sim=sim: sim.step(s, 1.0 / 30.0))
        state = sim.init()
        for _ in range(10):  # a plume under way, not a fluid at rest
            state = step(state)
        steps[method], states[method] = step, block(state)
    best = {m: float("inf") for m in steps}
    for _ in range(repeats):
        for m, step in steps.items():
            best[m] = min(best[m], best_time(lambda: block(step(states[m])), repeats=2))
    return best


def run(*, quick: bool = False) -> list[dict]:
    rows = []
    cfd, note = load_jax_cfd()
    # A quick run (a smoke test of the suite) at a quarter of the sizes.
    for n in (32, 64) if quick else (128, 256):
        new = _taylor_green_rows(cfd, n, quick)
        if cfd is None:
            new[0]["notes"] += "; " + note
        rows.extend(new)
    n3 = 16 if quick else 64
    smoke = _smoke_steps(n3, 2 if quick else 3)
    seconds = smoke["maccormack"]
    goal = n3 == 64
    rows.append(
        row(
            SUITE,
            f"smoke_{n3}",
            1e3 * seconds,
            "ms/step",
            goal="<= 100 ms per step at 64^3" if goal else None,
            met=(seconds <= 0.1) if goal else None,
            notes="3D buoyant smoke in a closed free-slip box, MacCormack (default), DCT "
            "pressure, dt=1/30, float32",
        )
    )
    rows.append(
        row(
            SUITE,
            f"smoke_{n3}_semi_lagrangian",
            1e3 * smoke["semi-lagrangian"],
            "ms/step",
            notes="the same plume with first-order semi-Lagrangian advection (no forward "
            "traces, about half the gathers); not the goal's configuration",
        )
    )
    return rows
