"""Scene files: `flowjax.load_scene`, `flowjax.save_scene` and the `flowjax.Scene` they hold.

A scene file is data. It is parsed with `tomllib`, checked completely (every problem is
collected and reported together, with the file and key path) before anything is built or
jitted, and then turned into fields, targets and settings through the fixed registry of
`_kinds.KINDS`: nothing in a file is evaluated, imported or unpickled.
"""

import copy
import dataclasses
import importlib.resources
import math
import threading
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ..._design._fit import SOLVERS
from ..._design._targets import AbstractRegularizer, AbstractTarget, KineticEnergy, PathTarget
from ..._field._base import AbstractField, Superposition
from ..._field._motion import RigidMotion
from ..._spline._from_path import MAX_CONTROL_POINTS
from ._goals import read_emitter, read_regularizer, read_target
from ._kinds import KINDS, BuildContext, SaveContext, leaf, relative_to, resolve, to_param, to_toml
from ._limits import LIMITS, MAX_DEPTH, Demand, check_memory, scene_demands, too_deep
from ._output import (
    COLORS,
    COMPOSITES,
    DEFAULT_VOLUME_NODES,
    PIXEL_TYPES,
    CameraSettings,
    MeshSettings,
    UsdSettings,
    VelocitySettings,
    read_camera,
    read_grid,
    read_meshes,
    read_start_frame,
    read_usd,
    read_velocity,
)
from ._read import BAD, KeyframeSpec, Reader, SceneError, describe, is_bad, join
from ._toml import Inline, dumps

SCHEMA_VERSION = 1

_TOP_KEYS = (
    "schema_version",
    "name",
    "description",
    "time",
    "solver",
    "output",
    "primitives",
    "targets",
    "regularizers",
    "emitters",
    "camera",
)
_TIME_KEYS = ("t0", "dt", "fps", "n_steps")
_SOLVER_KEYS = (
    "name",
    "max_steps",
    "tolerance",
    "jacobian",
    "rtol",
    "atol",
    "learning_rate",
    "checkpoint_every",
    "restarts",
    "stall_steps",
    "stall_decrease",
    "restart_scale",
    "seed",
)
_OUTPUT_KEYS = (
    "frames",
    "fps",
    "dt",
    "render",
    "dpi",
    "view",
    "capacity",
    "seed",
    "camera",
    "color",
    "radius",
    "opacity",
    "composite",
    "pixel_type",
    "velocity",
    "usd",
    "meshes",
    "start_frame",
    "volume",
)
RENDER = (
    "trajectories",
    "frames",
    "animation",
    "exr",
    "velocity_exr",
    "motion_vectors",
    "vdb",
    "usd",
    "obj",
    "ply",
    "cache",
)
VIEWS = ("3d", "xy", "xz", "yz")
_COMMON_KEYS = ("name", "kind", "weight", "fit", "bounds", "motion")
_MOTION = {"translation": (3,), "axis": (3,), "angle": (), "center": (3,)}


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """Which parameters a scene fits (from the `fit` and `bounds` of its primitives).

    - `parameters`: `(primitive name, parameter name)` pairs, in file order.
    - `params`: a `where` function selecting them from the scene's field, as
      [`flowjax.fit`][] takes it (`None` when nothing is fitted).
    - `bounds`: `(where, lower, upper)` triples for [`flowjax.fit`][].
    """

    parameters: tuple[tuple[str, str], ...] = ()
    params: Callable | None = None
    bounds: tuple[tuple[Callable, float, float], ...] = ()


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """The `[solver]` table: the arguments of [`flowjax.fit`][] of the same names
    (`name` is its `solver`). `checkpoint_every` defaults to 1, so that `flowjax fit`
    always has the last good parameters on disk if a step fails or is interrupted."""

    name: str = "levenberg-marquardt"
    max_steps: int = 100
    tolerance: float = 0.02
    jacobian: str = "auto"
    rtol: float = 1e-6
    atol: float = 1e-8
    learning_rate: float = 1e-2
    checkpoint_every: int = 1
    restarts: int = 0
    stall_steps: int = 8
    stall_decrease: float = 0.02
    restart_scale: float = 0.05
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class OutputSettings:
    """The `[output]` table: what `flowjax render` writes.

    - `frames`: frames after the first to render; `dt`: seconds between them.
    - `render`: any of `"trajectories"` (a plot of the particles' paths against the
      targets), `"frames"` (one PNG per frame), `"animation"` (a GIF of the frames).
    - `dpi`: image resolution; `view`: `"3d"` or a projection `"xy"`, `"xz"`, `"yz"`.
    - `capacity`: the most particles from the scene's emitters alive at once; `seed`: the
      random seed of their release positions.

    The interchange outputs (the scene format documentation lists them): `render` may
    also hold `"exr"` (preview renders as EXR and PNG), `"velocity_exr"`,
    `"motion_vectors"`, `"vdb"`, `"usd"`, `"obj"`, `"ply"` and `"cache"`.

    - `camera`: the preview camera (`[output.camera]` or `[camera]`), or `None` for
      one framing the particles.
    - `color`: `"speed"`, `"age"`, `"id"` or an RGB triple; `radius`, `opacity`,
      `composite`: the particle splats of [`flowjax.render.splat_particles`][];
      `pixel_type`: `"half"` or `"float"` for the EXR colour channels.
    - `velocity`: where `velocity_exr` samples the flow (`[output.velocity]`), or `None`.
    - `volume`: `(lower, upper, shape)`, the lattice whose nodes `vdb` samples
      (`[output] volume`), or `None` for `[output.velocity]`'s grid, else one around
      the animation (`scene_volume`).
    - `usd`: the `[output.usd]` settings. `meshes`: the `[[output.meshes]]`.
    - `start_frame`: the number of the first frame of every sequence `flowjax render`
      writes (`frames/frame_0001.png`, ...), and the USD's first time code: 1, as
      Blender, Houdini and Nuke count.
    """

    frames: int
    dt: float
    render: tuple[str, ...] = ("trajectories",)
    dpi: int = 100
    view: str = "3d"
    capacity: int = 4096
    seed: int = 0
    camera: CameraSettings | None = None
    color: str | tuple[float, float, float] = "speed"
    radius: float = 0.02
    opacity: float = 0.8
    composite: str = "weighted"
    pixel_type: str = "half"
    velocity: VelocitySettings | None = None
    usd: UsdSettings = UsdSettings()
    meshes: tuple[MeshSettings, ...] = ()
    start_frame: int = 1
    volume: tuple | None = None


