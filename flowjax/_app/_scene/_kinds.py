"""The registry of primitive kinds: for each `kind` string, a reader, a builder and a saver.

A new primitive slots into the scene format by adding one [`Kind`][] to `KINDS`: its
`read` checks a `[[primitives]]` table and returns a normalized spec (or `BAD`), `build`
makes the field, `save` writes a field of that kind back as a table, and `fittable` maps
the names a scene's `fit = [...]` list may use to the parameter of the built primitive.
A primitive class that declares its parameters (its `schema`, see
[`flowjax.AbstractField`][]) gets all four from `_point_kind(name, cls)`.
Nothing is ever looked up by a name taken from a file except through this fixed table.
"""

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from ..._field._base import AbstractField, Superposition
from ..._field._directed import DirectedFlow
from ..._field._point import Dipole, LineVortex, Sink, Source, Uniform
from ..._field._schema import Declaration, Option, Parameter, parameters
from ..._simulate._field import SimulatedField
from ..._spline._bspline import BSpline
from ..._spline._flow import SplineFlow
from ..._spline._from_path import MAX_CONTROL_POINTS, MIN_CONTROL_POINTS, design_from_path
from ..._time import Keyframes
from ..._turbulence._blob import VortexBlob
from ._limits import LIMITS
from ._read import BAD, KeyframeSpec, Reader, is_bad, join
from ._toml import Inline

# -- conversions between read values, parameters and TOML ------------------------------------


def float_dtype():
    """The dtype a scene's numbers become: float32, or float64 with x64 enabled."""
    return jnp.result_type(float)


def to_param(value: Any) -> Any:
    """A read value (array or keyframe table) as a primitive parameter."""
    if isinstance(value, KeyframeSpec):
        return Keyframes(
            jnp.asarray(value.times, float_dtype()),
            jnp.asarray(value.values, float_dtype()),
            value.interpolation,
        )
    return jnp.asarray(value, float_dtype())


def to_toml(value: Any) -> Any:
    """A parameter (array or keyframes) as a TOML value, exactly in its own dtype."""
    if isinstance(value, Keyframes):
        return Inline(
            times=np.asarray(value.times),
            values=np.asarray(value.values),
            interpolation=value.interpolation,
        )
    if callable(value):
        raise ValueError(
            "a parameter that is a Python function of time cannot be written to a scene file; "
            "use flowjax.Keyframes"
        )
    return np.asarray(value)


def leaf(param: Any) -> Any:
    """The array that fitting a parameter changes: a keyframe table's values."""
    return param.values if isinstance(param, Keyframes) else param


# -- kinds -----------------------------------------------------------------------------------


@dataclass
class BuildContext:
    folder: Path
    t0: float
    dt: float
    n_steps: int
    mean_field: AbstractField | None = None
    # The scene's targets by name (spline flows drawn `from_target` are fitted to them).
    targets: dict[str, Any] = field(default_factory=dict)


@dataclass
class SaveContext:
    folder: Path


@dataclass(frozen=True)
class Kind:
    """One primitive kind of the scene format."""

    name: str
    cls: tuple[type, ...]
    keys: tuple[str, ...]
    read: Callable[[Reader, dict, str, BuildContext], Any]
    build: Callable[[Any, BuildContext], AbstractField]
    save: Callable[[AbstractField, Any, SaveContext], dict]
    fittable: dict[str, Callable[[Any], Any]] = field(default_factory=dict)
    # Built after the others, from their sum (turbulence is carried by the mean flow).
    needs_mean: bool = False

    @property
    def schema(self) -> tuple[Declaration, ...]:
        """The declared parameters of the kind's primitive (its class's `schema`): empty
        for kinds whose tables describe files or populations rather than parameters."""
        return self.cls[0].schema if self.cls else ()


def _read_parameter(r: Reader, value: Any, path: str, p: Parameter):
    return r.param(
        value,
        path,
        p.shape,
        positive=p.constraint == "positive",
        nonnegative=p.constraint == "nonnegative",
        nonzero=p.constraint == "nonzero",
    )


def _getter(name: str) -> Callable[[Any], Any]:
    return lambda p: getattr(p, name)


def _fittable(schema: tuple[Declaration, ...]) -> dict[str, Callable[[Any], Any]]:
    return {p.name: _getter(p.name) for p in parameters(schema) if p.fittable}


