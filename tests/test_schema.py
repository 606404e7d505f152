"""Every registered primitive's schema (its class attribute `schema`) says what its class,
the scene reader and writer, fitting and the editor do: names, shapes, defaults and
constraints are checked against each, for every declaration, with nothing hand-listed."""

import dataclasses
import inspect
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax
from flowjax._app._edit._model import new_primitive
from flowjax._app._scene._kinds import KINDS
from flowjax._app._scene._read import SceneError
from flowjax._app._scene._scene import _load_document

DECLARED = sorted(k for k, kind in KINDS.items() if kind.schema)
X = jnp.array([0.3, -0.2, 0.1])


def test_every_primitive_kind_declares_a_schema():
    assert set(DECLARED) >= {
        "uniform",
        "source",
        "sink",
        "dipole",
        "line_vortex",
        "directed_flow",
        "vortex_blob",
        "spline_flow",
    }


def _document(table: dict) -> dict:
    return {
        "schema_version": 1,
        "time": {"dt": 0.1, "n_steps": 4},
        "primitives": [table],
    }


def _load(doc: dict, tmp_path):
    return _load_document(doc, tmp_path / "scene.toml", "scene.toml")


def _primitive(kind: str, tmp_path):
    # The primitive the scene builds from a new table of `kind` (as the editor adds it).
    field = _load(_document(new_primitive(kind, "p")), tmp_path).field
    (prim,) = [f for f in jax.tree.leaves(field, is_leaf=_is_kind(kind)) if _is_kind(kind)(f)]
    return prim


def _is_kind(kind):
    return lambda node: isinstance(node, KINDS[kind].cls)


@pytest.mark.parametrize("kind", DECLARED)
def test_schema_names_are_the_class_fields(kind, tmp_path):
    cls = KINDS[kind].cls[0]
    prim = _primitive(kind, tmp_path)
    names = [d.name for d in cls.schema]
    assert len(set(names)) == len(names)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    assert set(names) <= set(fields)
    for name, f in fields.items():
        if name not in names:  # a module inside (a spline), which checks itself
            assert isinstance(getattr(prim, name), eqx.Module), (kind, name)
    signature = inspect.signature(cls).parameters
    for d in cls.schema:
        # Options are static (a new value retraces), parameters are leaves.
        assert bool(fields[d.name].metadata.get("static")) == isinstance(d, flowjax.Option)
        default = signature[d.name].default
        if isinstance(d, flowjax.Parameter) and d.required:
            assert default is inspect.Parameter.empty, (kind, d.name)
        else:
            assert default == d.default, (kind, d.name)


@pytest.mark.parametrize("kind", DECLARED)
def test_the_scene_format_is_the_schema(kind):
    k = KINDS[kind]
    names = tuple(d.name for d in k.schema)
    assert k.keys[-len(names) :] == names  # a spline flow's table has its spline first
    fittable = {p.name for p in k.schema if isinstance(p, flowjax.Parameter) and p.fittable}
    assert fittable <= set(k.fittable) and set(k.fittable) - fittable <= {"control_points"}


def _wrong_shapes(p: flowjax.Parameter, n: int) -> list[tuple[int, ...]]:
    if p.per_point:
        return [(n + 1,), (n, 3)]
    return [(2,), (*p.shape, 1)] if p.shape else [(2,)]


@pytest.mark.parametrize("kind", DECLARED)
def test_shapes_are_the_declared_ones(kind, tmp_path):
    prim = _primitive(kind, tmp_path)
    owner = type(prim).__name__
    n = prim.spline.num_control_points if hasattr(prim, "spline") else 0
    for p in prim.schema:
        if not isinstance(p, flowjax.Parameter):
            continue
        good = [(), (n,)] if p.per_point else [p.shape]
        for shape in good:
            # (Values made in NumPy: each eager `jnp` operation compiles a program per shape.)
            value = np.broadcast_to(np.asarray(getattr(prim, p.name)).mean(), shape)
            dataclasses.replace(prim, **{p.name: value})
        for shape in _wrong_shapes(p, n):
            with pytest.raises(ValueError, match=rf"{owner}: `{p.name}` must .*shape"):
                dataclasses.replace(prim, **{p.name: np.ones(shape, np.float32)})


def _bad_values(p: flowjax.Parameter) -> list:
    shape = p.shape
    # In NumPy: eagerly, each `jnp.full` would compile a program per shape.
    bad = [np.full(shape, np.nan)]
    if p.constraint == "nonnegative":
        bad.append(np.full(shape, -1.0))
    elif p.constraint == "positive":
        bad.append(np.zeros(shape))
    elif p.constraint == "nonzero":
        bad.append(np.zeros(shape))
    return bad