@dataclasses.dataclass(frozen=True)
class _Entry:
    # What a primitive's table said that its field object does not hold.
    name: str
    kind: str
    spec: Any
    fit: list
    bounds: dict
    motion: bool


class _Deferred:
    """A scene's field whose turbulence is simulated on first use, once (several threads
    may ask: the editor's fit runs in one)."""

    def __init__(self, build: Callable[[], Superposition]):
        self._build: Callable[[], Superposition] | None = build
        self._lock = threading.Lock()
        self._value: Superposition | None = None
        self._error: SceneError | None = None

    def get(self) -> Superposition:
        with self._lock:
            if self._build is not None:
                build, self._build = self._build, None
                try:
                    self._value = build()
                except SceneError as err:
                    self._error = err
            if self._error is not None:
                raise self._error
            assert self._value is not None
            return self._value


# Frozen dataclass rather than an `eqx.Module`: a Scene is a document that holds pytrees
# (its field, targets and regularizers), not a pytree to transform itself.
@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A scene read from a file by [`flowjax.load_scene`][].

    **Attributes:**

    - `field`: the scene's flow, a [`flowjax.Superposition`][] of its primitives with
      their blending weights `c_i(t)` (Gates 1994, eq. 4.19), in file order.
    - `primitives`: the primitives' names (the `i`-th names `field.fields[i]`).
    - `kinds`: the primitives' kinds (`"spline_flow"`, `"source"`, ...).
    - `targets`: [`flowjax.PathTarget`][], [`flowjax.ReachTarget`][] and
      [`flowjax.AvoidTarget`][] objects.
    - `regularizers`: [`flowjax.Smoothness`][], [`flowjax.Magnitude`][] and
      [`flowjax.KineticEnergy`][] objects.
    - `emitters`: [`flowjax.PointEmitter`][], [`flowjax.DiscEmitter`][],
      [`flowjax.SphereEmitter`][] and [`flowjax.MeshEmitter`][] objects (for rendering).
    - `fit`: a [`flowjax.FitSettings`][]: what is fitted, and the bounds.
    - `solver`: a [`flowjax.SolverSettings`][]. `output`: a [`flowjax.OutputSettings`][].
    - `t0`, `dt`, `n_steps`: the simulated interval (seconds; frames after the first).
    - `path`: the file it was read from.
    - `name`, `description`: free text from the file.

    Fit it with `flowjax.fit(scene.field, scene.targets, **scene.fit_arguments())`, put
    the result back with [`flowjax.Scene.with_field`][] and write it with
    [`flowjax.save_scene`][].
    """

    _built: "Superposition | _Deferred" = dataclasses.field(repr=False)
    primitives: tuple[str, ...]
    kinds: tuple[str, ...]
    targets: tuple[AbstractTarget, ...]
    regularizers: tuple[AbstractRegularizer, ...]
    emitters: tuple[Any, ...]
    fit: FitSettings
    solver: SolverSettings
    output: OutputSettings
    t0: float
    dt: float
    n_steps: int
    path: Path | None = None
    name: str | None = None
    description: str | None = None
    _entries: tuple[_Entry, ...] = dataclasses.field(default=(), repr=False)
    _sections: dict = dataclasses.field(default_factory=dict, repr=False)
    _folder: Path = dataclasses.field(default=Path("."), repr=False)

    @property
    def field(self) -> Superposition:
        """The scene's flow (see the class's attributes). A turbulence primitive's vortex
        population is simulated over the scene's interval the first time this is read
        (not by [`flowjax.load_scene`][], so that checking a file simulates nothing); a
        problem found then raises [`flowjax.SceneError`][] as `load_scene` would."""
        built = self._built
        return built.get() if isinstance(built, _Deferred) else built

    def with_field(self, field: AbstractField) -> "Scene":
        """The same scene with its field replaced by `field` (for example a fitted one,
        `flowjax.fit(...).field`), which must have the same structure and shapes.

        **Returns:** a new [`flowjax.Scene`][]; [`flowjax.save_scene`][] writes the new
        values.
        """
        old, new = jax.tree.structure(self.field), jax.tree.structure(field)
        if old != new:
            raise ValueError(
                "Scene.with_field: `field` must have the structure of the scene's field (the "
                "same primitives, built the same way); got a different pytree."
            )
        for a, b in zip(jax.tree.leaves(self.field), jax.tree.leaves(field)):
            if np.shape(a) != np.shape(b):
                raise ValueError(
                    f"Scene.with_field: a parameter of shape {np.shape(a)} has shape "
                    f"{np.shape(b)} in `field`."
                )
        return dataclasses.replace(self, _built=field)

    @property
    def choices(self) -> tuple[str, ...]:
        """What was chosen for the scene while it was built, one line each: the control
        points, strength and radius of a spline flow drawn `from_target`."""
        out = []
        for e in self._entries:
            chosen = e.spec.get("chosen", ()) if isinstance(e.spec, dict) else ()
            if chosen:
                out.append(f"{e.name}: {chosen[0]}")
                out.extend(f"  {line}" for line in chosen[1:])
        return tuple(out)

    def fit_arguments(self, **overrides: Any) -> dict[str, Any]:
        """The keyword arguments of [`flowjax.fit`][] that this scene sets (its time
        interval, fitted parameters, bounds, regularizers and solver settings), updated by
        `overrides`.

        ```python
        scene = flowjax.load_scene("hose.toml")
        sol = flowjax.fit(scene.field, scene.targets, **scene.fit_arguments(max_steps=5))
        ```
        """
        s = self.solver
        args: dict[str, Any] = {
            "n_steps": self.n_steps,
            "t0": self.t0,
            "dt": self.dt,
            "params": self.fit.params,
            "bounds": list(self.fit.bounds),
            "regularizers": list(self.regularizers),
            "solver": s.name,
            "max_steps": s.max_steps,
            "rtol": s.rtol,
            "atol": s.atol,
            "learning_rate": s.learning_rate,
            "jacobian": s.jacobian,
            "tolerance": s.tolerance,
            "checkpoint_every": s.checkpoint_every,
            "restarts": s.restarts,
            "stall_steps": s.stall_steps,
            "stall_decrease": s.stall_decrease,
            "restart_scale": s.restart_scale,
            "seed": s.seed,
        }
        args.update(overrides)
        return args

    @property
    def seeds(self) -> np.ndarray:
        """Every target's seeds, stacked, each point once (targets often share seeds):
        shape `(n, 3)`, what `flowjax render` advects."""
        parts = [np.asarray(t.seeds) for t in self.targets]
        if not parts:
            return np.zeros((0, 3), np.asarray(jax.numpy.zeros(())).dtype)
        stacked = np.concatenate(parts)
        _, first = np.unique(stacked, axis=0, return_index=True)
        return stacked[np.sort(first)]


def example_names() -> tuple[str, ...]:
    """The names of the scenes that ship with flowjax: `"hose"` (the demo) first, then
    the design suite in alphabetical order (`flowjax demo --list`)."""
    folder = importlib.resources.files("flowjax._app._scene") / "examples"
    names = sorted(
        p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")
    )
    return tuple(sorted(names, key=lambda n: (n != "hose", n)))


def example_description(name: str) -> str:
    """The `description` line of a shipped scene (read without building it)."""
    with open(example_scene(name), "rb") as f:
        return str(tomllib.load(f).get("description", ""))


def example_scene(name: str = "hose") -> Path:
    """The path of a scene file that ships with flowjax.

    **Arguments:**

    - `name`: `"hose"`: water from a hose nozzle at the origin, pointing along `+x`, that
      should make a loop and land in a bucket (Gates 1994, section 4.1), with its spline
      placed by hand on the drawn path. The design suite's scenes start from naive states
      (a spline drawn `from_target`, or a straight one): `"loop"`, `"figure-eight"`,
      `"s-curve"`, `"helix"`, `"detour"`, `"two-hoses"`, `"cross-wind"`, `"keyframed"`,
      `"bucket-stream"`, `"plume"` (see [`flowjax.example_names`][] and
      `flowjax demo --list`).

    **Returns:** the path of the `.toml` file, to pass to [`flowjax.load_scene`][].
    """
    folder = importlib.resources.files("flowjax._app._scene") / "examples"
    path = folder / f"{name}.toml"
    if not isinstance(name, str) or "/" in name or not path.is_file():
        raise ValueError(
            f"example_scene: no example {name!r}; there are: {', '.join(example_names())}."
        )
    return Path(str(path))


# -- loading ---------------------------------------------------------------------------------


def _read_time(r: Reader, v: Any) -> tuple[float, float, int] | Any:
    t = r.table(v, "time", _TIME_KEYS, ("n_steps",), what="a [time] table")
    if t is BAD:
        return BAD
    t0 = r.number(t.get("t0", 0.0), "time.t0")
    if "dt" in t and "fps" in t:
        r.problem("time", "expected one of dt and fps, got both")
    if "fps" in t:
        fps = r.number(t["fps"], "time.fps", positive=True)
        dt = BAD if fps is BAD else 1.0 / fps
    else:
        dt = r.number(t.get("dt", 1.0 / 30.0), "time.dt", positive=True)
    n = BAD
    if "n_steps" in t:
        n = r.integer(t["n_steps"], "time.n_steps", minimum=1, maximum=LIMITS["time.n_steps"])
    return BAD if is_bad(t0, dt, n) else (t0, dt, n)


def _read_solver(r: Reader, v: Any) -> SolverSettings | Any:
    t = r.table(v, "solver", _SOLVER_KEYS, what="a [solver] table")
    if t is BAD:
        return BAD
    d = SolverSettings()
    out = {
        "name": r.choice(t.get("name", d.name), "solver.name", SOLVERS),
        "max_steps": r.integer(
            t.get("max_steps", d.max_steps),
            "solver.max_steps",
            minimum=0,
            maximum=LIMITS["solver.max_steps"],
        ),
        "tolerance": r.number(t.get("tolerance", d.tolerance), "solver.tolerance", positive=True),
        "jacobian": r.choice(
            t.get("jacobian", d.jacobian), "solver.jacobian", ("auto", "fwd", "bwd", "matrix-free")
        ),
        "rtol": r.number(t.get("rtol", d.rtol), "solver.rtol", nonnegative=True),
        "atol": r.number(t.get("atol", d.atol), "solver.atol", nonnegative=True),
        "learning_rate": r.number(
            t.get("learning_rate", d.learning_rate), "solver.learning_rate", positive=True
        ),
        "checkpoint_every": r.integer(
            t.get("checkpoint_every", d.checkpoint_every), "solver.checkpoint_every", minimum=1
        ),
        "restarts": r.integer(
            t.get("restarts", d.restarts), "solver.restarts", minimum=0, maximum=1000
        ),
        "stall_steps": r.integer(
            t.get("stall_steps", d.stall_steps), "solver.stall_steps", minimum=1, maximum=10_000
        ),
        "stall_decrease": r.number(
            t.get("stall_decrease", d.stall_decrease), "solver.stall_decrease", nonnegative=True
        ),
        "restart_scale": r.number(
            t.get("restart_scale", d.restart_scale), "solver.restart_scale", positive=True
        ),
        "seed": r.seed(t.get("seed", d.seed), "solver.seed"),
    }
    if out["stall_decrease"] is not BAD and not out["stall_decrease"] < 1:
        out["stall_decrease"] = r.problem(
            "solver.stall_decrease", f"expected a number in [0, 1), got {out['stall_decrease']:g}"
        )
    return BAD if is_bad(*out.values()) else SolverSettings(**out)


def _read_output(
    r: Reader,
    v: Any,
    dt: float | Any,
    n_steps: int | Any,
    folder: Path = Path("."),
    top_camera: Any = None,
):
    n0 = len(r.problems)
    t = r.table(v, "output", _OUTPUT_KEYS, what="an [output] table")
    if t is BAD:
        return BAD
    frames = n_steps
    if "frames" in t:
        frames = r.integer(t["frames"], "output.frames", minimum=1, maximum=LIMITS["output.frames"])
    if "dt" in t and "fps" in t:
        r.problem("output", "expected one of dt and fps, got both")
    out_dt = dt
    if "fps" in t:
        fps = r.number(t["fps"], "output.fps", positive=True)
        out_dt = BAD if fps is BAD else 1.0 / fps
    elif "dt" in t:
        out_dt = r.number(t["dt"], "output.dt", positive=True)
    render = t.get("render", ["trajectories"])
    if not isinstance(render, list):
        r.expected("output.render", f"a list of {', '.join(RENDER)}", render)
    else:
        for i, item in enumerate(render):
            r.choice(item, join("output.render", i), RENDER)
    dpi = r.integer(t.get("dpi", 100), "output.dpi", minimum=10, maximum=LIMITS["output.dpi"])
    view = r.choice(t.get("view", "3d"), "output.view", VIEWS)
    capacity = r.integer(
        t.get("capacity", 4096), "output.capacity", minimum=1, maximum=LIMITS["output.capacity"]
    )
    seed = r.seed(t.get("seed", 0), "output.seed")
    extra = _read_output_extras(r, t, folder, top_camera, render)
    if len(r.problems) > n0 or is_bad(frames, out_dt, n_steps, extra):
        return BAD
    return OutputSettings(frames, out_dt, tuple(render), dpi, view, capacity, seed, **extra)


def _read_output_extras(r: Reader, t: dict, folder: Path, top_camera: Any, render: Any):
    n0 = len(r.problems)
    out: dict[str, Any] = {}
    if "camera" in t and top_camera is not None:
        r.problem("camera", "expected one of [camera] and [output.camera], got both")
    if "camera" in t:
        out["camera"] = read_camera(r, t["camera"], "output.camera")
    elif top_camera is not None:
        out["camera"] = read_camera(r, top_camera, "camera")
    color = t.get("color", "speed")
    if isinstance(color, list):
        rgb = r.array(color, "output.color", (3,), what='"speed", "age", "id" or [r, g, b]')
        out["color"] = rgb if rgb is BAD else tuple(float(x) for x in rgb)
    else:
        out["color"] = r.choice(color, "output.color", COLORS)
    out["radius"] = r.number(t.get("radius", 0.02), "output.radius", positive=True)
    opacity = r.number(t.get("opacity", 0.8), "output.opacity", positive=True)
    if opacity is not BAD and opacity > 1:
        opacity = r.expected("output.opacity", "a number in (0, 1]", t["opacity"])
    out["opacity"] = opacity
    out["composite"] = r.choice(t.get("composite", "weighted"), "output.composite", COMPOSITES)
    out["pixel_type"] = r.choice(t.get("pixel_type", "half"), "output.pixel_type", PIXEL_TYPES)
    if "velocity" in t:
        out["velocity"] = read_velocity(r, t["velocity"], "output.velocity")
    elif isinstance(render, list) and "velocity_exr" in render:
        r.problem(
            "output.velocity",
            'missing: render has "velocity_exr", so [output.velocity] must give a plane or grid',
        )
    if "usd" in t:
        out["usd"] = read_usd(r, t["usd"], "output.usd")
    if "meshes" in t:
        out["meshes"] = read_meshes(r, t["meshes"], "output.meshes", folder)
    out["start_frame"] = read_start_frame(r, t)
    if "volume" in t:
        out["volume"] = read_grid(r, t["volume"], "output.volume")
    if len(r.problems) > n0 or is_bad(*out.values()):
        return BAD
    return out


def _fittable(entry: _Entry) -> list[str]:
    names = list(KINDS[entry.kind].fittable)
    names.append("weight")
    if entry.motion:
        names += [f"motion.{k}" for k in _MOTION]
    return names


def _getter(index: int, entry: _Entry, parameter: str) -> Callable:
    kind = KINDS[entry.kind]

    def where(field):
        if parameter == "weight":
            return leaf(field.weights[index])
        prim = field.fields[index]
        if entry.motion:
            if parameter.startswith("motion."):
                return leaf(getattr(prim, parameter.removeprefix("motion.")))
            prim = prim.field
        return leaf(kind.fittable[parameter](prim))

    return where


def _read_primitive_head(r: Reader, v: Any, path: str, names: set) -> tuple | Any:
    if not isinstance(v, dict):
        return r.expected(path, "a primitive table", v)
    kind = v.get("kind")
    if kind is None:
        r.problem(join(path, "kind"), f"missing (required): one of {', '.join(sorted(KINDS))}")
        return BAD
    kind = r.choice(kind, join(path, "kind"), tuple(sorted(KINDS)))
    if kind is BAD:
        return BAD
    r.table(v, path, _COMMON_KEYS + KINDS[kind].keys)
    name = r.string(v.get("name", f"{kind}{len(names)}"), join(path, "name"))
    if name is not BAD:
        if name in names:
            r.problem(join(path, "name"), f"expected a unique name, got {describe(name)} again")
        names.add(name)
    return kind, name


def _read_fit(r: Reader, v: dict, path: str, entry_names: list[str]) -> tuple[list, dict] | Any:
    fit = v.get("fit", [])
    n0 = len(r.problems)
    if not isinstance(fit, list) or not all(isinstance(x, str) for x in fit):
        r.expected(join(path, "fit"), f"a list of parameter names from {entry_names}", fit)
        fit = []
    else:
        seen = set()
        for j, name in enumerate(fit):
            if name not in entry_names:
                r.choice(name, join(join(path, "fit"), j), entry_names)
            elif name in seen:
                r.problem(join(join(path, "fit"), j), f"{describe(name)} is listed twice")
            seen.add(name)
    bounds = v.get("bounds", {})
    if not isinstance(bounds, dict):
        r.expected(join(path, "bounds"), "a table { parameter = [lower, upper] }", bounds)
        bounds = {}
    for key, b in bounds.items():
        p = join(join(path, "bounds"), key)
        if key not in fit:
            if key in entry_names:
                r.problem(
                    p, f"expected bounds only on fitted parameters; add {describe(key)} to `fit`"
                )
            else:
                r.unknown(p, key, fit or entry_names)
            continue
        arr = r.array(b, p, (2,), what="[lower, upper] (inf allowed)", allow_inf=True)
        if arr is not BAD and not arr[0] < arr[1]:
            r.problem(p, f"expected lower < upper, got {arr.tolist()}")
    if len(r.problems) > n0:
        return BAD
    return fit, bounds


def _fitted_size(entry: _Entry) -> int:
    """The number of scalars fitted in one primitive, from its table as read."""
    n = 0
    for name in entry.fit:
        if name.startswith("motion.") or name == "weight":
            n += 3
            continue
        value = entry.spec.get(name) if isinstance(entry.spec, dict) else None
        if name == "control_points":
            value = entry.spec["spline"]["control_points"]
            if value is None:  # drawn from a target: at most this many
                value = np.zeros((entry.spec["spline"]["count"] or MAX_CONTROL_POINTS, 3))
        if isinstance(value, KeyframeSpec):
            value = value.values
        n += int(np.size(value)) if isinstance(value, np.ndarray) else 3
    return n


def scene_memory(
    entries: Sequence[_Entry],
    n_steps: int,
    targets: Sequence[AbstractTarget],
    regularizers: Sequence[AbstractRegularizer],
    output: OutputSettings,
    *,
    emitters: bool = True,
    frames: int | None = None,
) -> list[Demand]:
    """The memory `flowjax fit` and `flowjax render` need for a scene (see `_limits`),
    from what was read, before anything is built."""
    o = output
    frames = o.frames if frames is None else frames
    velocity_points = 0
    if o.velocity is not None and "velocity_exr" in o.render:
        v = o.velocity
        velocity_points = int(np.prod(v.plane[3] if v.plane is not None else v.grid[2]))
    if "vdb" in o.render:
        grid = o.volume or (o.velocity.grid if o.velocity is not None else None)
        velocity_points += int(np.prod(grid[2])) if grid else DEFAULT_VOLUME_NODES**3
    return scene_demands(
        n_steps=n_steps,
        fitted_scalars=sum(_fitted_size(e) for e in entries),
        target_seeds=[
            (f"targets[{j}].seeds", int(t.seeds.shape[0])) for j, t in enumerate(targets)
        ],
        regularizer_points=[
            (f"regularizers[{j}].points", int(g.points.shape[0]))
            for j, g in enumerate(regularizers)
            if isinstance(g, KineticEnergy)
        ],
        turbulence=[
            (f"primitives[{i}].capacity", int(e.spec.get("capacity", 256)))
            for i, e in enumerate(entries)
            if e.kind == "turbulence"
        ],
        frames=frames,
        capacity=o.capacity,
        emitters=emitters,
        dpi=o.dpi,
        plots=True,  # `flowjax fit` always draws before.png, after.png and design.png
        camera=None if o.camera is None else (o.camera.width, o.camera.height),
        images=bool({"exr", "motion_vectors"} & set(o.render)),
        velocity_points=velocity_points,
    )


def _still(motion: dict | None) -> AbstractField:
    # The stand-in for a primitive not built yet: no flow, under the primitive's motion.
    from ..._field._point import Uniform

    still: AbstractField = Uniform(np.zeros(3, jax.dtypes.canonicalize_dtype(float)))
    if motion is not None:
        still = RigidMotion(still, **{k: to_param(x) for k, x in motion.items()})
    return still


def _check_bounds(r: Reader, field, index: int, entry: _Entry, path: str) -> None:
    for key, (lo, hi) in entry.bounds.items():
        value = np.asarray(_getter(index, entry, key)(field))
        if np.any(value < lo) or np.any(value > hi):
            r.problem(
                join(join(path, "bounds"), key),
                f"expected the starting value inside [{lo:g}, {hi:g}], got "
                f"{np.array2string(value, precision=4, threshold=6, separator=', ')}",
            )


def _build_motion(r: Reader, v: Any, path: str) -> dict | Any:
    t = r.table(v, path, tuple(_MOTION), what="a motion table")
    if t is BAD:
        return BAD
    out = {}
    for k, shape in _MOTION.items():
        if k in t:
            out[k] = r.param(t[k], join(path, k), shape)
    return BAD if is_bad(*out.values()) else out


def _label(path: Path) -> str:
    return str(path)


def load_scene(path: str | Path) -> Scene:
    """Read a scene file (TOML, described in the scene format documentation).

    Everything is checked before anything is built or jitted, and every problem is
    reported at once in one [`flowjax.SceneError`][], each as
    `file:key.path: what was expected, what was found`. Relative paths inside the file
    (imported lattices) are relative to the file's folder. Nothing in a scene file is
    ever evaluated as code or unpickled. Turbulence is not simulated here but when the
    scene's `field` is first read (see [`flowjax.Scene`][]).

    **Arguments:**

    - `path`: the `.toml` file.

    **Returns:** a [`flowjax.Scene`][].

    ```python
    scene = flowjax.load_scene(flowjax.example_scene("hose"))
    sol = flowjax.fit(scene.field, scene.targets, **scene.fit_arguments())
    flowjax.save_scene(scene.with_field(sol.field), "fitted.toml")
    ```
    """
    path = Path(path)
    label = _label(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SceneError([f"{label}: cannot be read: {e.strerror or e}"], path) from None
    try:
        # A byte-order mark is not TOML, but editors on Windows write one: accept it.
        doc = tomllib.loads(data.decode("utf-8").removeprefix("\ufeff"))
    except UnicodeDecodeError as e:
        raise SceneError([f"{label}: not UTF-8 text: {e}"], path) from None
    except tomllib.TOMLDecodeError as e:
        raise SceneError([f"{label}: invalid TOML: {e}"], path) from None
    except RecursionError:
        raise SceneError(
            [f"{label}: arrays or tables nested too deeply (at most {MAX_DEPTH} levels)"], path
        ) from None
    deep = too_deep(doc)
    if deep is not None:
        raise SceneError(
            [f"{label}:{deep}: nested too deeply: at most {MAX_DEPTH} levels of arrays and tables"],
            path,
        )
    return _load_document(doc, path, label)


def _load_document(doc: dict, path: Path, label: str) -> Scene:
    r = Reader(label)
    r.table(doc, "", _TOP_KEYS, ("schema_version",))
    if "schema_version" in doc:
        v = doc["schema_version"]
        if v != SCHEMA_VERSION or isinstance(v, bool):
            r.expected("schema_version", f"{SCHEMA_VERSION} (the version this flowjax reads)", v)
    name = r.string(doc["name"], "name") if "name" in doc else None
    description = r.string(doc["description"], "description") if "description" in doc else None

    if "time" not in doc:
        r.problem("time", "missing (required): a [time] table with n_steps (and dt or fps)")
        timing = BAD
    else:
        timing = _read_time(r, doc["time"])
    t0, dt, n_steps = timing if timing is not BAD else (BAD, BAD, BAD)
    solver = _read_solver(r, doc.get("solver", {}))
    output = _read_output(r, doc.get("output", {}), dt, n_steps, path.parent, doc.get("camera"))

    # Primitives: read every table first, then build (the mean flow before turbulence).
    prims = doc.get("primitives")
    entries: list[_Entry | Any] = []
    motions: list[Any] = []
    weights: list[Any] = []
    if prims is None:
        r.problem("primitives", "missing (required): at least one [[primitives]] table")
        prims = []
    elif not isinstance(prims, list) or not prims:
        r.expected("primitives", "a non-empty list of [[primitives]] tables", prims)
        prims = []
    names: set = set()
    folder = path.parent
    ctx = BuildContext(
        folder, 0.0 if t0 is BAD else t0, 1.0 if dt is BAD else dt, 1 if n_steps is BAD else n_steps
    )
    for i, v in enumerate(prims):
        p = join("primitives", i)
        head = _read_primitive_head(r, v, p, names)
        if head is BAD:
            entries.append(BAD)
            motions.append(BAD)
            weights.append(BAD)
            continue
        kind, pname = head
        spec = KINDS[kind].read(r, v, p, ctx)
        weights.append(r.param(v.get("weight", 1.0), join(p, "weight"), ()))
        motion = _build_motion(r, v["motion"], join(p, "motion")) if "motion" in v else None
        motions.append(motion)
        partial = _Entry(pname, kind, spec, [], {}, motion is not None)
        fb = _read_fit(r, v, p, _fittable(partial))
        if is_bad(spec, pname, motion, fb, weights[-1]):
            entries.append(BAD)
            continue
        fit, bounds = fb
        entries.append(_Entry(pname, kind, spec, list(fit), dict(bounds), motion is not None))

    # Targets and regularizer tables do not need the built field: read them now, so that
    # one pass reports the problems of the whole file.
    t_end = math.inf if is_bad(timing) else t0 + n_steps * dt
    targets = []
    raw_targets = doc.get("targets", [])
    if not isinstance(raw_targets, list):
        r.expected("targets", "a list of [[targets]] tables", raw_targets)
        raw_targets = []
    tnames: set = set()
    for j, v in enumerate(raw_targets):
        p = join("targets", j)
        try:
            tgt = read_target(r, v, p, t_end)
        except ValueError as err:
            tgt = r.problem(p, str(err))
        if tgt is not BAD:
            if tgt.name in tnames:
                r.problem(
                    join(p, "name"), f"expected a unique name, got {describe(tgt.name)} again"
                )
            tnames.add(tgt.name)
            targets.append(tgt)

    # Spline flows drawn from a target: the target must be a path of this scene.
    paths = {t.name: t for t in targets if isinstance(t, PathTarget)}
    ctx.targets = paths
    for i, e in enumerate(entries):
        if e is BAD or e.kind != "spline_flow" or "from_target" not in e.spec["spline"]:
            continue
        want = e.spec["spline"]["from_target"]
        if want not in paths:
            p = join(join(join("primitives", i), "spline"), "from_target")
            r.choice(want, p, tuple(paths) or ("(no path target)",))

    index = {e.name: i for i, e in enumerate(entries) if e is not BAD}
    all_names = {
        v.get("name") for v in prims if isinstance(v, dict) and isinstance(v.get("name"), str)
    }

    def reg_getter(prim: str, param: str, p: str):
        if prim not in index:
            if prim in all_names:  # that primitive has problems of its own
                return BAD
            return r.choice(prim, join(p, "primitive"), tuple(index) or ("(none)",))
        e = entries[index[prim]]
        allowed = _fittable(e)
        if param not in allowed:
            return r.choice(param, join(p, "parameter"), allowed)
        return _getter(index[prim], e, param)

    regularizers = []
    raw_regs = doc.get("regularizers", [])
    if not isinstance(raw_regs, list):
        r.expected("regularizers", "a list of [[regularizers]] tables", raw_regs)
        raw_regs = []
    for j, v in enumerate(raw_regs):
        reg = read_regularizer(r, v, join("regularizers", j), reg_getter)
        if reg is not BAD:
            regularizers.append((j, reg))

    emitters = []
    raw_emitters = doc.get("emitters", [])
    if not isinstance(raw_emitters, list):
        r.expected("emitters", "a list of [[emitters]] tables", raw_emitters)
        raw_emitters = []
    for j, v in enumerate(raw_emitters):
        em = read_emitter(r, v, join("emitters", j), folder)
        if em is not BAD:
            emitters.append(em)

    if r.problems:
        raise SceneError(r.problems, path)
    # Before anything is built (turbulence is simulated when built): what the work needs.
    demands = scene_memory(
        entries, n_steps, targets, [g for _, g in regularizers], output, emitters=bool(emitters)
    )
    check_memory(r, demands)
    if r.problems:
        raise SceneError(r.problems, path)

    fields: list[Any] = [None] * len(entries)

    def build(i: int) -> None:
        e = entries[i]
        try:
            f = KINDS[e.kind].build(e.spec, ctx)
            if motions[i] is not None:
                f = RigidMotion(f, **{k: to_param(x) for k, x in motions[i].items()})
            fields[i] = f
        except ValueError as err:
            r.problem(join("primitives", i), str(err))

    order = [i for i, e in enumerate(entries) if not KINDS[e.kind].needs_mean]
    for i in order:
        build(i)
    if r.problems:
        raise SceneError(r.problems, path)
    rest = [i for i in range(len(entries)) if i not in order]
    blend = [to_param(w) for w in weights]
    if rest:
        ctx.mean_field = Superposition([fields[i] for i in order], [blend[i] for i in order])
    # Turbulence (built on the mean flow) is simulated when the field is first used. The
    # checks below read parameters only (bounds, regularizers: weights and motions, never
    # the turbulence itself), so they run on the field with a still stand-in in its place.
    field = Superposition(
        [f if f is not None else _still(motions[i]) for i, f in enumerate(fields)],
        blend,
    )

    def finish() -> Superposition:
        for i in rest:
            build(i)
        if r.problems:
            raise SceneError(r.problems, path)
        return Superposition(fields, blend)

    parameters, wheres, bounds = [], [], []
    for i, e in enumerate(entries):
        _check_bounds(r, field, i, e, join("primitives", i))
        for pname in e.fit:
            parameters.append((e.name, pname))
            wheres.append(_getter(i, e, pname))
        for key, (lo, hi) in e.bounds.items():
            bounds.append((_getter(i, e, key), float(lo), float(hi)))
    ws = tuple(wheres)
    fit = FitSettings(
        tuple(parameters),
        (lambda f: tuple(w(f) for w in ws)) if ws else None,
        tuple(bounds),
    )
    for j, reg in regularizers:
        if isinstance(reg, KineticEnergy):
            continue
        try:
            res = np.asarray(reg.residuals(field))
        except ValueError as err:
            r.problem(join("regularizers", j), str(err))
            continue
        if not np.all(np.isfinite(res)):
            r.problem(join("regularizers", j), "not finite at the starting parameters")
    regularizers = [reg for _, reg in regularizers]

    if r.problems:
        raise SceneError(r.problems, path)
    sections = {
        k: copy.deepcopy(doc[k])
        for k in ("time", "solver", "output", "camera", "targets", "regularizers", "emitters")
        if k in doc
    }
    return Scene(
        _Deferred(finish) if rest else field,
        primitives=tuple(e.name for e in entries),
        kinds=tuple(e.kind for e in entries),
        targets=tuple(targets),
        regularizers=tuple(regularizers),
        emitters=tuple(emitters),
        fit=fit,
        solver=solver,
        output=output,
        t0=float(t0),
        dt=float(dt),
        n_steps=int(n_steps),
        path=path,
        name=name,
        description=description,
        _entries=tuple(entries),
        _sections=sections,
        _folder=folder,
    )


# -- saving ----------------------------------------------------------------------------------


def _inline(v: Any) -> Any:
    if isinstance(v, dict):
        return Inline({k: _inline(x) for k, x in v.items()})
    if isinstance(v, list):
        return [_inline(x) for x in v]
    return v


def _save_weight(w: Any) -> Any:
    return to_toml(w)


def scene_document(scene: Scene, folder: str | Path) -> dict:
    """The scene as a TOML document (nested dicts) for a file saved in `folder`."""
    if not isinstance(scene, Scene):
        raise ValueError(
            f"save_scene: `scene` must be a flowjax.Scene, got {type(scene).__name__}."
        )
    ctx = SaveContext(Path(folder))
    doc: dict[str, Any] = {"schema_version": SCHEMA_VERSION}
    if scene.name is not None:
        doc["name"] = scene.name
    if scene.description is not None:
        doc["description"] = scene.description
    s = scene._sections
    for key in ("time", "solver", "output", "camera"):
        if key in s:
            doc[key] = {k: _inline(v) for k, v in s[key].items()}
    for mesh in doc.get("output", {}).get("meshes", []):
        if isinstance(mesh, dict) and isinstance(mesh.get("file"), str):
            mesh["file"] = relative_to(
                ctx.folder, resolve(scene._folder, mesh["file"]), mesh["file"]
            )
    prims = []
    for i, e in enumerate(scene._entries):
        f = scene.field.fields[i]
        table: dict[str, Any] = {
            "name": e.name,
            "kind": e.kind,
            "weight": _save_weight(scene.field.weights[i]),
        }
        motion = None
        if e.motion:
            if not isinstance(f, RigidMotion):
                raise ValueError(f"save_scene: primitive {e.name!r} lost its rigid motion.")
            motion = {k: to_toml(getattr(f, k)) for k in _MOTION}
            f = f.field
        kind = KINDS[e.kind]
        if kind.cls and not isinstance(f, kind.cls):
            raise ValueError(
                f"save_scene: primitive {e.name!r} of kind {e.kind!r} holds a {type(f).__name__}."
            )
        table.update(kind.save(f, e.spec, ctx))
        if e.fit:
            table["fit"] = list(e.fit)
        if e.bounds:
            table["bounds"] = Inline({k: [float(x) for x in b] for k, b in e.bounds.items()})
        if motion is not None:
            table["motion"] = motion
        prims.append(table)
    doc["primitives"] = prims
    for key in ("targets", "regularizers", "emitters"):
        if s.get(key):
            doc[key] = [{k: _inline(v) for k, v in t.items()} for t in s[key]]
    for em in doc.get("emitters", []):
        if isinstance(em.get("file"), str):
            em["file"] = relative_to(ctx.folder, resolve(scene._folder, em["file"]), em["file"])
    return doc


def save_scene(scene: Scene, path: str | Path) -> None:
    """Write a scene to a TOML file, atomically (no partial file is ever left).

    Numbers are written exactly: loading the saved file gives the same arrays, bit for
    bit, and the same settings, so `save_scene(load_scene(p), q)` then
    `load_scene(q)` reproduces `load_scene(p)`. Fitted values (put in with
    [`flowjax.Scene.with_field`][]) are written in place of the original ones. Relative
    paths to imported lattices are rewritten relative to the new file's folder.

    **Arguments:**

    - `scene`: a [`flowjax.Scene`][].
    - `path`: the `.toml` file to write.
    """
    from ..._files._write import write_text

    path = Path(path)
    text = dumps(scene_document(scene, path.parent))
    # The writer is ours: check its output parses before replacing anything.
    tomllib.loads(text)
    write_text(path, text)