def _point_kind(name: str, cls: type) -> Kind:
    """The kind of a primitive whose table is exactly its class's `schema`: one key per
    declaration, parameters a constant or a keyframe table, options a choice."""
    decls = cls.schema

    def read(r: Reader, t: dict, path: str, ctx: BuildContext):
        spec, ok = {}, True
        for d in decls:
            if d.name not in t:
                if isinstance(d, Parameter) and d.required:
                    r.problem(join(path, d.name), "missing (required)")
                    ok = False
                continue
            p = join(path, d.name)
            if isinstance(d, Option):
                v = r.choice(t[d.name], p, d.choices)
            else:
                v = _read_parameter(r, t[d.name], p, d)
            ok = ok and v is not BAD
            spec[d.name] = v
        return spec if ok else BAD

    def build(spec, ctx):
        kwargs = {k: (v if isinstance(v, str) else to_param(v)) for k, v in spec.items()}
        return cls(**kwargs)

    def save(obj, spec, ctx):
        out = {}
        for d in decls:
            v = getattr(obj, d.name)
            out[d.name] = v if isinstance(d, Option) else to_toml(v)
        return out

    keys = tuple(d.name for d in decls)
    return Kind(name, (cls,), keys, read, build, save, _fittable(decls))


# -- the spline flow -------------------------------------------------------------------------

_SPLINE_KEYS = ("control_points", "knots", "clamped", "closed")
_SPLINE_FLOW_KEYS = ("spline", *(d.name for d in SplineFlow.schema))


_FROM_TARGET_KEYS = ("from_target", "control_points")


def read_spline(r: Reader, value: Any, path: str, *, from_target: bool = False) -> dict | Any:
    """A `BSpline` table: control points and one of `knots`, `clamped`, `closed`; or (for
    a spline flow, `from_target=True`) `{ from_target = "name", control_points = n }`: a
    clamped curve fitted to that path target when the scene is built."""
    n0 = len(r.problems)
    if from_target and isinstance(value, dict) and "from_target" in value:
        t = r.table(value, path, _FROM_TARGET_KEYS, ("from_target",), what="a spline table")
        if t is BAD:
            return BAD
        name = r.string(t["from_target"], join(path, "from_target"))
        count = None
        if "control_points" in t:
            count = r.integer(
                t["control_points"],
                join(path, "control_points"),
                minimum=MIN_CONTROL_POINTS,
                maximum=MAX_CONTROL_POINTS,
            )
        if len(r.problems) > n0:
            return BAD
        return {
            "control_points": None,
            "knots": None,
            "mode": "clamped",
            "from_target": name,
            "count": count,
        }
    t = r.table(value, path, _SPLINE_KEYS, ("control_points",), what="a spline table")
    if t is BAD:
        return BAD
    cp = BAD
    if "control_points" in t:
        cp = r.array(t["control_points"], join(path, "control_points"), (None, 3), min_rows=4)
    clamped = r.boolean(t.get("clamped", False), join(path, "clamped"))
    closed = r.boolean(t.get("closed", False), join(path, "closed"))
    knots = None
    if "knots" in t:
        knots = r.array(t["knots"], join(path, "knots"), (None,))
        if knots is not BAD and cp is not BAD and knots.shape[0] != cp.shape[0] + 4:
            knots = r.problem(
                join(path, "knots"),
                f"expected {cp.shape[0] + 4} knots (number of control points + 4), got "
                f"{knots.shape[0]}",
            )
        if knots is not BAD and np.any(np.diff(knots) < 0):
            i = int(np.argmax(np.diff(knots) < 0))
            knots = r.problem(
                join(path, "knots"),
                f"expected non-decreasing knots, got knots[{i + 1}] = {knots[i + 1]:g} after "
                f"knots[{i}] = {knots[i]:g}",
            )
        if knots is not BAD and cp is not BAD and not knots[cp.shape[0]] > knots[3]:
            knots = r.problem(
                join(path, "knots"),
                f"expected a non-empty parameter domain [knots[3], knots[{cp.shape[0]}]], got "
                f"[{knots[3]:g}, {knots[cp.shape[0]]:g}]",
            )
    modes = [k for k in ("knots", "clamped", "closed") if k in t and t[k] is not False]
    if len(modes) > 1:
        r.problem(
            path, f"expected at most one of knots, clamped = true, closed = true, got {modes}"
        )
    if len(r.problems) > n0:
        return BAD
    mode = "knots" if knots is not None else "clamped" if clamped else "closed" if closed else None
    return {"control_points": cp, "knots": knots, "mode": mode}


