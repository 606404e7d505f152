"""Particle caches (`.npz`, versioned) and PLY point-cloud sequences: particle output for
other programs. The layout of a cache is documented in `docs/particle-cache.md`."""

import io
import json
import os
from pathlib import Path
from typing import Any

import equinox as eqx
import numpy as np
from jaxtyping import Bool, Float, Int

from .._files._atomic import atomic_write_bytes
from .._misc import check_start_frame, renamed_keywords

CACHE_FORMAT = "flowjax-particle-cache"
CACHE_VERSION = 1


class ParticleCache(eqx.Module):
    """Particles frame by frame, as [`flowjax.io.load_particle_cache`][] reads them.

    Rows are particle slots: row `i` of every frame is the same slot, and `ids` says
    which particle sits in it (emitters reuse the slots of expired particles).

    **Fields:**

    - `positions`: shape `(T, N, 3)`, scene units.
    - `velocities`: shape `(T, N, 3)`, scene units per second.
    - `ids`: shape `(T, N)`, int64 particle ids (`-1`: slot never used).
    - `alive`: shape `(T, N)`, bool; rows where false hold no particle at that frame.
    - `ages`: shape `(T, N)`, seconds since release.
    - `times`: shape `(T,)`, the frame times in seconds.
    - `fps`: frames per second (`1 / dt`).
    - `version`: the format version of the file.

    ```python
    cache = flowjax.io.load_particle_cache("particles.npz")
    cache.positions.shape  # (T, N, 3)
    ```
    """

    positions: Float[np.ndarray, "T N 3"]
    velocities: Float[np.ndarray, "T N 3"]
    ids: Int[np.ndarray, "T N"]
    alive: Bool[np.ndarray, "T N"]
    ages: Float[np.ndarray, "T N"]
    times: Float[np.ndarray, " T"]
    fps: float = eqx.field(static=True)
    version: int = eqx.field(static=True, default=CACHE_VERSION)

    @property
    def num_frames(self) -> int:
        """`T`."""
        return self.positions.shape[0]

    def frame(self, k: int) -> dict[str, np.ndarray]:
        """The live particles of frame `k`: `positions`, `velocities`, `ids`, `ages`."""
        sel = self.alive[k]
        return {
            "positions": self.positions[k][sel],
            "velocities": self.velocities[k][sel],
            "ids": self.ids[k][sel],
            "ages": self.ages[k][sel],
        }


def _as(owner: str, name: str, value, shape: tuple, dtype) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != shape:
        raise ValueError(f"{owner}: `{name}` must have shape {shape}, got {arr.shape}.")
    return np.ascontiguousarray(arr.astype(dtype))


