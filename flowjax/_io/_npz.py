"""Reading velocity lattices from `.npz` files (imported or simulated fields).

The layout (documented in docs/scene-format.md):

- `lower`: shape `(3,)`, the corner of the box with the smallest coordinates;
- `upper`: shape `(3,)`, the opposite corner (`upper > lower`);
- `velocity`: shape `(nx, ny, nz, 3)`, the velocity at node `(i, j, k)`, which sits at
  `lower + (i, j, k) * (upper - lower) / (shape - 1)`; or, with `times`, shape
  `(nt, nx, ny, nz, 3)`, one lattice per time;
- `times` (optional): shape `(nt,)`, strictly increasing (seconds).

Files are read with `allow_pickle=False`: object arrays (pickled data) are refused.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._files._npz import read_npz

KEYS = ("lower", "upper", "velocity", "times")


@dataclass(frozen=True)
class VelocityLattice:
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    times: np.ndarray | None


def read_velocity_npz(path: str | Path) -> tuple[VelocityLattice | None, list[str]]:
    """Read and check a velocity lattice. Returns `(lattice or None, problems)`.

    Every problem is a sentence saying what was expected and what was found; none is
    raised, so the caller can report them with the other problems of a scene.
    """
    path = Path(path)
    arrays, problems = read_npz(path, KEYS, "lower, upper, velocity and optionally times")
    if arrays is None:
        return None, problems
    for key in ("lower", "upper", "velocity"):
        if key not in arrays and not any(p.startswith(f"{path.name}:{key}:") for p in problems):
            problems.append(f"{path.name} has no array {key!r} (required)")
    for key, a in arrays.items():
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            problems.append(f"{path.name}:{key} must be a real numeric array, got dtype {a.dtype}")
    if problems:
        return None, problems
    lower = arrays["lower"].astype(float)
    upper = arrays["upper"].astype(float)
    velocity = arrays["velocity"]
    times = arrays.get("times")
    for key, a in (("lower", lower), ("upper", upper)):
        if a.shape != (3,):
            problems.append(f"{path.name}:{key} must have shape (3,), got {a.shape}")
    if times is not None:
        times = times.astype(float)
        if times.ndim != 1 or times.shape[0] < 1:
            problems.append(f"{path.name}:times must have shape (nt,), got {times.shape}")
        elif np.any(~np.isfinite(times)) or np.any(np.diff(times) <= 0):
            problems.append(f"{path.name}:times must be finite and strictly increasing")
        want = "(nt, nx, ny, nz, 3)"
        ok = velocity.ndim == 5 and velocity.shape[-1] == 3
        ok = ok and times.ndim == 1 and velocity.shape[0] == times.shape[0]
    else:
        want = "(nx, ny, nz, 3)"
        ok = velocity.ndim == 4 and velocity.shape[-1] == 3
    if not ok:
        problems.append(f"{path.name}:velocity must have shape {want}, got {velocity.shape}")
    elif any(n < 2 for n in velocity.shape[-4:-1]):
        problems.append(
            f"{path.name}:velocity needs at least 2 nodes per axis, got {velocity.shape}"
        )
    if problems:
        return None, problems
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(lower < upper)):
        problems.append(
            f"{path.name}: need finite lower < upper on every axis, got lower "
            f"{lower.tolist()} and upper {upper.tolist()}"
        )
    if not np.all(np.isfinite(velocity)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(velocity))[0])
        problems.append(f"{path.name}:velocity holds NaN or inf (first at index {list(idx)})")
    if problems:
        return None, problems
    return VelocityLattice(lower, upper, velocity, times), []


def write_velocity_npz(path: str | Path, lower, upper, velocity, times=None) -> None:
    """Write a velocity lattice in the layout above, atomically."""
    import io

    from .._files._atomic import atomic_write_bytes

    arrays = {
        "lower": np.asarray(lower),
        "upper": np.asarray(upper),
        "velocity": np.asarray(velocity),
    }
    if times is not None:
        arrays["times"] = np.asarray(times)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