def build_spline(spec: dict) -> BSpline:
    cp = jnp.asarray(spec["control_points"], float_dtype())
    if spec["mode"] == "knots":
        return BSpline(cp, jnp.asarray(spec["knots"], float_dtype()))
    return BSpline(cp, clamped=spec["mode"] == "clamped", closed=spec["mode"] == "closed")


def save_spline(spline: BSpline, mode: str | None) -> dict:
    out: dict[str, Any] = {"control_points": np.asarray(spline.control_points)}
    if mode == "knots":
        out["knots"] = np.asarray(spline.knots)
    elif mode == "clamped":
        out["clamped"] = True
    elif mode == "closed":
        out["closed"] = True
    return out


def _per_point(r: Reader, t: dict, key: str, path: str, n: int | None, default=None):
    if key not in t:
        if default is None:
            return None
        return np.asarray(default)
    v = t[key]
    p = join(path, key)
    if isinstance(v, list):
        shape = (None,) if n is None else (n,)
        arr = r.array(v, p, shape, what=f"a number or one number per control point ({n})")
    else:
        arr = r.number(v, p, what="a number or one number per control point")
        arr = arr if arr is BAD else np.asarray(arr)
    return arr


_SIGN_WORDS = {"positive": "positive values", "nonnegative": "values >= 0"}


def _signed(v: np.ndarray, constraint: str) -> bool:
    if constraint == "positive":
        return bool(np.all(v > 0))
    if constraint == "nonnegative":
        return bool(np.all(v >= 0))
    return True


def _read_spline_flow(r: Reader, t: dict, path: str, ctx: BuildContext):
    n0 = len(r.problems)
    spline = BAD
    if "spline" not in t:
        r.problem(join(path, "spline"), "missing (required): a table with control_points")
    else:
        spline = read_spline(r, t["spline"], join(path, "spline"), from_target=True)
    drawn = spline is not BAD and "from_target" in spline
    if spline is BAD:
        n = None
    elif drawn:
        n = spline["count"]
    else:
        n = spline["control_points"].shape[0]
    spec: dict[str, Any] = {"spline": spline}
    for d in SplineFlow.schema:
        key = join(path, d.name)
        if isinstance(d, Parameter):
            # Along a drawn target, what is not given is chosen from the path when it is
            # built.
            v = _per_point(r, t, d.name, path, n, default=None if drawn else d.default)
            if v is not None and v is not BAD and not _signed(v, d.constraint):
                r.problem(key, f"expected {_SIGN_WORDS[d.constraint]}, got {v.tolist()}")
        elif d.is_integer:
            # Chosen from the path along a drawn target, unless given.
            v = None
            if not (drawn and d.name not in t):
                top = min(d.choices.stop - 1, LIMITS[f"spline_flow.{d.name}"])
                v = r.integer(t.get(d.name, d.default), key, minimum=d.choices.start, maximum=top)
        else:
            v = r.choice(t.get(d.name, d.default), key, d.choices)
        spec[d.name] = v
    if len(r.problems) > n0:
        return BAD
    return spec


def _from_target(spec: dict, ctx: "BuildContext") -> None:
    """Fill in a drawn spline flow's control points (and strength and radius, unless
    given) from its target path; the reasons go to `spec["chosen"]`."""
    from ..._design._targets import PathTarget

    sp = spec["spline"]
    tgt = ctx.targets[sp["from_target"]]
    assert isinstance(tgt, PathTarget)
    if tgt.times is not None:
        times = np.asarray(tgt.times, float)
        duration = float(times[-1] - min(times[0], ctx.t0))
    elif tgt.window is not None:
        duration = tgt.window[1] - tgt.window[0]
    else:
        duration = ctx.n_steps * ctx.dt
    scalar = lambda v: None if v is None or np.ndim(v) else float(v)  # noqa: E731
    d = design_from_path(
        np.asarray(tgt.path, float),
        duration,
        seeds=np.asarray(tgt.seeds, float),
        control_points=sp["count"],
        strength=scalar(spec["strength"]),
        radius=scalar(spec["radius"]),
        order=spec["order"],
    )
    n = d["control_points"].shape[0]
    for key in ("strength", "radius"):
        v = spec[key]
        if v is not None and np.ndim(v) and np.shape(v) != (n,):
            raise ValueError(
                f"`{key}` has {np.size(v)} values, but the spline fitted to target "
                f"{sp['from_target']!r} has {n} control points; give one number"
            )
    sp["control_points"] = d["control_points"]
    if spec["strength"] is None:
        spec["strength"] = np.full((n,), d["strength"])
    if spec["radius"] is None:
        spec["radius"] = np.asarray(d["radius"])
    spec["order"] = d["order"]
    spec["chosen"] = (f"spline from target {sp['from_target']!r}:", *d["reasons"])


