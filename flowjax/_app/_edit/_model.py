"""The editor's model: a scene document with undo and redo, rebuilt and checked on every edit.

The document (the nested dicts and lists of a scene file) is the single source of truth:
every edit changes a copy of it, the copy is read back with the scene reader (so an edit
is checked exactly as `flowjax check` checks a file), and only a copy that reads back
cleanly replaces the current one. Undo and redo keep whole documents, which are small.

Every primitive and emitter of the document has a name (the model gives one to those
that the file leaves unnamed), and a path may name one instead of giving its index:
`("primitives", "spring", "strength")`. The editor's controls address them so, because
an index changes when something before it is deleted while an edit waits its turn.
"""

import contextlib
import copy
import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..._field._schema import Option, Parameter
from .._scene._kinds import KINDS, float_dtype
from .._scene._read import SceneError, describe, is_number
from .._scene._scene import Scene, _load_document, load_scene, save_scene, scene_document

Key = str | int
DocPath = tuple[Key, ...]


class EditError(ValueError):
    """An edit that the scene format rejects; the scene is left as it was.

    `problems` holds every problem, each as `key.path: what was expected, what was found`.
    """

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


def plain(value: Any) -> Any:
    """A value as plain Python data (what `tomllib` gives): NumPy arrays and scalars
    become lists and numbers, exactly (float32 values are exact in a Python float)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if hasattr(value, "__array__") and not isinstance(value, str | bytes):
        return plain(np.asarray(value))
    return value


def describe_path(path: DocPath) -> str:
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else str(k))
    return out


def _lookup(doc: Any, path: DocPath) -> Any:
    node = doc
    for i, k in enumerate(path):
        try:
            node = node[k]
        except (KeyError, IndexError, TypeError):
            raise EditError(
                [f"{describe_path(path)}: no such entry ({describe_path(path[: i + 1])})"]
            ) from None
    return node


def _resolve(doc: Any, path: DocPath) -> DocPath:
    """`path` with every name of a table in a list (`("primitives", "spring", ...)`)
    replaced by that table's index in `doc`, so that the edit lands on the table that
    has the name now."""
    node, out = doc, []
    for k in path:
        if isinstance(node, list) and isinstance(k, str):
            i = _named_index(node, k)
            if i is None:
                raise EditError([f"{describe_path(tuple(out))}: nothing named {k!r}"])
            k = i
        out.append(k)
        try:
            node = node[k]
        except (KeyError, IndexError, TypeError):
            node = None  # `_lookup` reports a path that leads nowhere
    return tuple(out)


def _named_index(tables: list, name: str) -> int | None:
    for i, t in enumerate(tables):
        if isinstance(t, dict) and t.get("name") == name:
            return i
    return None


def _name_tables(doc: dict) -> None:
    # A primitive gets the name the scene reader gives it (its kind and index), so the
    # editor shows the names `flowjax check` reports; an emitter `emitter` and a
    # number. An emitter name used twice (the format does not forbid it) is made
    # unique, so that a name addresses one emitter.
    prims = doc.get("primitives")
    if isinstance(prims, list):
        for i, p in enumerate(prims):
            if isinstance(p, dict) and "name" not in p and isinstance(p.get("kind"), str):
                p["name"] = f"{p['kind']}{i}"
    ems = doc.get("emitters")
    if not isinstance(ems, list):
        return
    seen: set = set()
    taken = {e.get("name") for e in ems if isinstance(e, dict)}
    for e in ems:
        if not isinstance(e, dict):
            continue
        name = e.get("name")
        if name is None or name in seen:
            stem = "emitter" if name is None else str(name)
            k = 0 if name is None else 2
            while f"{stem}{k}" in taken:
                k += 1
            name = e["name"] = f"{stem}{k}"
            taken.add(name)
        seen.add(name)


def _fits(x: float) -> bool:
    # Whether a finite Python float stays finite in the dtype the scene's arrays take.
    with np.errstate(over="ignore"):
        return bool(np.isfinite(np.asarray(x, np.dtype(float_dtype()))))


def _range_problems(value: Any, path: DocPath) -> list[str]:
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _range_problems(v, (*path, k))]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in _range_problems(v, (*path, i))]
    if isinstance(value, float) and math.isfinite(value) and not _fits(value):
        return [f"{describe_path(path)}: {_range_words()}, got {describe(value)}"]
    return []


def _range_words() -> str:
    dtype = np.dtype(float_dtype())
    return f"expected a number that {dtype.name} holds (|x| <= {float(np.finfo(dtype).max):.4g})"


def check_number(value: Any, where: str) -> float:
    """`value` as a float, or [`EditError`][] naming `where`: booleans and strings are
    not numbers, and a number must be finite, and stay finite in the dtype the scene's
    arrays take (float32, unless JAX runs with x64): `1e308` is refused, not made
    infinite. (The editor checks every number a page sends with this.)"""
    if not is_number(value):
        found = "null" if value is None else describe(value)
        raise EditError([f"{where}: expected a number, got {found}"])
    try:
        x = float(value)
    except OverflowError:  # an integer beyond any float
        x = math.inf
    if not math.isfinite(x):
        raise EditError([f"{where}: expected a finite number, got {describe(value)}"])
    if not _fits(x):
        raise EditError([f"{where}: {_range_words()}, got {describe(value)}"])
    return x


@dataclasses.dataclass(frozen=True)
class Control:
    """One editable value of a primitive or emitter, as the editor shows it.

    - `path`: where it lives in the scene document.
    - `label`: the key's name.
    - `kind`: `"scalar"`, `"vector"` (3 numbers), `"list"` (one number per control
      point), `"integer"`, `"choice"` or `"keyframes"` (read-only in the editor).
    - `value`: its current value; `choices`: for `"choice"`.
    - `positive`, `nonnegative`: the sign the scene format requires.
    - `editor_range`: `(low, high)` for the slider, as the primitive's schema declares
      it, or `None` for the editor's own choice.
    """

    path: DocPath
    label: str
    kind: str
    value: Any
    choices: tuple[str, ...] = ()
    positive: bool = False
    nonnegative: bool = False
    editor_range: tuple[float, float] | None = None


def _value_kind(value: Any, shape: tuple[int, ...]) -> str:
    if isinstance(value, dict):
        return "keyframes"
    if shape == (3,):
        return "vector"
    if isinstance(value, list):
        return "list"
    return "scalar"


# Defaults for a primitive added from the editor: a small, valid table of each kind,
# placed at `at`, so the animator sees it at once and then shapes it. The point kinds'
# come from their classes' schemas (`Parameter.new`).
def new_primitive(kind: str, name: str, at: Sequence[float] = (0.0, 0.0, 0.0)) -> dict:
    """A new primitive table of `kind` named `name`, centred at `at`.

    Point primitives get their schema's `new` values (a unit strength, a small core),
    with positions at `at`; spline flows four control points along `+x`; turbulence
    one source at `at`.
    """
    x, y, z = (float(v) for v in at)
    p = [x, y, z]
    if kind == "spline_flow":
        table = _new_values(KINDS[kind].schema, p)
        table["spline"] = {
            "control_points": [[x + 0.5 * i, y, z] for i in range(4)],
            "clamped": True,
        }
    elif kind == "turbulence":
        table = {
            "sources": [
                {
                    "region": {"kind": "sphere", "center": p, "radius": 0.3},
                    "rate": 10.0,
                    "lifetime": 1.0,
                    "radius": 0.1,
                    "strength": 0.5,
                }
            ],
            "capacity": 64,
        }
    elif kind in NEW_KINDS:
        table = _new_values(KINDS[kind].schema, p)
    else:
        raise EditError([f"kind: expected one of {', '.join(sorted(NEW_KINDS))}, got {kind!r}"])
    return {"name": name, "kind": kind, "weight": 1.0, **table}


def _new_values(schema: tuple, at: list[float]) -> dict:
    # Positions at `at`; every other parameter or option with a `new` value gets it (an
    # integer option its default); the rest are left to their defaults.
    out: dict[str, Any] = {}
    for d in schema:
        if isinstance(d, Parameter) and d.unit == "position":
            out[d.name] = list(at)
        elif isinstance(d, Parameter) and d.new is not None:
            out[d.name] = plain(list(d.new) if isinstance(d.new, tuple) else d.new)
        elif isinstance(d, Option) and d.is_integer:
            out[d.name] = d.default
    return out


NEW_KINDS = (
    "spline_flow",
    "source",
    "sink",
    "dipole",
    "line_vortex",
    "directed_flow",
    "vortex_blob",
    "uniform",
    "turbulence",
)


def new_emitter(kind: str, at: Sequence[float] = (0.0, 0.0, 0.0), rate: float = 300.0) -> dict:
    """A new emitter table (`"point"`, `"disc"` or `"sphere"`) at `at`."""
    p = [float(v) for v in at]
    tables = {
        "point": {"position": p},
        "disc": {"center": p, "normal": [1.0, 0.0, 0.0], "radius": 0.1},
        "sphere": {"center": p, "radius": 0.1},
    }
    if kind not in tables:
        raise EditError([f"kind: expected one of {', '.join(tables)}, got {kind!r}"])
    return {"kind": kind, **tables[kind], "rate": float(rate), "lifetime": 3.0}


def _controls_of(d: Parameter | Option, table: dict, base: DocPath) -> list[Control]:
    # A key the table gives, or one the format fills in (required, or with a default).
    if d.name not in table and isinstance(d, Parameter) and d.default is None and not d.required:
        return []
    path = (*base, d.name)
    v = table.get(d.name, d.default)
    if isinstance(d, Option):
        if d.is_integer:
            return [Control(path, d.name, "integer", v, editor_range=d.editor_range)]
        return [Control(path, d.name, "choice", v, tuple(d.choices))]
    return [
        Control(
            path,
            d.name,
            _value_kind(v, d.shape),
            v,
            positive=d.constraint == "positive",
            nonnegative=d.constraint == "nonnegative",
            editor_range=d.editor_range,
        )
    ]


class SceneModel:
    """A scene being edited: its document, the [`flowjax.Scene`][] built from it, and
    the undo and redo stacks.

    **Arguments:**

    - `doc`: a scene document (what `tomllib` reads from a scene file).
    - `path`: the file it came from (relative file names inside resolve against its
      folder) and where [`SceneModel.save`][] writes by default.

    Every edit is checked by the scene reader before it is kept: an edit that makes the
    scene invalid raises [`EditError`][] naming the problem, and changes nothing.
    """

    def __init__(self, doc: dict, path: str | Path):
        self.path = Path(path)
        self._undo: list[tuple[dict, Any]] = []
        self._redo: list[dict] = []
        self._doc = plain(doc)
        _name_tables(self._doc)
        self._scene = self._build(self._doc)
        self.version = 0
        self.saved_version = 0
        self._listeners: list[Callable[[SceneModel], None]] = []

    @classmethod
    def from_file(cls, path: str | Path) -> "SceneModel":
        """Open a scene file (checked completely first, as by [`flowjax.load_scene`][])."""
        import tomllib

        path = Path(path)
        load_scene(path)  # every problem of the file, with its name, before anything else
        return cls(tomllib.loads(path.read_text(encoding="utf-8")), path)

    # -- reading ----------------------------------------------------------------------------

    @property
    def scene(self) -> Scene:
        """The current scene."""
        return self._scene

    @property
    def doc(self) -> dict:
        """A copy of the current document."""
        return copy.deepcopy(self._doc)

    @property
    def dirty(self) -> bool:
        """Whether there are edits since the last save (or since opening)."""
        return self.version != self.saved_version

    def get(self, path: DocPath) -> Any:
        """The value at `path` in the document (a copy); `path` may name a primitive or
        an emitter instead of giving its index."""
        path = tuple(path)
        return copy.deepcopy(_lookup(self._doc, _resolve(self._doc, path)))

    def where(self, path: DocPath) -> str:
        """How a problem names `path`: `primitives[1].strength`, with a primitive's or
        an emitter's name replaced by its index now, as the scene reader writes it."""
        path = tuple(path)
        with contextlib.suppress(EditError):
            path = _resolve(self._doc, path)
        return describe_path(path)

    def primitive_index(self, name: str) -> int:
        """The index of the primitive called `name`."""
        return self._index("primitives", name)

    def emitter_index(self, name: str) -> int:
        """The index of the emitter called `name`."""
        return self._index("emitters", name)

    def primitive_names(self) -> list[str]:
        """The primitives' names, in file order."""
        return [p["name"] for p in self._doc["primitives"]]

    def emitter_names(self) -> list[str]:
        """The emitters' names, in file order (the model names those the file does not)."""
        return [e["name"] for e in self._doc.get("emitters", [])]

    def controls(self, which: str | int) -> list[Control]:
        """The editable values of primitive `which` (its name, or its index in file
        order), in the order of its kind's keys. Their paths name the primitive, so
        they stay right when a primitive before it is deleted."""
        table = self._doc["primitives"][self._index("primitives", which)]
        kind = table["kind"]
        base: DocPath = ("primitives", table["name"])
        out = [
            Control(
                (*base, "weight"),
                "weight",
                _value_kind(table.get("weight", 1.0), ()),
                table.get("weight", 1.0),
            )
        ]
        # Kinds without declared parameters (imported lattices, stored simulations,
        # turbulence, whose sources are gizmos) show their weight only; a spline's
        # control points are gizmos too.
        for d in KINDS[kind].schema if kind in KINDS else ():
            out += _controls_of(d, table, base)
        return out

    # -- editing ----------------------------------------------------------------------------

    def edit(self, change: Callable[[dict], None], *, merge: Any = None) -> Scene:
        """Apply `change` to a copy of the document and keep it if the scene reads back.

        **Arguments:**

        - `change`: a function that mutates the document it is given.
        - `merge`: edits with the same non-`None` `merge` token in a row make one undo
          step (a drag of a control point is one step however many updates it sends).

        **Returns:** the new scene. Raises [`EditError`][] (and changes nothing) if the
        edited document is not a valid scene.
        """
        new = copy.deepcopy(self._doc)
        change(new)
        new = plain(new)
        _name_tables(new)
        scene = self._build(new)
        if not (merge is not None and self._undo and self._undo[-1][1] == merge):
            self._undo.append((self._doc, merge))
        self._redo.clear()
        self._commit(new, scene)
        return scene

    def set(self, path: DocPath, value: Any, *, merge: Any = None) -> Scene:
        """Set the value at `path` (an existing key or index, or a new key of a table;
        a primitive or an emitter may be given by name).

        Besides what the scene reader checks, a number must stay finite in the scene's
        float dtype (`1e308` would become `inf` in float32)."""
        path = tuple(path)
        if not path:
            raise EditError(["set: give a path inside the document"])
        path = _resolve(self._doc, path)
        value = plain(value)
        problems = _range_problems(value, path)
        if problems:
            raise EditError(problems)

        def change(doc):
            parent = _lookup(doc, path[:-1])
            last = path[-1]
            if isinstance(parent, list):
                if not isinstance(last, int) or not -len(parent) <= last < len(parent):
                    raise EditError([f"{describe_path(path)}: no such entry"])
            elif not isinstance(parent, dict):
                raise EditError([f"{describe_path(path[:-1])}: not a table or a list"])
            parent[last] = value

        return self.edit(change, merge=merge)

    def add_primitive(self, table: dict) -> int:
        """Append a primitive table (see [`new_primitive`][]); returns its index."""
        self.edit(lambda doc: doc["primitives"].append(copy.deepcopy(table)))
        return len(self._doc["primitives"]) - 1

    def unique_name(self, stem: str) -> str:
        """A primitive name starting with `stem` that no primitive has yet."""
        names = {p.get("name") for p in self._doc["primitives"]}
        i = 1
        while f"{stem}{i}" in names:
            i += 1
        return f"{stem}{i}"

    def delete_primitive(self, which: str | int) -> None:
        """Remove primitive `which`: its name, or its index in file order (a scene keeps
        at least one primitive, and any regularizer that names the primitive must go
        first)."""
        index = self._index("primitives", which)
        if len(self._doc["primitives"]) == 1:
            raise EditError(["primitives: a scene needs at least one primitive"])
        self.edit(lambda doc: doc["primitives"].pop(index))

    def add_emitter(self, table: dict) -> int:
        """Append an emitter table (see [`new_emitter`][]; one without a name gets one);
        returns its index."""
        self.edit(lambda doc: doc.setdefault("emitters", []).append(copy.deepcopy(table)))
        return len(self._doc["emitters"]) - 1

    def delete_emitter(self, which: str | int) -> None:
        """Remove emitter `which`: its name, or its index."""
        index = self._index("emitters", which)

        def change(doc):
            doc["emitters"].pop(index)
            if not doc["emitters"]:
                del doc["emitters"]

        self.edit(change)

    def apply_field(self, field: Any) -> Scene:
        """Take the parameter values of `field` (for example a fitted one, which must have
        the structure of the scene's field) as one undoable edit."""
        fitted = self._scene.with_field(field)
        doc = plain(scene_document(fitted, self.path.parent))

        def change(d):
            d.clear()
            d.update(doc)

        return self.edit(change)

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def undo(self) -> Scene:
        """Go back one edit (one whole drag counts as one)."""
        if not self._undo:
            raise EditError(["undo: nothing to undo"])
        doc, _ = self._undo.pop()
        self._redo.append(self._doc)
        self._commit(doc, self._build(doc))
        return self._scene

    def redo(self) -> Scene:
        """Redo the last undone edit."""
        if not self._redo:
            raise EditError(["redo: nothing to redo"])
        doc = self._redo.pop()
        self._undo.append((self._doc, None))
        self._commit(doc, self._build(doc))
        return self._scene

    def end_merge(self) -> None:
        """End the current run of merged edits (the next one starts a new undo step)."""
        if self._undo:
            doc, _ = self._undo[-1]
            self._undo[-1] = (doc, None)

    def save(self, path: str | Path | None = None) -> Path:
        """Write the scene (atomically) with [`flowjax.save_scene`][]; returns the path."""
        path = self.path if path is None else Path(path)
        save_scene(self._scene, path)
        self.saved_version = self.version
        return path

    def on_change(self, fn: Callable[["SceneModel"], None]) -> None:
        """Call `fn(model)` after every change (edit, undo, redo)."""
        self._listeners.append(fn)

    # -- internals --------------------------------------------------------------------------

    def _index(self, section: str, which: str | int) -> int:
        tables = self._doc.get(section, [])
        what = section.removesuffix("s")
        if isinstance(which, str):
            i = _named_index(tables, which)
            if i is None:
                raise EditError([f"{section}: no {what} named {which!r}"])
            return i
        if isinstance(which, bool) or not isinstance(which, int):
            raise EditError([f"{section}: expected a name or an index, got {describe(which)}"])
        if not 0 <= which < len(tables):
            raise EditError([f"{section}: no {what} {which}"])
        return which

    def _build(self, doc: dict) -> Scene:
        try:
            # The reader copies what it keeps and changes nothing it is given. The field is
            # built here (turbulence simulated), so an edit it refuses is never applied.
            scene = _load_document(doc, self.path, str(self.path))
            scene.field  # noqa: B018
            return scene
        except SceneError as e:
            problems = [p.removeprefix(f"{self.path}:") for p in e.problems]
            raise EditError(problems) from None
        except (KeyError, TypeError, AttributeError, OverflowError) as e:
            raise EditError([f"the edited scene cannot be read: {e}"]) from None

    def _commit(self, doc: dict, scene: Scene) -> None:
        self._doc = doc
        self._scene = scene
        self.version += 1
        for fn in self._listeners:
            fn(self)
