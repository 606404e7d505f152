"""Targets, seeds, regions and regularizers of a scene file: reading and building.

Their tables are saved back exactly as they were read (a fit never changes them), so only
reading and building live here.
"""

import math
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np

from ..._design._targets import (
    AvoidTarget,
    KineticEnergy,
    Magnitude,
    PathTarget,
    ReachTarget,
    Smoothness,
)
from ..._field._regions import Box, Sphere
from ._kinds import build_spline, float_dtype, read_spline
from ._limits import LIMITS
from ._read import BAD, Reader, is_bad, join

# -- seeds -----------------------------------------------------------------------------------

_SEED_SHAPES = {
    "disc": (("center", "normal", "radius", "count"), ("seed",)),
    "sphere": (("center", "radius", "count"), ("seed",)),
    "box": (("lower", "upper", "count"), ("seed",)),
}


def read_seeds(r: Reader, v: Any, path: str) -> np.ndarray | Any:
    """Seeds: a list of points, or `{kind = "disc" | "sphere" | "box", ..., count, seed}`."""
    if isinstance(v, list):
        return r.array(v, path, (None, 3))
    if not isinstance(v, dict):
        return r.expected(path, 'a list of points or a seed table { kind = "disc", ... }', v)
    kind = r.choice(v.get("kind"), join(path, "kind"), tuple(_SEED_SHAPES))
    if kind is BAD:
        return BAD
    required, optional = _SEED_SHAPES[kind]
    t = r.table(v, path, ("kind", *required, *optional), required)
    if t is BAD or any(k not in t for k in required):
        return BAD
    n0 = len(r.problems)
    vals: dict[str, Any] = {}
    for k in required + optional:
        if k not in t:
            continue
        p = join(path, k)
        if k in ("center", "normal", "lower", "upper"):
            vals[k] = r.array(t[k], p, (3,))
        elif k == "radius":
            vals[k] = r.number(t[k], p, positive=True)
        elif k == "count":
            vals[k] = r.integer(t[k], p, minimum=1, maximum=LIMITS["seeds.count"])
        else:
            vals[k] = r.seed(t[k], p)
    if kind == "disc" and vals.get("normal") is not BAD and not np.any(vals["normal"] != 0):
        r.problem(join(path, "normal"), "expected a nonzero vector, got [0, 0, 0]")
    if kind == "box" and not is_bad(vals["lower"], vals["upper"]):
        if not np.all(vals["lower"] < vals["upper"]):
            r.problem(path, "expected lower < upper on every axis")
    if len(r.problems) > n0:
        return BAD
    return generate_seeds(kind, **vals)


def _basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = normal / np.linalg.norm(normal)
    helper = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def generate_seeds(kind: str, *, count: int, seed: int = 0, **shape) -> np.ndarray:
    """Seeds drawn uniformly from a disc, ball or box with NumPy's PCG64 generator.

    Deterministic for a given `seed`: the same table always gives the same points.
    """
    rng = np.random.Generator(np.random.PCG64(seed))
    u = rng.random((count, 3))
    if kind == "disc":
        e1, e2 = _basis(np.asarray(shape["normal"], float))
        r = shape["radius"] * np.sqrt(u[:, 0])
        a = 2 * np.pi * u[:, 1]
        return shape["center"] + r[:, None] * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
    if kind == "sphere":
        z = 2 * u[:, 0] - 1
        a = 2 * np.pi * u[:, 1]
        rho = np.sqrt(np.maximum(1 - z * z, 0.0))
        d = np.stack([rho * np.cos(a), rho * np.sin(a), z], axis=1)
        return shape["center"] + shape["radius"] * np.cbrt(u[:, 2])[:, None] * d
    lower, upper = shape["lower"], shape["upper"]
    return lower + u * (upper - lower)


# -- regions ---------------------------------------------------------------------------------