def _build_spline_flow(spec, ctx):
    dtype = float_dtype()
    if spec["spline"].get("from_target") is not None and spec["spline"]["control_points"] is None:
        _from_target(spec, ctx)
    extent = spec["axial_extent"]
    return SplineFlow(
        build_spline(spec["spline"]),
        strength=jnp.asarray(spec["strength"], dtype),
        radius=jnp.asarray(spec["radius"], dtype),
        axial_extent=None if extent is None else jnp.asarray(extent, dtype),
        order=spec["order"],
        profile=spec["profile"],
    )


def _save_spline_flow(obj: SplineFlow, spec, ctx):
    out: dict[str, Any] = {
        "strength": np.asarray(obj.strength),
        "radius": np.asarray(obj.radius),
    }
    radius, extent = np.asarray(obj.radius), np.asarray(obj.axial_extent)
    # Left out when it equals the radius, which is what an omitted axial_extent means.
    if radius.shape != extent.shape or not np.array_equal(radius, extent):
        out["axial_extent"] = extent
    out["order"] = obj.order
    out["profile"] = obj.profile
    out["spline"] = save_spline(obj.spline, spec["spline"]["mode"])
    return out


# -- imported lattices -----------------------------------------------------------------------

_OUTSIDE = ("clamp", "zero", "periodic")


def resolve(folder: Path, text: str) -> Path:
    """A path from a scene file: relative ones are relative to the scene's folder."""
    p = Path(text).expanduser()
    return p if p.is_absolute() else folder / p


def relative_to(folder: Path, target: Path, original: str) -> str:
    """How to write `target` in a scene file saved in `folder`."""
    if Path(original).expanduser().is_absolute():
        return original
    try:
        return Path(os.path.relpath(target.resolve(), folder.resolve())).as_posix()
    except ValueError:  # another drive on Windows
        return str(target.resolve())


def _read_imported(r: Reader, t: dict, path: str, ctx: BuildContext):
    from ..._io._npz import read_velocity_npz

    n0 = len(r.problems)
    file = None
    if "file" not in t:
        r.problem(join(path, "file"), "missing (required): the .npz file with the lattice")
    else:
        file = r.string(t["file"], join(path, "file"), "a file name (a string)")
    outside = r.choice(t.get("outside", "clamp"), join(path, "outside"), _OUTSIDE)
    if len(r.problems) > n0:
        return BAD
    resolved = resolve(ctx.folder, file)
    lattice, problems = read_velocity_npz(resolved)
    for p in problems:
        r.problem(join(path, "file"), p)
    if lattice is None:
        return BAD
    return {"file": file, "resolved": resolved, "outside": outside, "lattice": lattice}


def _build_imported(spec, ctx):
    from ..._grid._field import GridField
    from ..._grid._lattice import Grid

    lat = spec["lattice"]
    dtype = float_dtype()
    grid = Grid(
        jnp.asarray(lat.lower, dtype), jnp.asarray(lat.upper, dtype), lat.velocity.shape[-4:-1]
    )
    if lat.times is None:
        return GridField(grid, jnp.asarray(lat.velocity, dtype), outside=spec["outside"])
    # One lattice per time, blended linearly in time: weight j is the hat function that is
    # 1 at times[j] and 0 at the other keys (eq. 4.19 with c_j(t) piecewise linear).
    frames = [GridField(grid, jnp.asarray(v, dtype), outside=spec["outside"]) for v in lat.velocity]
    eye = np.eye(len(frames))
    weights = [
        Keyframes(jnp.asarray(lat.times, dtype), jnp.asarray(eye[j], dtype), "linear")
        for j in range(len(frames))
    ]
    return Superposition(frames, weights)


