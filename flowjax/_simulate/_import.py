"""Stored runs on disk: `flowjax.save_simulation` and `flowjax.load_simulation`.

The `.npz` layout (documented in docs/simulation-format.md), format version 1:

- `format_version`: integer scalar, `1`;
- `staggering`: string, `"mac"` (velocity components on the cell faces) or `"nodes"`;
- `lower`, `upper`: shape `(dim,)`, the box (`dim` 2 or 3; 3 for `"nodes"`);
- `cells`: integer shape `(dim,)`, cells per axis (`nodes - 1` for `"nodes"`);
- `times`: shape `(frames,)`, strictly increasing frame times;
- `"mac"`: `velocity_x`, `velocity_y` (and `velocity_z` in 3D), array `d` of shape
  `(frames, *cells)` with axis `d` one longer; `"nodes"`: `velocity`, shape
  `(frames, nx, ny, nz, 3)` (as the `imported` scene primitive's lattices);
- optional strings `length_unit` (default `"m"`), `time_unit` (`"s"`), `outside`
  (`"clamp"`), `time_interpolation` (`"linear"`), `method` (`"linear"`).

Files are read with `allow_pickle=False`. I/O only: the numerics live in `_field.py`.
"""

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._files._npz import read_npz
from ._field import METHODS, OUTSIDE_MODES, STAGGERINGS, TIME_INTERPOLATIONS, SimulatedField

FORMAT_VERSION = 1
_COMPONENT_KEYS = ("velocity_x", "velocity_y", "velocity_z")
_STRING_KEYS = {
    "staggering": STAGGERINGS,
    "outside": OUTSIDE_MODES,
    "time_interpolation": TIME_INTERPOLATIONS,
    "method": METHODS,
    "length_unit": None,
    "time_unit": None,
}
_DEFAULTS = {
    "outside": "clamp",
    "time_interpolation": "linear",
    "method": "linear",
    "length_unit": "m",
    "time_unit": "s",
}
KEYS = (
    "format_version",
    "staggering",
    "lower",
    "upper",
    "cells",
    "times",
    "velocity",
    *_COMPONENT_KEYS,
    *_DEFAULTS,
)
_REQUIRED = ("format_version", "staggering", "lower", "upper", "cells", "times")


@dataclass(frozen=True)
class StoredRun:
    """The checked contents of a simulation file (NumPy arrays and strings)."""

    staggering: str
    lower: np.ndarray
    upper: np.ndarray
    cells: tuple[int, ...]
    times: np.ndarray
    components: tuple[np.ndarray, ...]
    options: dict[str, str]


def _read_arrays(path: Path) -> tuple[dict[str, np.ndarray] | None, list[str]]:
    return read_npz(path, KEYS, f"the keys of the flowjax simulation layout: {', '.join(KEYS)}")


def _string(arrays, key: str, name: str, problems: list[str]) -> str | None:
    a = arrays[key]
    if a.shape != () or a.dtype.kind not in "US":
        problems.append(f"{name}:{key}: must be a string (a 0-d str array), got {_describe(a)}")
        return None
    value = str(a.item().decode() if a.dtype.kind == "S" else a.item())
    choices = _STRING_KEYS[key]
    if choices is not None and value not in choices:
        problems.append(f"{name}:{key}: must be one of {', '.join(choices)}, got {value!r}")
        return None
    return value


def _describe(a: np.ndarray) -> str:
    return f"dtype {a.dtype} and shape {a.shape}"


def _numeric(a: np.ndarray, floating: bool) -> bool:
    if a.dtype.kind == "f":
        return True
    return not floating and a.dtype.kind in "iu"