def _cases():
    for kind in DECLARED:
        for d in KINDS[kind].schema:
            if isinstance(d, flowjax.Parameter):
                for i in range(len(_bad_values(d))):
                    yield kind, d.name, i


# One compiled evaluation per primitive structure: the bad values are leaves, so every
# case of one kind shares a program (and the checks are those of a compiled call).
@eqx.filter_jit
def _evaluate(field, x):
    return field(x)


# Prepared inside the program, as advection and sampling prepare a field: eagerly, the
# preparation's checks and a spline flow's tables would compile a program per operation.
@eqx.filter_jit
def _evaluate_prepared(field, x):
    return flowjax.prepare(field)(x)


@pytest.mark.parametrize("kind, name, which", list(_cases()))
def test_constraints_are_enforced_by_the_reader_and_the_field(kind, name, which, tmp_path):
    decl = {d.name: d for d in KINDS[kind].schema}[name]
    bad = _bad_values(decl)[which]
    # The scene reader names the key path.
    table = new_primitive(kind, "p")
    table[name] = bad.tolist()
    with pytest.raises(SceneError) as info:
        _load(_document(table), tmp_path)
    assert any(f"primitives[0].{name}" in problem for problem in info.value.problems)
    # The field names the parameter: when it is prepared, and when it is evaluated.
    prim = _primitive(kind, tmp_path)
    # The bad value in the good one's dtype (converted in NumPy; a float64 or weakly typed
    # value would make a program of its own for every parameter).
    bad = jnp.asarray(np.asarray(bad, jnp.asarray(getattr(prim, name)).dtype))
    broken = eqx.tree_at(lambda f: getattr(f, name), prim, bad)
    words = f"{type(prim).__name__}: `{name}`"
    with pytest.raises(Exception, match=words):
        jax.block_until_ready(_evaluate(broken, X))
    with pytest.raises(Exception, match=words):
        jax.block_until_ready(_evaluate_prepared(broken, X))


@pytest.mark.parametrize("kind", DECLARED)
def test_new_primitives_are_valid_and_round_trip(kind, tmp_path):
    table = new_primitive(kind, "p", at=(0.5, -0.25, 1.0))
    schema = KINDS[kind].schema
    for p in schema:
        if isinstance(p, flowjax.Parameter) and p.unit == "position":
            assert table[p.name] == [0.5, -0.25, 1.0]
        elif isinstance(p, flowjax.Parameter) and p.required:
            assert table[p.name] is not None
    scene = _load(_document(table), tmp_path)
    # The new primitive, evaluated near where it was put (with the program compiled for
    # the constraint checks above: the same structure).
    (prim,) = [f for f in jax.tree.leaves(scene.field, is_leaf=_is_kind(kind)) if _is_kind(kind)(f)]
    v = np.asarray(_evaluate(prim, jnp.array([0.6, -0.2, 1.02])))
    assert np.all(np.isfinite(v)) and not math.isclose(float(np.abs(v).sum()), 0.0)
    path = tmp_path / "saved.toml"
    flowjax.save_scene(scene, path)
    back = flowjax.load_scene(path)
    assert back.kinds == scene.kinds
    for a, b in zip(jax.tree.leaves(back.field), jax.tree.leaves(scene.field)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    again = tmp_path / "again.toml"
    flowjax.save_scene(back, again)
    assert again.read_text() == path.read_text()


def test_declarations_refuse_unknown_constraints():
    with pytest.raises(ValueError, match="constraint"):
        flowjax.Parameter("x", (), "negative")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="vector"):
        flowjax.Parameter("x", (), "nonzero")


def test_the_scene_format_page_lists_the_schemas():
    # docs/scene-format.md's table of point primitives: keys in order, required ones
    # bold, optional parameters with their default (an option's choices are quoted).
    import pathlib
    import re

    page = pathlib.Path(__file__).parents[1] / "docs" / "scene-format.md"
    rows = {}
    for line in page.read_text().splitlines():
        m = re.match(r"\| `(\w+)` \| (.*) \| \[`flowjax\.\w+`\]\[\] \|$", line)
        if m:
            rows[m.group(1)] = m.group(2)
    point_kinds = [k for k in DECLARED if k != "spline_flow"]
    assert set(point_kinds) <= set(rows)
    for kind in point_kinds:
        listed = re.findall(r"(\*\*)?`(\w+)`(\*\*)?(?: \(([^)`]*)\))?", rows[kind])
        listed = [(name, bool(bold), default) for bold, name, _, default in listed]
        expected = []
        for d in KINDS[kind].schema:
            if isinstance(d, flowjax.Parameter):
                default = "" if d.required else f"{d.default:g}"
                expected.append((d.name, d.required, default))
            else:
                expected.append((d.name, False, ""))
        assert listed == expected, kind