def _save_imported(obj, spec, ctx: SaveContext):
    return {
        "file": relative_to(ctx.folder, spec["resolved"], spec["file"]),
        "outside": spec["outside"],
    }


# -- stored simulation runs ------------------------------------------------------------------

_SIMULATED_KEYS = ("file", "outside", "time_interpolation", "method")


def _read_simulated(r: Reader, t: dict, path: str, ctx: BuildContext):
    from ..._simulate._field import METHODS, OUTSIDE_MODES, TIME_INTERPOLATIONS
    from ..._simulate._import import read_simulation_npz, record_to_field

    n0 = len(r.problems)
    file = None
    if "file" not in t:
        r.problem(join(path, "file"), "missing (required): the .npz file with the run")
    else:
        file = r.string(t["file"], join(path, "file"), "a file name (a string)")
    # Options left out keep the file's own (None here, so saving writes only what was given).
    choices = {"outside": OUTSIDE_MODES, "time_interpolation": TIME_INTERPOLATIONS}
    choices["method"] = METHODS
    options = {k: r.choice(t[k], join(path, k), c) if k in t else None for k, c in choices.items()}
    if len(r.problems) > n0:
        return BAD
    resolved = resolve(ctx.folder, file)
    record, problems = read_simulation_npz(resolved)
    for p in problems:
        r.problem(join(path, "file"), p)
    if record is None:
        return BAD
    try:
        # Built once here, so problems of the combination (curl on a node record) are
        # reported with the others before anything is jitted.
        record_to_field(record, **options)
    except ValueError as e:
        return r.problem(path, str(e))
    return {"file": file, "resolved": resolved, "record": record, **options}


def _build_simulated(spec, ctx):
    from ..._simulate._import import record_to_field

    options = {k: spec[k] for k in ("outside", "time_interpolation", "method")}
    return record_to_field(spec["record"], **options)


def _save_simulated(obj, spec, ctx: SaveContext):
    out: dict[str, Any] = {"file": relative_to(ctx.folder, spec["resolved"], spec["file"])}
    for k in ("outside", "time_interpolation", "method"):
        if spec[k] is not None:
            out[k] = spec[k]
    return out


# -- turbulence ------------------------------------------------------------------------------

_SOURCE_KEYS = (
    "region",
    "rate",
    "lifetime",
    "radius",
    "strength",
    "spectrum",
    "axis",
    "growth",
    "fade_in",
    "fade_out",
    "start",
    "stop",
)


def _read_distribution(r: Reader, v: Any, path: str, positive: bool):
    if not isinstance(v, dict):
        return r.number(
            v,
            path,
            positive=positive,
            what=(
                "a positive number or a distribution table"
                if positive
                else "a number or a distribution table"
            ),
        )
    kind = v.get("kind")
    if kind == "uniform":
        t = r.table(v, path, ("kind", "low", "high"), ("low", "high"))
        if t is BAD:
            return BAD
        lo = r.number(t.get("low"), join(path, "low")) if "low" in t else BAD
        hi = r.number(t.get("high"), join(path, "high")) if "high" in t else BAD
        if lo is not BAD and hi is not BAD and not lo <= hi:
            return r.problem(path, f"expected low <= high, got low = {lo:g}, high = {hi:g}")
        if lo is not BAD and positive and not lo > 0:
            return r.expected(join(path, "low"), "a positive number", t["low"])
        return BAD if is_bad(lo, hi) else ("uniform", lo, hi)
    if kind == "lognormal":
        t = r.table(v, path, ("kind", "median", "sigma"), ("median", "sigma"))
        if t is BAD:
            return BAD
        med = r.number(t["median"], join(path, "median"), positive=True) if "median" in t else BAD
        sig = r.number(t["sigma"], join(path, "sigma"), nonnegative=True) if "sigma" in t else BAD
        return BAD if is_bad(med, sig) else ("lognormal", med, sig)
    return r.expected(join(path, "kind"), '"uniform" or "lognormal"', kind)