def read_simulation_npz(path: str | Path) -> tuple[StoredRun | None, list[str]]:
    """Read and check a simulation file. Returns `(record or None, problems)`.

    Every problem is a sentence `file:key: what was expected, what was found`; none is
    raised, so the scene reader can report them with the other problems of a scene.
    """
    path = Path(path)
    name = path.name
    arrays, problems = _read_arrays(path)
    if arrays is None:
        return None, problems
    for key in _REQUIRED:
        if key not in arrays and not any(p.startswith(f"{name}:{key}:") for p in problems):
            problems.append(f"{name}:{key}: missing (required)")
    options = dict(_DEFAULTS)
    staggering = None
    for key in _STRING_KEYS:
        if key in arrays:
            value = _string(arrays, key, name, problems)
            if key == "staggering":
                staggering = value
            elif value is not None:
                options[key] = value
    if "format_version" in arrays:
        v = arrays["format_version"]
        if v.shape != () or v.dtype.kind not in "iu":
            problems.append(f"{name}:format_version: must be an integer scalar, got {_describe(v)}")
        elif int(v) != FORMAT_VERSION:
            problems.append(
                f"{name}:format_version: this flowjax reads version {FORMAT_VERSION}, got {int(v)}"
            )
    if problems or staggering is None:
        return None, problems

    lower, upper, cells, times = (arrays[k] for k in ("lower", "upper", "cells", "times"))
    for key, a in (("lower", lower), ("upper", upper), ("times", times)):
        if not _numeric(a, floating=False):
            problems.append(f"{name}:{key}: must be a real numeric array, got {_describe(a)}")
    if cells.dtype.kind not in "iu":
        problems.append(f"{name}:cells: must be an integer array, got {_describe(cells)}")
    if problems:
        return None, problems
    dims = (3,) if staggering == "nodes" else (2, 3)
    if lower.ndim != 1 or lower.shape[0] not in dims:
        want = " or ".join(f"({d},)" for d in dims)
        problems.append(f"{name}:lower: must have shape {want}, got {lower.shape}")
        return None, problems
    dim = lower.shape[0]
    for key, a in (("upper", upper), ("cells", cells)):
        if a.shape != (dim,):
            problems.append(f"{name}:{key}: must have shape ({dim},) like lower, got {a.shape}")
    if times.ndim != 1 or times.shape[0] < 1:
        problems.append(
            f"{name}:times: must have shape (frames,) with frames >= 1, got {times.shape}"
        )
    if problems:
        return None, problems
    lo, hi = lower.astype(float), upper.astype(float)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
        problems.append(
            f"{name}:upper: need finite lower < upper on every axis, got lower {lo.tolist()} "
            f"and upper {hi.tolist()}"
        )
    least = 1 if staggering == "nodes" else 2
    if np.any(cells < least):
        problems.append(
            f"{name}:cells: need at least {least} cells per axis for staggering "
            f"{staggering!r}, got {cells.tolist()}"
        )
    tn = times.astype(float)
    if not np.all(np.isfinite(tn)):
        problems.append(f"{name}:times: holds NaN or inf")
    elif np.any(np.diff(tn) <= 0):
        k = int(np.argmax(np.diff(tn) <= 0))
        problems.append(
            f"{name}:times: must be strictly increasing, got times[{k + 1}] = {tn[k + 1]:g} "
            f"after times[{k}] = {tn[k]:g}"
        )
    if problems:
        return None, problems

    n = tuple(int(c) for c in cells)
    frames = times.shape[0]
    if staggering == "mac":
        keys = _COMPONENT_KEYS[:dim]
        wants = [(frames, *(c + 1 if a == d else c for a, c in enumerate(n))) for d in range(dim)]
        what = "(frames, *cells) with axis {d} one longer"
        extra = [k for k in ("velocity", *_COMPONENT_KEYS[dim:]) if k in arrays]
    else:
        keys = ("velocity",)
        wants = [(frames, *(c + 1 for c in n), 3)]
        what = "(frames, nx, ny, nz, 3) with nodes = cells + 1"
        extra = [k for k in _COMPONENT_KEYS if k in arrays]
    for k in extra:
        problems.append(f"{name}:{k}: not part of a {dim}D {staggering!r} record")
    comps = []
    for d, (key, want) in enumerate(zip(keys, wants)):
        if key not in arrays:
            problems.append(f"{name}:{key}: missing (required for staggering {staggering!r})")
            continue
        a = arrays[key]
        if not _numeric(a, floating=True):
            problems.append(f"{name}:{key}: must be a real floating array, got {_describe(a)}")
        elif a.shape != want:
            problems.append(
                f"{name}:{key}: must have shape {want} ({what.format(d=d)}, from cells "
                f"{list(n)} and {frames} frames), got {a.shape}"
            )
        elif not np.all(np.isfinite(a)):
            idx = np.argwhere(~np.isfinite(a))[0].tolist()
            problems.append(f"{name}:{key}: holds NaN or inf (first at index {idx})")
        else:
            comps.append(a)
    if problems:
        return None, problems
    return StoredRun(staggering, lower, upper, n, times, tuple(comps), options), []