def read_region(r: Reader, v: Any, path: str) -> Any:
    """`{kind = "box", lower, upper}` or `{kind = "sphere", center, radius}`."""
    if not isinstance(v, dict):
        return r.expected(path, 'a region table { kind = "box" | "sphere", ... }', v)
    kind = r.choice(v.get("kind"), join(path, "kind"), ("box", "sphere"))
    if kind is BAD:
        return BAD
    if kind == "box":
        t = r.table(v, path, ("kind", "lower", "upper"), ("lower", "upper"))
        if t is BAD or "lower" not in t or "upper" not in t:
            return BAD
        lo = r.array(t["lower"], join(path, "lower"), (3,))
        hi = r.array(t["upper"], join(path, "upper"), (3,))
        if is_bad(lo, hi):
            return BAD
        if not np.all(lo < hi):
            return r.problem(
                path,
                f"expected lower < upper on every axis, got lower {lo.tolist()} and "
                f"upper {hi.tolist()}",
            )
        dtype = float_dtype()
        return Box(jnp.asarray(lo, dtype), jnp.asarray(hi, dtype))
    t = r.table(v, path, ("kind", "center", "radius"), ("center", "radius"))
    if t is BAD or "center" not in t or "radius" not in t:
        return BAD
    c = r.array(t["center"], join(path, "center"), (3,))
    rad = r.number(t["radius"], join(path, "radius"), positive=True)
    if is_bad(c, rad):
        return BAD
    dtype = float_dtype()
    return Sphere(jnp.asarray(c, dtype), jnp.asarray(rad, dtype))


# -- targets ---------------------------------------------------------------------------------

_TARGET_KEYS = {
    "path": (
        "kind",
        "name",
        "path",
        "seeds",
        "times",
        "window",
        "weight",
        "coverage",
        "coverage_samples",
        "size",
    ),
    "reach": ("kind", "name", "region", "seeds", "time", "weight"),
    "avoid": ("kind", "name", "region", "seeds", "margin", "weight"),
}
_TARGET_REQUIRED = {
    "path": ("path", "seeds"),
    "reach": ("region", "seeds"),
    "avoid": ("region", "seeds"),
}


def read_path(r: Reader, v: Any, path: str) -> np.ndarray | Any:
    """A path: a polyline (list of points) or a spline table with `samples`."""
    if isinstance(v, list):
        return r.array(v, path, (None, 3), min_rows=2)
    if not isinstance(v, dict):
        return r.expected(path, "a list of points or a spline table", v)
    samples = v.get("samples", 64)
    spline = read_spline(r, {k: x for k, x in v.items() if k != "samples"}, path)
    n = r.integer(samples, join(path, "samples"), minimum=2, maximum=LIMITS["path.samples"])
    if is_bad(spline, n):
        return BAD
    curve = build_spline(spline)
    lo, hi = (float(x) for x in curve.domain)
    return np.asarray(curve.evaluate(jnp.linspace(lo, hi, n)), dtype=float)


def read_target(r: Reader, v: Any, path: str, t_end: float) -> Any:
    if not isinstance(v, dict):
        return r.expected(path, "a target table", v)
    kind = r.choice(v.get("kind"), join(path, "kind"), tuple(_TARGET_KEYS))
    if kind is BAD:
        return BAD
    n0 = len(r.problems)
    t = r.table(v, path, _TARGET_KEYS[kind], _TARGET_REQUIRED[kind])
    if t is BAD:
        return BAD
    name = r.string(t.get("name", kind), join(path, "name"))
    seeds = read_seeds(r, t["seeds"], join(path, "seeds")) if "seeds" in t else BAD
    weight = r.number(t.get("weight", 1.0), join(path, "weight"), nonnegative=True)
    kw: dict[str, Any] = {}
    if kind == "path":
        poly = read_path(r, t["path"], join(path, "path")) if "path" in t else BAD
        if "times" in t:
            k = None if poly is BAD else poly.shape[0]
            times = r.array(
                t["times"], join(path, "times"), (k,), what=f"one time per path point ({k})"
            )
            if times is not BAD and np.any(np.diff(times) <= 0):
                r.problem(join(path, "times"), "expected strictly increasing times")
            elif times is not BAD and times[-1] > t_end + 1e-9:
                r.problem(
                    join(path, "times"),
                    f"expected times up to the end of the simulated "
                    f"interval ({t_end:g} s), got {times[-1]:g}",
                )
            kw["times"] = times
        if "window" in t:
            w = r.array(t["window"], join(path, "window"), (2,), what="[t_start, t_end]")
            if w is not BAD and not w[0] < w[1]:
                r.problem(join(path, "window"), f"expected t_start < t_end, got {w.tolist()}")
            kw["window"] = w if w is BAD else (float(w[0]), float(w[1]))
        if "coverage" in t:
            kw["coverage"] = r.number(t["coverage"], join(path, "coverage"), nonnegative=True)
        if "coverage_samples" in t:
            kw["coverage_samples"] = r.integer(
                t["coverage_samples"],
                join(path, "coverage_samples"),
                minimum=2,
                maximum=LIMITS["coverage_samples"],
            )
        if "size" in t:
            kw["size"] = r.number(t["size"], join(path, "size"), positive=True)
        if len(r.problems) > n0:
            return BAD
        return PathTarget(poly, jnp.asarray(seeds, float_dtype()), weight=weight, name=name, **kw)
    region = read_region(r, t["region"], join(path, "region")) if "region" in t else BAD
    if kind == "reach":
        time = None
        if "time" in t:
            time = r.number(t["time"], join(path, "time"))
            if time is not BAD and time > t_end + 1e-9:
                r.problem(
                    join(path, "time"),
                    f"expected a time up to the end of the simulated "
                    f"interval ({t_end:g} s), got {time:g}",
                )
        if len(r.problems) > n0:
            return BAD
        return ReachTarget(
            region, jnp.asarray(seeds, float_dtype()), time, weight=weight, name=name
        )
    margin = r.number(t.get("margin", 0.0), join(path, "margin"), nonnegative=True)
    if len(r.problems) > n0:
        return BAD
    return AvoidTarget(region, jnp.asarray(seeds, float_dtype()), margin, weight=weight, name=name)