def _read_region(r: Reader, v: Any, path: str):
    if not isinstance(v, dict):
        return r.expected(path, 'a region table { kind = "point" | "sphere" | "box", ... }', v)
    kind = r.choice(v.get("kind"), join(path, "kind"), ("point", "sphere", "box"))
    if kind is BAD:
        return BAD
    keys = {"point": ("position",), "sphere": ("center", "radius"), "box": ("lower", "upper")}
    t = r.table(v, path, ("kind", *keys[kind]), keys[kind])
    if t is BAD:
        return BAD
    out = {"kind": kind}
    for k in keys[kind]:
        if k not in t:
            return BAD
        if k == "radius":
            out[k] = r.number(t[k], join(path, k), positive=True)
        else:
            out[k] = r.array(t[k], join(path, k), (3,))
    if any(x is BAD for x in out.values()):
        return BAD
    if kind == "box" and not np.all(out["lower"] < out["upper"]):
        return r.problem(
            path,
            f"expected lower < upper on every axis, got lower "
            f"{out['lower'].tolist()} and upper {out['upper'].tolist()}",
        )
    return out


def _read_source(r: Reader, v: Any, path: str):
    n0 = len(r.problems)
    t = r.table(v, path, _SOURCE_KEYS, ("region", "rate"), what="a turbulent source table")
    if t is BAD:
        return BAD
    spec: dict[str, Any] = {}
    if "region" in t:
        spec["region"] = _read_region(r, t["region"], join(path, "region"))
    if "rate" in t:
        spec["rate"] = r.param(t["rate"], join(path, "rate"), (), nonnegative=True)
    spec["lifetime"] = _read_distribution(r, t.get("lifetime", 1.0), join(path, "lifetime"), True)
    if "spectrum" in t:
        st = r.table(
            t["spectrum"],
            join(path, "spectrum"),
            ("k_min", "k_max", "velocity", "exponent"),
            ("k_min", "k_max"),
        )
        if st is not BAD:
            spectrum = {
                k: r.number(st[k], join(join(path, "spectrum"), k), positive=k != "exponent")
                for k in ("k_min", "k_max", "velocity", "exponent")
                if k in st
            }
            spec["spectrum"] = spectrum
        if "radius" in t or "strength" in t:
            r.problem(path, "expected either spectrum or radius and strength, got both")
    else:
        for k in ("radius", "strength"):
            if k not in t:
                r.problem(join(path, k), "missing (required unless a spectrum is given)")
            else:
                spec[k] = _read_distribution(r, t[k], join(path, k), k == "radius")
    if "axis" in t:
        a = t["axis"]
        if isinstance(a, dict):
            at = r.table(a, join(path, "axis"), ("mean", "concentration", "symmetric"))
            if at is not BAD:
                if "mean" in at:
                    r.array(at["mean"], join(path, "axis.mean"), (3,))
                if "concentration" in at:
                    r.number(
                        at["concentration"], join(path, "axis.concentration"), nonnegative=True
                    )
                if "symmetric" in at:
                    r.boolean(at["symmetric"], join(path, "axis.symmetric"))
        else:
            r.array(a, join(path, "axis"), (3,), what="a vector [x, y, z] or an axis table")
    for k, kw in (
        ("growth", {"positive": True}),
        ("fade_in", {"nonnegative": True}),
        ("fade_out", {"nonnegative": True}),
        ("start", {}),
        ("stop", {"allow_inf": True}),
    ):
        if k in t:
            r.number(t[k], join(path, k), **kw)
    if len(r.problems) > n0:
        return BAD
    return t


def _make_distribution(v):
    from ..._turbulence import LogNormal, UniformRange

    if isinstance(v, tuple):
        kind, a, b = v
        return UniformRange(a, b) if kind == "uniform" else LogNormal(a, b)
    return v


