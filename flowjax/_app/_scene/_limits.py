"""Limits on what a scene file may ask for, checked before anything is allocated.

A scene is text, and the sizes in it (frames, particle counts, capacities, image sizes)
decide how much memory `flowjax fit` and `flowjax render` will need. Two checks keep
`flowjax check` honest, so that whatever it accepts, `fit` and `render` can run:

- every size has a documented maximum ([`LIMITS`][]), and every integer must fit in 64
  bits (random seeds in 32), checked by the reader of that key;
- after reading, [`check_memory`][] estimates the memory each part of the work needs
  (the fit's trajectories and derivatives, the render's particle history and images,
  the turbulence population over time) and refuses a scene that needs more than this
  machine can give, naming the key that drives it.

The estimates count the arrays flowjax keeps (float32, 4 bytes) times a small factor for
the copies and temporaries of the computation; they are upper bounds of the right order,
not exact figures.
"""

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

MAX_DEPTH = 32
"""The deepest nesting of arrays and tables a scene file may have."""

INT64_MAX = 2**63 - 1
SEED_MAX = 2**32 - 1
FLOAT32_MAX = 3.4028234663852886e38

# The largest value each size key may take (docs/scene-format.md, "Limits").
LIMITS = {
    "time.n_steps": 1_000_000,
    "output.frames": 1_000_000,
    "solver.max_steps": 1_000_000,
    "seeds.count": 1_000_000,
    "path.samples": 1_000_000,
    "coverage_samples": 1_000_000,
    "output.capacity": 10_000_000,
    "turbulence.capacity": 1_000_000,
    "spline_flow.order": 64,
    "output.dpi": 1200,
    "camera.size": 16_384,
    "plane.resolution": 16_384,
    "grid.shape": 2048,
    "kinetic_energy.shape": 1024,
    "kinetic_energy.points": 10_000_000,
    "emitters.rate": 1e9,
}

_F32 = 4  # bytes of one float32
_FIGURE_INCHES = (6.4, 4.8)  # matplotlib's default figure, used by the plots and frames


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def memory_budget() -> tuple[float, str]:
    """The bytes a scene may plan to use, and how that figure was found.

    `FLOWJAX_MEMORY_BUDGET` (in GiB) sets it; otherwise 80% of the machine's physical
    memory, or of the process's cgroup limit where that is smaller.
    """
    env = os.environ.get("FLOWJAX_MEMORY_BUDGET")
    if env:
        try:
            value = float(env)
        except ValueError:
            value = math.nan
        if math.isfinite(value) and value > 0:
            return value * 2**30, f"FLOWJAX_MEMORY_BUDGET = {env} GiB"
    try:
        total = float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        total = 16.0 * 2**30
    where = "of this machine's"
    try:
        text = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if text.isdigit() and int(text) < total:
            total, where = float(text), "of this process's cgroup limit of"
    except OSError:
        pass
    return 0.8 * total, f"80% {where} {_gib(total)}"


@dataclass(frozen=True)
class Demand:
    """One part of the work a scene asks for: its key, what it is, and its bytes."""

    key: str
    what: str
    bytes: float


def scene_demands(
    *,
    n_steps: int,
    fitted_scalars: int,
    target_seeds: Sequence[tuple[str, int]],
    regularizer_points: Sequence[tuple[str, int]],
    turbulence: Sequence[tuple[str, int]],
    frames: int,
    capacity: int,
    emitters: bool,
    dpi: int,
    plots: bool,
    camera: tuple[int, int] | None,
    images: bool,
    velocity_points: int,
) -> list[Demand]:
    """The memory the parts of a scene's work need (see the module's docstring)."""
    out = []
    seeds = sum(n for _, n in target_seeds)
    if fitted_scalars and seeds:
        # Trajectories with one tangent per fitted scalar (forward mode), or their
        # checkpoints and cotangents (reverse mode): both of this order.
        b = _F32 * (n_steps + 1) * seeds * 3 * (fitted_scalars + 4)
        key = max(target_seeds, key=lambda kv: kv[1])[0]
        what = f"the fit ({n_steps + 1} frames x {seeds} seeds x {fitted_scalars} fitted values)"
        out.append(Demand(key, what, b))
    for key, n in regularizer_points:
        if fitted_scalars:
            b = _F32 * n * 3 * (fitted_scalars + 4)
            out.append(Demand(key, f"the kinetic-energy regularizer ({n} points)", b))
    for key, cap in turbulence:
        # The vortex population at every frame: about 16 floats per vortex slot.
        b = _F32 * (n_steps + 1) * cap * 16
        out.append(Demand(key, f"the turbulence ({cap} vortices x {n_steps + 1} frames)", b))
    particles = seeds + (capacity if emitters else 0)
    if particles:
        # Positions, velocities, ages, ids and flags of every particle at every frame.
        b = _F32 * (frames + 1) * particles * 12
        key = "output.capacity" if emitters and capacity > seeds else "output.frames"
        out.append(Demand(key, f"the render's particles ({frames + 1} frames x {particles})", b))
    if plots:
        w, h = (_FIGURE_INCHES[0] * dpi, _FIGURE_INCHES[1] * dpi)
        # An RGBA canvas and the copies made when it is written.
        out.append(Demand("output.dpi", f"a plot at dpi {dpi}", 4 * w * h * 4))
    if images and camera is not None:
        w, h = camera
        # Colour, alpha, depth and the splatting buffers, float32.
        out.append(Demand("output.camera", f"a {w} x {h} render", _F32 * w * h * 24))
    if velocity_points:
        out.append(
            Demand(
                "output.velocity",
                f"the velocity output ({velocity_points} points)",
                _F32 * velocity_points * 3 * 8,
            )
        )
    return out


def check_memory(r, demands: Sequence[Demand]) -> None:
    """Record a problem on the reader `r` for each demand past the budget, and one for
    the whole when only the sum is."""
    budget, how = memory_budget()
    over = [d for d in demands if d.bytes > budget]
    for d in over:
        r.problem(
            d.key,
            f"{d.what} needs about {_gib(d.bytes)}, more than the {_gib(budget)} flowjax may "
            f"use here ({how}); make it smaller",
        )
    total = sum(d.bytes for d in demands)
    if not over and total > budget:
        big = max(demands, key=lambda d: d.bytes)
        r.problem(
            big.key,
            f"the scene needs about {_gib(total)} in all ({big.what}: {_gib(big.bytes)}), "
            f"more than the {_gib(budget)} flowjax may use here ({how}); make it smaller",
        )


def too_deep(doc: object, limit: int = MAX_DEPTH) -> str | None:
    """The key path of the first value nested deeper than `limit`, or `None`."""
    stack: list[tuple[object, str, int]] = [(doc, "", 0)]
    while stack:
        value, path, depth = stack.pop()
        if depth > limit:
            return path or "(top)"
        if isinstance(value, dict):
            for k, v in value.items():
                if isinstance(v, dict | list):
                    stack.append((v, f"{path}.{k}" if path else str(k), depth + 1))
        elif isinstance(value, list):
            for i, v in enumerate(value):
                if isinstance(v, dict | list):
                    stack.append((v, f"{path}[{i}]", depth + 1))
    return None