def write_particle_cache(
    path: str | os.PathLike,
    positions: Any,
    times: Any,
    *,
    velocities: Any = None,
    ids: Any = None,
    alive: Any = None,
    ages: Any = None,
) -> Path:
    """Write a particle cache: one `.npz` holding every frame, atomically.

    **Arguments:**

    - `path`: the `.npz` file.
    - `positions`: shape `(T, N, 3)`.
    - `times`: shape `(T,)`, evenly spaced frame times.
    - `velocities`: shape `(T, N, 3)` (default zeros).
    - `ids`: shape `(T, N)` or `(N,)` (default the slot number).
    - `alive`: shape `(T, N)` (default all true).
    - `ages`: shape `(T, N)` (default `times - times[0]`).

    **Returns:** `path`, as a `Path`. Read it with [`flowjax.io.load_particle_cache`][] or
    with plain NumPy (`np.load(path)`; the layout is in the particle cache guide).

    ```python
    frames = flowjax.simulate_particles(field, emitter, key, 0.0, 1 / 24, 48, 1000)
    times = 1 / 24 * jnp.arange(49)
    flowjax.io.write_particle_cache("particles.npz", frames.positions, times,
                                 ids=frames.ids, alive=frames.alive, ages=frames.ages)
    ```
    """
    owner = "write_particle_cache"
    pos = np.asarray(positions, dtype=np.float32)
    if pos.ndim != 3 or pos.shape[-1] != 3:
        raise ValueError(f"{owner}: `positions` must have shape (T, N, 3), got {pos.shape}.")
    T, N = pos.shape[:2]
    t = _as(owner, "times", times, (T,), np.float64)
    if T > 1 and not np.all(np.diff(t) > 0):
        raise ValueError(f"{owner}: `times` must be strictly increasing.")
    vel = (
        np.zeros_like(pos)
        if velocities is None
        else _as(owner, "velocities", velocities, (T, N, 3), np.float32)
    )
    if ids is None:
        pid = np.broadcast_to(np.arange(N, dtype=np.int64), (T, N))
    else:
        pid = np.asarray(ids, np.int64)
        pid = np.broadcast_to(pid, (T, N)) if pid.shape == (N,) else pid
    pid = _as(owner, "ids", pid, (T, N), np.int64)
    live = np.ones((T, N), bool) if alive is None else _as(owner, "alive", alive, (T, N), bool)
    age = (
        np.broadcast_to((t - t[0])[:, None], (T, N)).astype(np.float32)
        if ages is None
        else _as(owner, "ages", ages, (T, N), np.float32)
    )
    if not np.all(np.isfinite(pos[live])) or not np.all(np.isfinite(vel[live])):
        raise ValueError(f"{owner}: live particles have NaN or inf positions or velocities.")
    fps = 1.0 / float(np.mean(np.diff(t))) if T > 1 else 0.0
    meta = {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        "fps": fps,
        "frames": T,
        "particles": N,
    }
    buf = io.BytesIO()
    np.savez(
        buf,
        positions=pos,
        velocities=vel,
        ids=pid,
        alive=live,
        ages=age,
        times=t,
        meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
    )
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def load_particle_cache(path: str | os.PathLike) -> ParticleCache:
    """Read a particle cache written by `flowjax render` (`[output] render = ["cache"]`)
    or [`flowjax.io.write_particle_cache`][].

    The file is read with `allow_pickle=False`; a file of another format or a newer
    version is refused with a `ValueError` naming it.

    **Arguments:**

    - `path`: the `.npz` file.

    **Returns:** a [`flowjax.io.ParticleCache`][].

    ```python
    cache = flowjax.io.load_particle_cache("out/render/particles.npz")
    live = cache.frame(10)  # dict of positions, velocities, ids, ages
    ```
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta.get("format") != CACHE_FORMAT:
                raise ValueError(f"{path} is not a flowjax particle cache.")
            if meta.get("version") != CACHE_VERSION:
                raise ValueError(
                    f"particle cache {path}: version {meta.get('version')} is not the version "
                    f"this flowjax reads ({CACHE_VERSION})."
                )
            arrays = {k: z[k] for k in ("positions", "velocities", "ids", "alive", "ages", "times")}
    except (OSError, KeyError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"particle cache {path} cannot be read: {e}") from e
    return ParticleCache(**arrays, fps=float(meta["fps"]), version=int(meta["version"]))


def encode_point_cloud_ply(
    positions: np.ndarray, velocities: np.ndarray | None = None, ids: np.ndarray | None = None
) -> bytes:
    """A binary little-endian PLY with only vertices, in flowjax's axes (Z up, said in a
    `comment` line): `x y z` (float), optional `vx vy vz` (float), and the ids twice, as
    `id` and `particle_id` (int): Blender 4.2's importer drops a property named `id` (a
    name its meshes reserve) and keeps `particle_id`, as it keeps every other numeric
    property, as a float attribute."""
    n = positions.shape[0]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if velocities is not None:
        fields += [("vx", "<f4"), ("vy", "<f4"), ("vz", "<f4")]
    if ids is not None:
        fields += [("id", "<i4"), ("particle_id", "<i4")]
    data = np.empty(n, dtype=fields)
    for i, c in enumerate("xyz"):
        data[c] = positions[:, i]
        if velocities is not None:
            data["v" + c] = velocities[:, i]
    if ids is not None:
        data["id"] = ids
        data["particle_id"] = ids
    props = "".join(f"property {'int' if t == '<i4' else 'float'} {name}\n" for name, t in fields)
    head = (
        "ply\nformat binary_little_endian 1.0\ncomment written by flowjax\n"
        "comment flowjax: Z up: flowjax's axes, unrotated\n"
        f"element vertex {n}\n{props}end_header\n"
    )
    return head.encode("ascii") + data.tobytes()


@renamed_keywords(start="start_frame")
def write_point_cloud_sequence(
    directory: str | os.PathLike,
    positions: Any,
    *,
    alive: Any = None,
    velocities: Any = None,
    ids: Any = None,
    pattern: str = "particles_{:04d}.ply",
    start_frame: int = 1,
) -> list[Path]:
    """Write one PLY point cloud per frame (live particles only), each atomically.

    Vertices only, binary little-endian, Z up (flowjax's axes, which PLY readers take as
    they are), with `x y z`, `vx vy vz` (scene units per second) when `velocities` are
    given, and the ids as the int properties `id` (as Houdini and most point tools name
    a particle's id) and `particle_id` (for Blender, whose PLY importer drops `id`) when
    `ids` are. Blender
    (File > Import > Stanford PLY) reads a file as a mesh of loose vertices with float
    attributes `vx`, `vy`, `vz` and `particle_id`; Houdini (File SOP) and MeshLab read
    them as point clouds.

    **Arguments:**

    - `directory`: where to write (created if missing).
    - `positions`: shape `(T, N, 3)`.
    - `alive`: shape `(T, N)`, bool.
    - `velocities`: shape `(T, N, 3)`.
    - `ids`: shape `(T, N)` or `(N,)`.
    - `pattern`: the file name, formatted with the frame number.
    - `start_frame`: the number of the first frame: 1, as Blender, Houdini and Nuke
      number frames (and as `flowjax render` does). (`start`, its old name, works until
      the next release.)

    **Returns:** the paths written, in frame order.

    ```python
    flowjax.io.write_point_cloud_sequence("out/points", frames.positions, alive=frames.alive,
                                       ids=frames.ids)
    # out/points/particles_0001.ply, particles_0002.ply, ...
    ```
    """
    owner = "write_point_cloud_sequence"
    pos = np.asarray(positions, np.float32)
    if pos.ndim != 3 or pos.shape[-1] != 3:
        raise ValueError(f"{owner}: `positions` must have shape (T, N, 3), got {pos.shape}.")
    T, N = pos.shape[:2]
    live = np.ones((T, N), bool) if alive is None else _as(owner, "alive", alive, (T, N), bool)
    vel = (
        None if velocities is None else _as(owner, "velocities", velocities, (T, N, 3), np.float32)
    )
    pid = None
    if ids is not None:
        pid = np.asarray(ids)
        pid = _as(
            owner,
            "ids",
            np.broadcast_to(pid, (T, N)) if pid.shape == (N,) else pid,
            (T, N),
            np.int32,
        )
    check_start_frame(owner, start_frame)
    try:
        names = [pattern.format(start_frame + k) for k in range(T)]
    except (IndexError, KeyError, ValueError) as e:
        raise ValueError(f"{owner}: `pattern` {pattern!r} cannot format a frame number.") from e
    if len(set(names)) != len(names):
        raise ValueError(f"{owner}: `pattern` {pattern!r} gives several frames one name.")
    directory = Path(directory)
    out = []
    for k, name in enumerate(names):
        sel = live[k]
        data = encode_point_cloud_ply(
            pos[k][sel], None if vel is None else vel[k][sel], None if pid is None else pid[k][sel]
        )
        atomic_write_bytes(directory / name, data)
        out.append(directory / name)
    return out