def _make_source(t: dict):
    from ..._field._regions import Box, Sphere
    from ..._turbulence import AxisDistribution, KolmogorovSpectrum, TurbulentSource

    dtype = float_dtype()
    r = Reader("")
    reg = _read_region(r, t["region"], "region")
    if reg["kind"] == "point":
        region = jnp.asarray(reg["position"], dtype)
    elif reg["kind"] == "sphere":
        region = Sphere(jnp.asarray(reg["center"], dtype), jnp.asarray(reg["radius"], dtype))
    else:
        region = Box(jnp.asarray(reg["lower"], dtype), jnp.asarray(reg["upper"], dtype))
    kw: dict[str, Any] = {}
    if "spectrum" in t:
        kw["spectrum"] = KolmogorovSpectrum(**{k: float(v) for k, v in t["spectrum"].items()})
    else:
        kw["radius"] = _make_distribution(_read_distribution(r, t["radius"], "", True))
        kw["strength"] = _make_distribution(_read_distribution(r, t["strength"], "", False))
    if "axis" in t:
        a = t["axis"]
        kw["axis"] = AxisDistribution(**a) if isinstance(a, dict) else jnp.asarray(a, dtype)
    for k in ("growth", "fade_in", "fade_out", "start", "stop"):
        if k in t:
            kw[k] = float(t[k])
    rate = r.param(t["rate"], "rate", ())
    lifetime = _make_distribution(_read_distribution(r, t.get("lifetime", 1.0), "", True))
    return TurbulentSource(region, to_param(rate), lifetime, **kw)


_TURBULENCE_KEYS = ("sources", "seed", "capacity", "carried", "interpolate")


def _read_turbulence(r: Reader, t: dict, path: str, ctx: BuildContext):
    n0 = len(r.problems)
    sources = t.get("sources")
    if sources is None:
        r.problem(join(path, "sources"), "missing (required): a list of turbulent sources")
    elif not isinstance(sources, list) or not sources:
        r.expected(join(path, "sources"), "a non-empty list of source tables", sources)
    else:
        for j, s in enumerate(sources):
            _read_source(r, s, join(join(path, "sources"), j))
    r.seed(t.get("seed", 0), join(path, "seed"))
    r.integer(
        t.get("capacity", 256),
        join(path, "capacity"),
        minimum=1,
        maximum=LIMITS["turbulence.capacity"],
    )
    r.boolean(t.get("carried", True), join(path, "carried"))
    r.boolean(t.get("interpolate", True), join(path, "interpolate"))
    if len(r.problems) > n0:
        return BAD
    return {k: t[k] for k in _TURBULENCE_KEYS if k in t}


def _build_turbulence(spec, ctx: BuildContext):
    import jax.random as jr

    from ..._turbulence import TurbulentFlow, simulate_turbulence

    sources = [_make_source(s) for s in spec["sources"]]
    mean = ctx.mean_field if spec.get("carried", True) else None
    states = simulate_turbulence(
        sources,
        mean,
        jr.PRNGKey(int(spec.get("seed", 0))),
        ctx.t0,
        ctx.dt,
        max(int(ctx.n_steps), 1),
        capacity=int(spec.get("capacity", 256)),
    )
    return TurbulentFlow(states, interpolate=bool(spec.get("interpolate", True)))


def _inline(v):
    if isinstance(v, dict):
        return Inline({k: _inline(x) for k, x in v.items()})
    if isinstance(v, list):
        return [_inline(x) for x in v]
    return v


def _save_turbulence(obj, spec, ctx):
    out = {k: v for k, v in spec.items() if k != "sources"}
    out["sources"] = [{k: _inline(v) for k, v in s.items()} for s in spec["sources"]]
    return out


# -- the registry ----------------------------------------------------------------------------


def _registry() -> dict[str, Kind]:
    kinds = [
        _point_kind("uniform", Uniform),
        _point_kind("source", Source),
        _point_kind("sink", Sink),
        _point_kind("dipole", Dipole),
        _point_kind("line_vortex", LineVortex),
        _point_kind("directed_flow", DirectedFlow),
        Kind(
            "spline_flow",
            (SplineFlow,),
            _SPLINE_FLOW_KEYS,
            _read_spline_flow,
            _build_spline_flow,
            _save_spline_flow,
            {
                "control_points": lambda p: p.spline.control_points,
                **_fittable(SplineFlow.schema),
            },
        ),
        Kind("imported", (), ("file", "outside"), _read_imported, _build_imported, _save_imported),
        Kind(
            "simulated",
            (SimulatedField,),
            _SIMULATED_KEYS,
            _read_simulated,
            _build_simulated,
            _save_simulated,
        ),
        _point_kind("vortex_blob", VortexBlob),
        Kind(
            "turbulence",
            (),
            _TURBULENCE_KEYS,
            _read_turbulence,
            _build_turbulence,
            _save_turbulence,
            needs_mean=True,
        ),
    ]
    return {k.name: k for k in kinds}


KINDS: dict[str, Kind] = _registry()