# -- regularizers ----------------------------------------------------------------------------

_REG_KEYS = {
    "smoothness": ("kind", "primitive", "parameter", "weight"),
    "magnitude": ("kind", "primitive", "parameter", "weight", "reference"),
    "kinetic_energy": ("kind", "points", "t", "weight"),
}
_REG_REQUIRED = {
    "smoothness": ("primitive",),
    "magnitude": ("primitive", "parameter"),
    "kinetic_energy": ("points",),
}


def read_regularizer(
    r: Reader,
    v: Any,
    path: str,
    getter: Callable[[str, str, str], Callable | Any],
) -> Any:
    """`getter(primitive, parameter, path)` returns the `where` function of a parameter
    (or `BAD`, having recorded the problem)."""
    if not isinstance(v, dict):
        return r.expected(path, "a regularizer table", v)
    kind = r.choice(v.get("kind"), join(path, "kind"), tuple(_REG_KEYS))
    if kind is BAD:
        return BAD
    t = r.table(v, path, _REG_KEYS[kind], _REG_REQUIRED[kind])
    if t is BAD or any(k not in t for k in _REG_REQUIRED[kind]):
        return BAD
    n0 = len(r.problems)
    weight = r.number(t.get("weight", 1.0), join(path, "weight"), nonnegative=True)
    if kind == "kinetic_energy":
        pts = t["points"]
        if isinstance(pts, dict):
            g = r.table(
                pts,
                join(path, "points"),
                ("kind", "lower", "upper", "shape"),
                ("kind", "lower", "upper", "shape"),
            )
            if g is BAD or any(k not in g for k in ("kind", "lower", "upper", "shape")):
                return BAD
            r.choice(g["kind"], join(path, "points.kind"), ("grid",))
            lo = r.array(g["lower"], join(path, "points.lower"), (3,))
            hi = r.array(g["upper"], join(path, "points.upper"), (3,))
            shape = g["shape"]
            if not (isinstance(shape, list) and len(shape) == 3):
                r.expected(join(path, "points.shape"), "three integers >= 1 [nx, ny, nz]", shape)
            else:
                for i, s in enumerate(shape):
                    r.integer(
                        s,
                        join(join(path, "points.shape"), i),
                        minimum=1,
                        maximum=LIMITS["kinetic_energy.shape"],
                    )
            if len(r.problems) == n0 and math.prod(shape) > LIMITS["kinetic_energy.points"]:
                r.problem(
                    join(path, "points.shape"),
                    f"expected at most {LIMITS['kinetic_energy.points']:,} grid points, got "
                    f"{math.prod(shape):,} (docs/scene-format.md, Limits)",
                )
            if len(r.problems) > n0:
                return BAD
            axes = [np.linspace(lo[i], hi[i], shape[i]) for i in range(3)]
            points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        else:
            points = r.array(pts, join(path, "points"), (None, 3))
        tt = r.number(t.get("t", 0.0), join(path, "t"))
        if len(r.problems) > n0:
            return BAD
        return KineticEnergy(jnp.asarray(points, float_dtype()), tt, weight)
    prim = r.string(t["primitive"], join(path, "primitive"), "a primitive name")
    param = t.get("parameter", "control_points")
    param = r.string(param, join(path, "parameter"), "a parameter name")
    reference = 0.0
    if kind == "magnitude":
        reference = r.number(t.get("reference", 0.0), join(path, "reference"))
    if len(r.problems) > n0:
        return BAD
    where = getter(prim, param, path)
    if where is BAD:
        return BAD
    if kind == "smoothness":
        return Smoothness(where, weight)
    return Magnitude(where, weight, reference)