def record_to_field(record: StoredRun, **overrides) -> SimulatedField:
    """Build the field of a checked record; `overrides` replace the file's options."""
    import jax.numpy as jnp

    opts = {**record.options, **{k: v for k, v in overrides.items() if v is not None}}
    common = {
        "outside": opts["outside"],
        "time_interpolation": opts["time_interpolation"],
        "length_unit": opts["length_unit"],
        "time_unit": opts["time_unit"],
    }
    if record.staggering == "nodes":
        from .._grid._lattice import Grid

        vel = record.components[0]
        grid = Grid(record.lower, record.upper, vel.shape[1:4])
        if opts["method"] != "linear":
            raise ValueError(
                f"load_simulation: `method={opts['method']!r}` needs a MAC record; this one "
                "is on nodes."
            )
        return SimulatedField.from_nodes(
            grid, jnp.asarray(record.times), jnp.asarray(vel), **common
        )
    return SimulatedField.from_staggered(
        record.lower,
        record.upper,
        record.times,
        tuple(jnp.asarray(c) for c in record.components),
        method=opts["method"],
        **common,
    )


def load_simulation(
    path: str | Path,
    *,
    outside: str | None = None,
    time_interpolation: str | None = None,
    method: str | None = None,
) -> SimulatedField:
    """Load a stored run from a `.npz` file in the flowjax simulation layout.

    The layout (keys, shapes, staggering and units) is described in the simulation
    format guide. Everything is checked before anything is built; every problem (a
    missing key, a wrong shape or dtype, frame times that do not increase, NaN or inf)
    is reported in one `ValueError` naming the file and the key. Files are read with
    `allow_pickle=False`, so pickled (object) arrays are refused.

    **Arguments:**

    - `path`: the `.npz` file.
    - `outside`, `time_interpolation`, `method`: override the options stored in the
      file (see [`flowjax.SimulatedField`][]); `None` keeps the file's.

    **Returns:** a [`flowjax.SimulatedField`][] with the file's arrays in their own dtype
    (float64 data becomes float32 unless x64 is enabled).

    ```python
    flowjax.save_simulation("run.npz", field)
    same = flowjax.load_simulation("run.npz")
    smooth = flowjax.load_simulation("run.npz", time_interpolation="cubic")
    ```
    """
    record, problems = read_simulation_npz(path)
    if record is None:
        if len(problems) == 1:
            raise ValueError(f"load_simulation: {problems[0]}.")
        body = "\n".join(f"  - {p}" for p in problems)
        raise ValueError(f"load_simulation: {len(problems)} problems in {path}:\n{body}")
    try:
        return record_to_field(
            record, outside=outside, time_interpolation=time_interpolation, method=method
        )
    except ValueError as e:
        raise ValueError(f"load_simulation: {path}: {e}") from e


def save_simulation(path: str | Path, field: SimulatedField) -> None:
    """Write a [`flowjax.SimulatedField`][] to a `.npz` file, atomically.

    The file holds the record's arrays in their own dtype, so
    `load_simulation(path)` gives back the same field, bit for bit, with the same
    options (`outside`, `time_interpolation`, `method`) and units. A `method="curl"`
    field is stored by its faces and rebuilds its potential when loaded. The file is
    written to a temporary name in the same folder and renamed, so no partial file is
    ever left.

    **Arguments:**

    - `path`: the `.npz` file to write.
    - `field`: a [`flowjax.SimulatedField`][] (concrete, not traced inside `jit`).
    """
    from .._files._atomic import atomic_write_bytes
    from .._misc import is_concrete

    if not isinstance(field, SimulatedField):
        raise ValueError(
            f"save_simulation: `field` must be a flowjax.SimulatedField, got "
            f"{type(field).__name__}."
        )
    leaves = (field.lower, field.upper, field.times, *field.components)
    if not all(is_concrete(a) for a in leaves):
        raise ValueError("save_simulation: `field` holds traced values; save it outside `jit`.")
    arrays: dict[str, np.ndarray] = {
        "format_version": np.asarray(FORMAT_VERSION, np.int64),
        "staggering": np.asarray(field.staggering),
        "lower": np.asarray(field.lower),
        "upper": np.asarray(field.upper),
        "cells": np.asarray(field.cells, np.int64),
        "times": np.asarray(field.times),
        "outside": np.asarray(field.outside),
        "time_interpolation": np.asarray(field.time_interpolation),
        "method": np.asarray(field.method),
        "length_unit": np.asarray(field.length_unit),
        "time_unit": np.asarray(field.time_unit),
    }
    if field.staggering == "nodes":
        arrays["velocity"] = np.stack([np.asarray(c) for c in field.components], axis=-1)
    else:
        for key, c in zip(_COMPONENT_KEYS, field.components):
            arrays[key] = np.asarray(c)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