# -- emitters --------------------------------------------------------------------------------

_EMITTER_COMMON = ("rate", "lifetime", "lifetime_spread", "start", "stop")
_EMITTER_KEYS = {
    "point": ("position",),
    "disc": ("center", "normal", "radius"),
    "sphere": ("center", "radius", "surface"),
    "mesh": ("file", "up"),
}


def read_emitter(r: Reader, v: Any, path: str, folder) -> Any:
    """An emitter table: `{kind = "point" | "disc" | "sphere" | "mesh", rate, ...}`."""
    from ..._advect._emitters import DiscEmitter, MeshEmitter, PointEmitter, SphereEmitter
    from ._kinds import resolve, to_param
    from ._output import MESH_UP

    if not isinstance(v, dict):
        return r.expected(path, "an emitter table", v)
    kind = r.choice(v.get("kind"), join(path, "kind"), tuple(_EMITTER_KEYS))
    if kind is BAD:
        return BAD
    own = _EMITTER_KEYS[kind]
    required = tuple(k for k in own if k not in ("surface", "up")) + ("rate",)
    t = r.table(v, path, ("kind", "name", *own, *_EMITTER_COMMON), required)
    if t is BAD or any(k not in t for k in required):
        return BAD
    n0 = len(r.problems)
    if "name" in t:
        r.string(t["name"], join(path, "name"))
    kw: dict[str, Any] = {}
    kw["rate"] = r.number(
        t["rate"],
        join(path, "rate"),
        nonnegative=True,
        maximum=LIMITS["emitters.rate"],
        what="a number of particles per second >= 0",
    )
    if "lifetime" in t:
        kw["lifetime"] = r.number(
            t["lifetime"], join(path, "lifetime"), positive=True, allow_inf=True
        )
    if "lifetime_spread" in t:
        x = r.number(t["lifetime_spread"], join(path, "lifetime_spread"), nonnegative=True)
        if x is not BAD and x > 1:
            x = r.expected(join(path, "lifetime_spread"), "a number in [0, 1]", x)
        kw["lifetime_spread"] = x
    if "start" in t:
        kw["start"] = r.number(t["start"], join(path, "start"))
    if "stop" in t:
        kw["stop"] = r.number(t["stop"], join(path, "stop"), allow_inf=True)
    for k in own:
        if k not in t:
            continue
        p = join(path, k)
        if k in ("position", "center", "normal"):
            kw[k] = r.param(t[k], p, (3,))
        elif k == "radius":
            kw[k] = r.param(t[k], p, (), nonnegative=True)
        elif k == "surface":
            kw[k] = r.boolean(t[k], p)
        elif k == "up":
            # The mesh file's up axis; by default its format's (OBJ Y-up, PLY Z-up).
            kw[k] = r.choice(t[k], p, MESH_UP)
        else:
            kw[k] = r.string(t[k], p, "a mesh file name (.obj or .ply)")
    if kind == "disc" and isinstance(kw.get("normal"), np.ndarray) and not np.any(kw["normal"]):
        r.problem(join(path, "normal"), "expected a nonzero vector, got [0, 0, 0]")
    if len(r.problems) > n0:
        return BAD
    if kind == "mesh":
        from ..._mesh import load_mesh

        file = resolve(folder, kw.pop("file"))
        try:
            kw["mesh"] = load_mesh(file, up=kw.pop("up", None))
        except (ValueError, FileNotFoundError) as e:
            return r.problem(join(path, "file"), str(e))
    cls = {
        "point": PointEmitter,
        "disc": DiscEmitter,
        "sphere": SphereEmitter,
        "mesh": MeshEmitter,
    }[kind]
    args = {k: (x if isinstance(x, bool) or k == "mesh" else to_param(x)) for k, x in kw.items()}
    try:
        return cls(**args)
    except ValueError as e:
        return r.problem(path, str(e))
