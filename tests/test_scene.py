"""Scene files: exact round trips, complete validation, relative paths, safe loading.

References are independent of the code under test: `tomllib` for the TOML writer, the
bits of the arrays for exactness, analytic velocities for what a built primitive does,
and the documented construction of the built-in example for its contents.
"""

import contextlib
import math
import os
import textwrap
import tomllib

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given

import flowjax
from flowjax._app._scene._toml import Inline, dumps, format_float

# -- helpers ---------------------------------------------------------------------------------


def write(folder, name, text):
    path = folder / name
    path.write_text(textwrap.dedent(text))
    return path


def leaves(tree):
    return jax.tree.leaves(eqx.filter(tree, eqx.is_array))


@eqx.filter_jit
def velocities(field, points, times):
    """`field(x, t)` at each pair of `points` (shape `(n, 3)`) and `times` (shape `(n,)`):
    one compiled program per field, where eager calls would compile every operation."""
    return jax.vmap(field)(points, times)


def field_at(field, points, times) -> np.ndarray:
    points = np.atleast_2d(np.asarray(points, float))
    times = np.broadcast_to(np.asarray(times, float), points.shape[:1])
    return np.asarray(velocities(field, jnp.asarray(points), jnp.asarray(times)))


def assert_identical(a, b):
    """Same pytree structure, and every array the same dtype, shape and bits."""
    da, sa = eqx.partition(a, eqx.is_array)
    db, sb = eqx.partition(b, eqx.is_array)
    assert jax.tree.structure(da) == jax.tree.structure(db)
    assert jax.tree.structure(sa) == jax.tree.structure(sb)
    for x, y in zip(jax.tree.leaves(da), jax.tree.leaves(db)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x.reshape(-1).view(np.uint8), y.reshape(-1).view(np.uint8))


def assert_same_scene(s1, s2):
    assert_identical(s1.field, s2.field)
    assert_identical(s1.targets, s2.targets)
    # A regularizer's `where` is a function: compare what it selects.
    for r1, r2 in zip(s1.regularizers, s2.regularizers, strict=True):
        assert type(r1) is type(r2) and r1.weight == r2.weight
        assert_identical(leaves(r1), leaves(r2))
        if hasattr(r1, "where"):
            assert_identical(r1.where(s1.field), r2.where(s2.field))
    assert_identical(s1.emitters, s2.emitters)
    for t1, t2 in zip(s1.targets, s2.targets):
        assert (t1.name, t1.weight, t1.size) == (t2.name, t2.weight, t2.size)
    assert s1.primitives == s2.primitives and s1.kinds == s2.kinds
    assert (s1.t0, s1.dt, s1.n_steps) == (s2.t0, s2.dt, s2.n_steps)
    assert s1.solver == s2.solver and s1.output == s2.output
    assert s1.fit.parameters == s2.fit.parameters
    assert [b[1:] for b in s1.fit.bounds] == [b[1:] for b in s2.fit.bounds]
    assert (s1.name, s1.description) == (s2.name, s2.description)


def round_trip(path, tmp_path):
    s1 = flowjax.load_scene(path)
    out = tmp_path / "saved" / "again.toml"
    flowjax.save_scene(s1, out)
    s2 = flowjax.load_scene(out)
    assert_same_scene(s1, s2)
    # Saving is idempotent: the saved file is a fixed point.
    out2 = tmp_path / "saved" / "again2.toml"
    flowjax.save_scene(s2, out2)
    assert out.read_text() == out2.read_text()
    return s1, s2


HEAD = """\
schema_version = 1
[time]
dt = 0.1
n_steps = 4
"""

KEYED = '{ times = [0.0, 0.5, 1.0], values = [0.5, 2.0, 1.0], interpolation = "cubic" }'
KEYED_VEC = (
    '{ times = [0.0, 1.0], values = [[0.0, 0.0, 0.0], [0.1, 0.2, 0.3]], interpolation = "linear" }'
)

PRIMITIVES = {
    "uniform": 'kind = "uniform"\nvelocity = [0.1, -0.2, 0.3]',
    "uniform_keyed": f'kind = "uniform"\nvelocity = {KEYED_VEC}',
    "source": 'kind = "source"\nposition = [1.0, 2.0, 3.0]\nstrength = 0.7\ncore_radius = 0.1',
    "source_keyed": f'kind = "source"\nposition = [0.0, 0.0, 0.0]\nstrength = {KEYED}',
    "sink": 'kind = "sink"\nposition = [0.5, 0.5, 0.5]\nstrength = 0.3',
    "dipole": 'kind = "dipole"\nposition = [0.0, 1.0, 0.0]\nmoment = [0.1, 0.0, 0.2]',
    "line_vortex": (
        'kind = "line_vortex"\nposition = [0.0, 0.0, 0.0]\naxis = [0.0, 0.0, 1.0]\n'
        'strength = 1.25\ncore_radius = 0.2\ncore = "lamb-oseen"'
    ),
    "directed_flow": (
        'kind = "directed_flow"\nposition = [0.0, 0.0, 0.0]\ndirection = [1.0, 1.0, 0.0]\n'
        'a = 0.5\nb = 0.25\nc = 2.0\nprofile = "gates"'
    ),
    "vortex_blob": (
        'kind = "vortex_blob"\nposition = [0.1, 0.2, 0.3]\naxis = [0.0, 1.0, 0.0]\n'
        "radius = 0.5\nstrength = -2.0"
    ),
    "spline_uniform_knots": (
        'kind = "spline_flow"\nstrength = [1.0, 1.1, 1.2, 1.3, 1.4]\nradius = 0.3\n'
        "order = 3\n[primitives.spline]\n"
        "control_points = [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0], [4, 0, 1]]"
    ),
    "spline_clamped": (
        'kind = "spline_flow"\nstrength = 1.5\nradius = [0.3, 0.3, 0.4, 0.5]\n'
        'axial_extent = 0.25\nprofile = "smooth"\n[primitives.spline]\n'
        "control_points = [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0]]\nclamped = true"
    ),
    "spline_closed": (
        'kind = "spline_flow"\n[primitives.spline]\n'
        "control_points = [[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]\nclosed = true"
    ),
    "spline_knots": (
        'kind = "spline_flow"\nradius = 0.5\n[primitives.spline]\n'
        "control_points = [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0], [4, 2, 0]]\n"
        "knots = [0, 0, 0, 0, 0.25, 1, 1, 1, 1]"
    ),
    "moved": (
        'kind = "line_vortex"\nposition = [0.0, 0.0, 0.0]\naxis = [0.0, 0.0, 1.0]\n'
        f"strength = 1.0\nweight = {KEYED}\n"
        "[primitives.motion]\n"
        f"translation = {KEYED_VEC}\naxis = [1.0, 0.0, 0.0]\nangle = 0.3\n"
        "center = [0.0, 0.5, 0.0]"
    ),
}


def scene_with(body: str, extra: str = "") -> str:
    return HEAD + '[[primitives]]\nname = "p"\n' + body + "\n" + extra


# -- the TOML writer -------------------------------------------------------------------------


@given(st.floats(allow_nan=False, width=32))
def test_float32_written_exactly(x):
    text = format_float(x, np.float32)
    back = tomllib.loads(f"v = {text}")["v"]
    assert np.float32(back) == np.float32(x) or (math.isinf(x) and back == x)


@given(st.floats(allow_nan=False))
def test_float64_written_exactly(x):
    back = tomllib.loads(f"v = {format_float(x)}")["v"]
    assert back == x and math.copysign(1, back) == math.copysign(1, x)


@given(
    st.recursive(
        st.one_of(
            st.floats(allow_nan=False),
            st.integers(-(2**63), 2**63 - 1),
            st.booleans(),
            st.text(max_size=8),
        ),
        lambda inner: (
            st.lists(inner, max_size=4)
            | st.dictionaries(st.text(min_size=1, max_size=5), inner, max_size=3)
        ),
        max_leaves=12,
    )
)
def test_writer_agrees_with_tomllib(value):
    doc = {"root": value, "table": {"x": value}, "rows": [{"a": 1.5}, {"a": value}]}
    assert tomllib.loads(dumps(doc)) == doc


def test_writer_layout():
    doc = {"a": 1, "t": {"b": [[1.0, 2.0, 3.0]], "i": Inline(k=[1.0, 2.0])}, "arr": [{"x": 1}]}
    text = dumps(doc)
    assert "[t]" in text and "[[arr]]" in text and "i = { k = [1.0, 2.0] }" in text
    assert tomllib.loads(text) == {
        "a": 1,
        "t": {"b": [[1.0, 2.0, 3.0]], "i": {"k": [1.0, 2.0]}},
        "arr": [{"x": 1}],
    }


# -- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PRIMITIVES))
def test_round_trip_every_primitive(name, tmp_path):
    path = write(tmp_path, "scene.toml", scene_with(PRIMITIVES[name]))
    s1, _ = round_trip(path, tmp_path)
    assert isinstance(s1.field, flowjax.Superposition)


def test_round_trip_every_primitive_x64(x64, tmp_path):
    # Under float64, every value is written with 17 significant digits and read back bit
    # for bit; one scene with every primitive at once, and awkward decimals.
    bodies = []
    for i, name in enumerate(sorted(PRIMITIVES)):
        body = PRIMITIVES[name].replace("0.3", "0.30000000000000004").replace("0.7", "0.1")
        bodies.append(f'[[primitives]]\nname = "p{i}"\n{body}\n')
    path = write(tmp_path, "all.toml", HEAD + "\n".join(bodies))
    s1, _ = round_trip(path, tmp_path)
    assert all(np.asarray(x).dtype == np.float64 for x in leaves(s1.field))


TARGETS = """
[[targets]]
kind = "path"
name = "timed"
path = [[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.4, 0.1, 0.0]]
times = [0.0, 0.2, 0.4]
seeds = [[0.0, 0.0, 0.0], [0.0, 0.01, 0.0]]
weight = 2.0

[[targets]]
kind = "path"
name = "drawn"
window = [0.1, 0.3]
coverage = 0.5
coverage_samples = 8
size = 1.5
seeds = { kind = "disc", center = [0, 0, 0], normal = [1,0,0], radius = 0.05, count = 5, seed = 3 }
[targets.path]
control_points = [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0]]
clamped = true
samples = 20

[[targets]]
kind = "reach"
name = "bucket"
region = { kind = "box", lower = [0.3, -0.1, -0.1], upper = [0.5, 0.1, 0.1] }
seeds = { kind = "sphere", center = [0.0, 0.0, 0.0], radius = 0.02, count = 3 }
time = 0.4

[[targets]]
kind = "avoid"
name = "rock"
region = { kind = "sphere", center = [0.2, 0.5, 0.0], radius = 0.1 }
seeds = { kind = "box", lower = [0.0, 0.0, 0.0], upper = [0.01, 0.01, 0.01], count = 2, seed = 1 }
margin = 0.05

[[regularizers]]
kind = "smoothness"
primitive = "hose"
parameter = "control_points"
weight = 0.01

[[regularizers]]
kind = "magnitude"
primitive = "hose"
parameter = "strength"
reference = 1.0
weight = 0.1

[[regularizers]]
kind = "kinetic_energy"
points = { kind = "grid", lower = [-1.0, -1.0, -1.0], upper = [1.0, 1.0, 1.0], shape = [2, 2, 2] }
t = 0.1
weight = 0.001

[[emitters]]
kind = "point"
position = [0.0, 0.0, 0.0]
rate = 10.0
lifetime = 1.0

[[emitters]]
kind = "disc"
center = [0.0, 0.0, 0.0]
normal = [1.0, 0.0, 0.0]
radius = 0.05
rate = 20.0
lifetime_spread = 0.5

[[emitters]]
kind = "sphere"
center = [0.0, 0.0, 0.0]
radius = 0.1
rate = 5.0
surface = true
stop = 0.3
"""

HOSE = """
[[primitives]]
name = "hose"
kind = "spline_flow"
strength = [1.0, 1.0, 1.0, 1.0]
radius = 0.35
fit = ["control_points", "strength", "weight"]
bounds = { strength = [0.0, 3.0], weight = [-inf, 2.0] }
[primitives.spline]
control_points = [[0, 0, 0], [0.3, 0, 0], [0.6, 0.1, 0], [0.9, 0.1, 0]]
clamped = true
"""

SETTINGS = """
[solver]
name = "gauss-newton"
max_steps = 7
tolerance = 0.01
jacobian = "fwd"
rtol = 1e-5
atol = 1e-7
learning_rate = 0.05
checkpoint_every = 2
[output]
frames = 6
fps = 24
render = ["trajectories", "frames", "animation"]
dpi = 72
view = "xz"
capacity = 64
seed = 9
"""


def test_round_trip_targets_regularizers_emitters_settings(tmp_path):
    top = 'name = "everything"\ndescription = "every target, regularizer and emitter kind"\n'
    path = write(tmp_path, "s.toml", top + HEAD + SETTINGS + HOSE + TARGETS)
    s1, s2 = round_trip(path, tmp_path)
    assert [t.name for t in s1.targets] == ["timed", "drawn", "bucket", "rock"]
    assert len(s1.regularizers) == 3 and len(s1.emitters) == 3
    assert s1.solver == flowjax.SolverSettings("gauss-newton", 7, 0.01, "fwd", 1e-5, 1e-7, 0.05, 2)
    assert s1.output == flowjax.OutputSettings(
        6, 1 / 24, ("trajectories", "frames", "animation"), 72, "xz", 64, 9
    )
    assert s1.fit.parameters == (
        ("hose", "control_points"),
        ("hose", "strength"),
        ("hose", "weight"),
    )


def test_round_trip_fitted_values(tmp_path):
    # with_field puts new values in; saving writes them, and reloading gives them back.
    path = write(tmp_path, "s.toml", HEAD + HOSE)
    scene = flowjax.load_scene(path)
    field = eqx.tree_at(
        lambda f: (f.fields[0].spline.control_points, f.fields[0].radius, f.weights[0]),
        scene.field,
        (
            scene.field.fields[0].spline.control_points + 0.123456789,
            jnp.asarray(0.41),
            jnp.asarray(0.9),
        ),
    )
    fitted = scene.with_field(field)
    flowjax.save_scene(fitted, tmp_path / "fitted.toml")
    again = flowjax.load_scene(tmp_path / "fitted.toml")
    assert_identical(again.field, field)
    with pytest.raises(ValueError, match="structure"):
        scene.with_field(flowjax.Superposition([flowjax.Uniform([0.0, 0.0, 0.0])]))


def test_axial_extent_kept_when_radius_is_fitted(tmp_path):
    # An omitted axial_extent equals the radius; after the radius alone changes, the saved
    # file must say the extent explicitly to reload the same field.
    path = write(tmp_path, "s.toml", HEAD + HOSE)
    scene = flowjax.load_scene(path)
    field = eqx.tree_at(lambda f: f.fields[0].radius, scene.field, jnp.asarray(0.5))
    flowjax.save_scene(scene.with_field(field), tmp_path / "f.toml")
    assert "axial_extent" in (tmp_path / "f.toml").read_text()
    assert_identical(flowjax.load_scene(tmp_path / "f.toml").field, field)


def test_built_example_round_trips(tmp_path):
    round_trip(flowjax.example_scene("hose"), tmp_path)


# -- what the built scene is ------------------------------------------------------------------


def test_built_fields_match_analytic_velocities(tmp_path):
    # Independent formulas: a source is m r / |r|^3, a uniform flow is constant, and the
    # scene superposes them with its weights c_i(t) (eq. 4.19).
    text = HEAD + textwrap.dedent(f"""
        [[primitives]]
        name = "s"
        kind = "source"
        position = [1.0, 0.0, 0.0]
        strength = 2.0
        weight = 0.5
        [[primitives]]
        name = "u"
        kind = "uniform"
        velocity = [0.0, 0.0, 1.0]
        weight = {KEYED}
    """)
    scene = flowjax.load_scene(write(tmp_path, "s.toml", text))
    x = np.array([2.0, 1.0, 0.5])
    r = x - np.array([1.0, 0.0, 0.0])
    ts = np.array([0.0, 0.25, 0.5, 0.9])
    keys = flowjax.Keyframes([0.0, 0.5, 1.0], [0.5, 2.0, 1.0])
    weights = np.asarray(eqx.filter_jit(lambda k, t: jax.vmap(k)(t))(keys, jnp.asarray(ts)))
    got = field_at(scene.field, np.broadcast_to(x, (4, 3)), ts)
    for c, v in zip(weights, got):
        want = 0.5 * 2.0 * r / np.linalg.norm(r) ** 3 + float(c) * np.array([0.0, 0.0, 1.0])
        np.testing.assert_allclose(v, want, rtol=1e-5)


def test_fit_selects_exactly_the_listed_parameters(tmp_path):
    path = write(tmp_path, "s.toml", HEAD + HOSE + extra_primitive("uniform", 'fit = ["velocity"]'))
    scene = flowjax.load_scene(path)
    spec = flowjax.parameter_spec(scene.field, scene.fit.params)
    chosen = sum(int(np.size(x)) for x, s in zip(leaves(scene.field), leaves_of_spec(spec)) if s)
    assert chosen == 4 * 3 + 4 + 1 + 3  # control points, strengths, weight, velocity
    for where, lo, hi in scene.fit.bounds:
        assert lo < hi
        value = np.asarray(where(scene.field))
        assert np.all((value >= lo) & (value <= hi))


def extra_primitive(kind, extra):
    return f'\n[[primitives]]\nname = "extra"\n{PRIMITIVES[kind]}\n{extra}\n'


def leaves_of_spec(spec):
    return [x for x in jax.tree.leaves(spec)]


def test_seed_tables_generate_points_in_their_shapes(tmp_path):
    path = write(tmp_path, "s.toml", HEAD + HOSE + TARGETS)
    scene = flowjax.load_scene(path)
    disc = np.asarray(scene.targets[1].seeds)
    assert disc.shape == (5, 3)
    np.testing.assert_allclose(disc[:, 0], 0.0, atol=1e-7)  # in the plane normal to x
    assert np.all(np.linalg.norm(disc, axis=1) <= 0.05 + 1e-7)
    ball = np.asarray(scene.targets[2].seeds)
    assert np.all(np.linalg.norm(ball, axis=1) <= 0.02 + 1e-7)
    box = np.asarray(scene.targets[3].seeds)
    assert np.all((box >= 0) & (box <= 0.01 + 1e-7))
    # Deterministic: loading again gives the same seeds.
    np.testing.assert_array_equal(np.asarray(flowjax.load_scene(path).targets[1].seeds), disc)


def test_spline_path_lies_on_the_spline(tmp_path):
    import scipy.interpolate

    path = write(tmp_path, "s.toml", HEAD + HOSE + TARGETS)
    drawn = np.asarray(flowjax.load_scene(path).targets[1].path)
    cp = np.array([[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0]], float)
    ref = scipy.interpolate.BSpline(np.r_[[0.0] * 4, [1.0] * 4], cp, 3)
    np.testing.assert_allclose(drawn, ref(np.linspace(0, 1, 20)), atol=1e-5)


def test_example_is_the_documented_design():
    scene = flowjax.load_scene(flowjax.example_scene())
    R = 0.8
    lead = np.stack([np.linspace(0, 2, 11), np.zeros(11), np.zeros(11)], 1)
    s = np.linspace(0, 1, 60)
    th = -np.pi / 2 + 2 * np.pi * s
    loop = np.stack([2 + R * np.cos(th), 0.5 * s, 0.8 + R * np.sin(th)], 1)
    tail = np.stack([np.linspace(2, 3.6, 10), np.full(10, 0.5), np.linspace(0, -0.8, 10)], 1)
    path = np.concatenate([lead, loop, tail[1:]])
    loop_t, bucket = scene.targets
    np.testing.assert_allclose(np.asarray(loop_t.path), path, atol=1e-6)
    assert loop_t.name == "loop" and loop_t.size == 1.6 and loop_t.times is None
    seeds = np.asarray(loop_t.seeds)
    assert seeds.shape == (8, 3) and np.all(seeds[:, 0] == 0)
    assert np.all(np.linalg.norm(seeds, axis=1) <= 0.05)
    np.testing.assert_array_equal(np.asarray(bucket.seeds), seeds)
    np.testing.assert_allclose(np.asarray(bucket.region.lower), [3.3, 0.2, -1.2], atol=1e-7)
    np.testing.assert_allclose(np.asarray(bucket.region.upper), [3.9, 0.8, -0.6], atol=1e-7)
    (flow,) = scene.field.fields
    idx = np.linspace(0, len(path) - 1, 14).round().astype(int)
    np.testing.assert_allclose(np.asarray(flow.spline.control_points), path[idx], atol=1e-6)
    np.testing.assert_allclose(np.asarray(flow.spline.knots)[:4], 0.0)  # clamped
    np.testing.assert_array_equal(np.asarray(flow.strength), np.full(14, 3.0, np.float32))
    assert float(flow.radius) == np.float32(0.35) and flow.order == 4
    assert scene.fit.parameters == (("hose", "control_points"), ("hose", "strength"))
    assert scene.n_steps == 100 and scene.dt == 1 / 30 and scene.t0 == 0.0
    assert (scene.solver.name, scene.solver.max_steps, scene.solver.tolerance) == (
        "levenberg-marquardt",
        30,
        0.02,
    )


# -- validation ------------------------------------------------------------------------------


MALFORMED = [
    # (scene text, expected key path, words of the expectation)
    (
        scene_with('kind = "source"\nposition = [0, 0, 0]\nstrength = "fast"'),
        "primitives[0].strength",
        'expected a number or a keyframe table, got "fast"',
    ),
    (
        scene_with('kind = "source"\nposition = [0, 0, 0]\nstrenght = 1.0\nstrength = 1.0'),
        "primitives[0].strenght",
        'unknown key; did you mean "strength"?',
    ),
    (scene_with('kind = "source"\nstrength = 1.0'), "primitives[0].position", "missing (required)"),
    (
        scene_with('kind = "uniform"\nvelocity = [1.0, 2.0]'),
        "primitives[0].velocity",
        "expected a vector [x, y, z], got shape (2,)",
    ),
    (
        scene_with('kind = "uniform"\nvelocity = [1.0, nan, 0.0]'),
        "primitives[0].velocity[1]",
        "expected a finite number, got nan",
    ),
    (scene_with('kind = "sourse"'), "primitives[0].kind", 'did you mean "source"?'),
    (
        scene_with(
            'kind = "spline_flow"\n[primitives.spline]\n'
            "control_points = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]\n"
            "knots = [0, 0, 0, 1, 0.5, 1, 1, 1]"
        ),
        "primitives[0].spline.knots",
        "expected non-decreasing knots, got knots[4] = 0.5",
    ),
    (
        scene_with(
            'kind = "spline_flow"\nstrength = [1.0, 2.0]\n[primitives.spline]\n'
            "control_points = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]"
        ),
        "primitives[0].strength",
        "one number per control point (4), got shape (2,)",
    ),
    (
        scene_with('kind = "spline_flow"\n[primitives.spline]\ncontrol_points = [[0, 0, 0]]'),
        "primitives[0].spline.control_points",
        "(at least 4)",
    ),
    (
        scene_with(
            'kind = "source"\nposition = [0, 0, 0]\nstrength = '
            "{ times = [0.0, 1.0, 0.5], values = [1, 2, 3] }"
        ),
        "primitives[0].strength.times",
        "expected strictly increasing times",
    ),
    (
        scene_with(
            'kind = "source"\nposition = [0, 0, 0]\nstrength = '
            "{ times = [0.0, 1.0], values = [1, 2, 3] }"
        ),
        "primitives[0].strength.values",
        "one value per key",
    ),
    (
        scene_with('kind = "uniform"\nvelocity = [0, 0, 0]\nfit = ["velocty"]'),
        "primitives[0].fit[0]",
        'did you mean "velocity"?',
    ),
    (
        scene_with('kind = "uniform"\nvelocity = [0, 0, 0]\nbounds = { velocity = [0, 1] }'),
        "primitives[0].bounds.velocity",
        "expected bounds only on fitted parameters",
    ),
    (
        scene_with(
            'kind = "uniform"\nvelocity = [5, 0, 0]\nfit = ["velocity"]\n'
            "bounds = { velocity = [0, 1] }"
        ),
        "primitives[0].bounds.velocity",
        "expected the starting value inside [0, 1]",
    ),
    (
        scene_with('kind = "uniform"\nvelocity = [0, 0, 0]\n[primitives.motion]\nangle = [1, 2]'),
        "primitives[0].motion.angle",
        "expected a number or a keyframe table",
    ),
    (
        "schema_version = 2\n" + HEAD.split("\n", 1)[1] + '[[primitives]]\nkind = "uniform"\n'
        "velocity = [0, 0, 0]\n",
        "schema_version",
        "expected 1",
    ),
    (
        HEAD.split("\n", 1)[1] + '[[primitives]]\nkind = "uniform"\nvelocity = [0, 0, 0]\n',
        "schema_version",
        "missing (required)",
    ),
    (
        scene_with('kind = "uniform"\nvelocity = [0, 0, 0]').replace("n_steps = 4", ""),
        "time.n_steps",
        "missing (required)",
    ),
    (
        scene_with('kind = "uniform"\nvelocity = [0, 0, 0]', '[solver]\nname = "lm"\n'),
        "solver.name",
        'expected one of "levenberg-marquardt"',
    ),
    (
        scene_with(
            'kind = "uniform"\nvelocity = [0, 0, 0]',
            '[[targets]]\nkind = "path"\npath = [[0, 0, 0], [1, 0, 0]]\nseeds = [[0, 0]]\n',
        ),
        "targets[0].seeds",
        "expected a list of points [[x, y, z], ...], got shape (1, 2)",
    ),
    (
        scene_with(
            'kind = "uniform"\nvelocity = [0, 0, 0]',
            '[[targets]]\nkind = "path"\npath = [[0, 0, 0], [1, 0, 0]]\n'
            "times = [0.0, 9.0]\nseeds = [[0, 0, 0]]\n",
        ),
        "targets[0].times",
        "up to the end of the simulated interval (0.4 s)",
    ),
    (
        scene_with(
            'kind = "uniform"\nvelocity = [0, 0, 0]',
            '[[targets]]\nkind = "reach"\nseeds = [[0, 0, 0]]\n'
            'region = { kind = "box", lower = [1, 0, 0], upper = [0, 1, 1] }\n',
        ),
        "targets[0].region",
        "expected lower < upper on every axis",
    ),
    (
        scene_with(
            'kind = "uniform"\nvelocity = [0, 0, 0]',
            '[[targets]]\nkind = "reach"\nseeds = [[0, 0, 0]]\nregion = { kind = "cube" }\n',
        ),
        "targets[0].region.kind",
        'expected one of "box", "sphere", got "cube"',
    ),
    (
        scene_with(
            'kind = "uniform"\nvelocity = [0, 0, 0]',
            '[[regularizers]]\nkind = "smoothness"\nprimitive = "nope"\n',
        ),
        "regularizers[0].primitive",
        'expected one of "p", got "nope"',
    ),
    (scene_with('kind = "imported"\nfile = "missing.npz"'), "primitives[0].file", "does not exist"),
    (
        # Increasing as written, but 4.2e-62 is 0 in float32: the keys would collapse.
        scene_with(
            'kind = "source"\nposition = [0, 0, 0]\nstrength = '
            "{ times = [0.0, 4.2e-62, 1.0], values = [1, 2, 3] }"
        ),
        "primitives[0].strength.times",
        "are the same number in float32",
    ),
]


@pytest.mark.parametrize("text, key, words", MALFORMED)
def test_validation_messages(text, key, words, tmp_path):
    path = write(tmp_path, "bad.toml", text)
    with pytest.raises(flowjax.SceneError) as info:
        flowjax.load_scene(path)
    lines = info.value.problems
    assert any(line.startswith(f"{path}:{key}: ") and words in line for line in lines), lines
    assert isinstance(info.value, ValueError)


def test_every_problem_is_reported_at_once(tmp_path):
    text = HEAD.replace("dt = 0.1", "dt = -0.1") + textwrap.dedent("""
        colour = "red"
        [[primitives]]
        kind = "source"
        position = [0, 0]
        strength = "fast"
        [[primitives]]
        kind = "vortex"
        [[targets]]
        kind = "reach"
        seeds = [[0, 0, 0]]
        region = { kind = "sphere", center = [0, 0, 0], radius = -1 }
    """)
    with pytest.raises(flowjax.SceneError) as info:
        flowjax.load_scene(write(tmp_path, "many.toml", text))
    prefix = f"{tmp_path / 'many.toml'}:"
    keys = {p.removeprefix(prefix).split(": ")[0] for p in info.value.problems}
    assert keys == {
        "time.colour",
        "time.dt",
        "primitives[0].position",
        "primitives[0].strength",
        "primitives[1].kind",
        "targets[0].region.radius",
    }, info.value.problems


def test_invalid_toml_names_the_file(tmp_path):
    path = write(tmp_path, "broken.toml", "schema_version = 1\n[time\n")
    with pytest.raises(flowjax.SceneError, match=r"broken\.toml: invalid TOML"):
        flowjax.load_scene(path)


def test_missing_file(tmp_path):
    with pytest.raises(flowjax.SceneError, match="cannot be read"):
        flowjax.load_scene(tmp_path / "nope.toml")


# -- imported lattices and paths -------------------------------------------------------------


def lattice(tmp_path, name="wind.npz", **extra):
    lower, upper = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    axes = [np.linspace(lower[i], upper[i], 5) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    velocity = np.stack([g[..., 1], -g[..., 0], np.zeros_like(g[..., 0])], -1)  # rotation
    arrays = {"lower": lower, "upper": upper, "velocity": velocity, **extra}
    np.savez(tmp_path / name, **arrays)
    return velocity


def test_imported_lattice_relative_to_the_scene(tmp_path, monkeypatch):
    folder = tmp_path / "scenes" / "wind"
    folder.mkdir(parents=True)
    lattice(folder, "data.npz")
    path = write(folder, "s.toml", scene_with('kind = "imported"\nfile = "data.npz"'))
    monkeypatch.chdir(tmp_path)  # not the scene's folder
    scene = flowjax.load_scene(path.relative_to(tmp_path))
    # At nodes the trilinear lattice gives the stored rotation (-y, x) back... (y, -x).
    xs = np.array([[0.5, 0.0, 0.0], [0.5, -0.5, 1.0]])
    np.testing.assert_allclose(
        field_at(scene.field, xs, 0.0), np.stack([xs[:, 1], -xs[:, 0], 0 * xs[:, 0]], -1), atol=1e-6
    )
    # Saved elsewhere, the path is rewritten relative to the new folder and still loads.
    out = tmp_path / "elsewhere" / "deep" / "copy.toml"
    flowjax.save_scene(scene, out)
    assert 'file = "../../scenes/wind/data.npz"' in out.read_text()
    assert_same_scene(scene, flowjax.load_scene(out))


def test_imported_lattice_with_times(tmp_path):
    v = lattice(tmp_path)
    both = np.stack([v, 3 * v])
    np.savez(
        tmp_path / "timed.npz",
        lower=-np.ones(3),
        upper=np.ones(3),
        velocity=both,
        times=np.array([0.0, 1.0]),
    )
    scene = flowjax.load_scene(
        write(tmp_path, "s.toml", scene_with('kind = "imported"\nfile = "timed.npz"'))
    )
    round_trip(tmp_path / "s.toml", tmp_path)
    ts, scales = np.array([0.0, 0.5, 1.0, 2.0]), np.array([1.0, 2.0, 3.0, 3.0])  # linear in t
    got = field_at(scene.field, np.broadcast_to([0.5, 0.0, 0.0], (4, 3)), ts)
    np.testing.assert_allclose(got, np.outer(scales, [0, -0.5, 0]), atol=1e-6)


def test_pickled_npz_is_refused(tmp_path):
    obj = np.empty(2, dtype=object)
    obj[0], obj[1] = {"a": 1}, [1, 2]
    np.savez(tmp_path / "evil.npz", lower=-np.ones(3), upper=np.ones(3), velocity=obj)
    with pytest.raises(flowjax.SceneError) as info:
        flowjax.load_scene(
            write(tmp_path, "s.toml", scene_with('kind = "imported"\nfile = "evil.npz"'))
        )
    (line,) = info.value.problems
    assert "primitives[0].file" in line and "pickled" in line and "refused" in line


@pytest.mark.parametrize(
    "arrays, words",
    [
        ({"lower": np.zeros(3), "upper": np.ones(3)}, "no array 'velocity'"),
        (
            {"lower": np.zeros(3), "upper": np.ones(3), "velocity": np.zeros((4, 4, 3))},
            "velocity must have shape (nx, ny, nz, 3), got (4, 4, 3)",
        ),
        (
            {"lower": np.ones(3), "upper": np.zeros(3), "velocity": np.zeros((2, 2, 2, 3))},
            "need finite lower < upper",
        ),
        (
            {"lower": np.zeros(3), "upper": np.ones(3), "velocity": np.full((2, 2, 2, 3), np.nan)},
            "velocity holds NaN",
        ),
        (
            {
                "lower": np.zeros(3),
                "upper": np.ones(3),
                "velocity": np.zeros((2, 2, 2, 3)),
                "extra": np.zeros(1),
            },
            "unknown array 'extra'",
        ),
    ],
)
def test_bad_lattices(arrays, words, tmp_path):
    np.savez(tmp_path / "w.npz", **arrays)
    with pytest.raises(flowjax.SceneError) as info:
        flowjax.load_scene(
            write(tmp_path, "s.toml", scene_with('kind = "imported"\nfile = "w.npz"'))
        )
    assert any(words in p and "primitives[0].file" in p for p in info.value.problems), (
        info.value.problems
    )


def test_mesh_emitter_path_is_relative(tmp_path):
    import trimesh

    folder = tmp_path / "a"
    folder.mkdir()
    trimesh.creation.box().export(folder / "box.obj")
    text = scene_with(
        'kind = "uniform"\nvelocity = [0, 0, 1]',
        '[[emitters]]\nkind = "mesh"\nfile = "box.obj"\nrate = 10.0\n',
    )
    scene = flowjax.load_scene(write(folder, "s.toml", text))
    assert len(scene.emitters) == 1
    out = tmp_path / "b" / "s.toml"
    flowjax.save_scene(scene, out)
    assert 'file = "../a/box.obj"' in out.read_text()
    assert_same_scene(scene, flowjax.load_scene(out))


def test_mesh_emitter_reads_the_files_up_axis(tmp_path):
    tri = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 2.0, 1.5]])
    mesh = flowjax.Mesh(tri, [[0, 1, 2]])
    flowjax.io.write_mesh(mesh, tmp_path / "y.obj")  # Y up, as OBJ readers assume
    flowjax.io.write_mesh(mesh, tmp_path / "z.obj", up="z")

    def emitter(extra):
        text = scene_with(
            'kind = "uniform"\nvelocity = [0, 0, 1]',
            f'[[emitters]]\nkind = "mesh"\nrate = 10.0\n{extra}\n',
        )
        return flowjax.load_scene(write(tmp_path, "s.toml", text)).emitters[0]

    for extra in ('file = "y.obj"', 'file = "y.obj"\nup = "y"', 'file = "z.obj"\nup = "z"'):
        np.testing.assert_allclose(np.asarray(emitter(extra).mesh.vertices), tri, atol=1e-7)
    with pytest.raises(flowjax.SceneError, match=r'emitters\[0\]\.up: expected one of "y", "z"'):
        emitter('file = "z.obj"\nup = "up"')


def test_nothing_is_evaluated(tmp_path):
    # A kind or a parameter that names Python code is just an unknown string.
    text = scene_with("kind = \"__import__('os').system\"")
    with pytest.raises(flowjax.SceneError, match="primitives\\[0\\].kind"):
        flowjax.load_scene(write(tmp_path, "s.toml", text))


# -- turbulence ------------------------------------------------------------------------------


def test_turbulence_is_simulated_when_first_used_and_round_trips(tmp_path, capsys):
    # Reading a scene checks it and simulates nothing (so `flowjax check` is quick); the
    # vortex population is simulated, once, when the field is first read. Then the scene,
    # with every kind of source distribution, round-trips: one scene for both checks, so
    # that the simulation (a program per population structure) is compiled once.
    import flowjax._app._cli as cli

    body = textwrap.dedent("""\
        kind = "turbulence"
        seed = 3
        capacity = 8
        weight = 0.5
        [[primitives.sources]]
        region = { kind = "sphere", center = [0.0, 0.0, 0.0], radius = 0.5 }
        rate = 20.0
        lifetime = { kind = "uniform", low = 0.2, high = 0.4 }
        radius = { kind = "lognormal", median = 0.2, sigma = 0.3 }
        strength = 2.0
        axis = [0.0, 0.0, 1.0]
        growth = 1.5
    """)
    text = (
        scene_with('kind = "uniform"\nvelocity = [0.1, 0, 0]')
        + f'[[primitives]]\nname = "turb"\n{body}'
    )
    path = write(tmp_path, "t.toml", text)
    traced = []
    listen = lambda event, seconds, **kw: traced.append(kw.get("fun_name"))  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        assert cli.main(["check", str(path)]) == 0
        assert "turb (turbulence)" in capsys.readouterr().out
        scene = flowjax.load_scene(path)
        assert not [n for n in traced if "simulate" in str(n)], traced
        field = scene.field
        simulated = [n for n in traced if "simulate" in str(n)]
        assert simulated, traced
        assert scene.field is field and [n for n in traced if "simulate" in str(n)] == simulated
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert isinstance(field.fields[1], flowjax.TurbulentFlow)
    assert int(field.fields[1].states.spawned[-1]) > 0  # vortices were born
    s1, s2 = round_trip(path, tmp_path)
    assert int(s1.field.fields[1].states.spawned[-1]) > 0


# -- hostile input: sizes, missing keys, odd TOML --------------------------------------------

UNIFORM = 'kind = "uniform"\nvelocity = [0, 0, 0]'
TURBULENCE = (
    '[[primitives]]\nname = "t"\nkind = "turbulence"\n{extra}\n'
    '[[primitives.sources]]\nregion = {{ kind = "point", position = [0, 0, 0] }}\n'
    "rate = 1.0\nradius = 0.1\nstrength = 0.1\n"
)
PATH_TARGET = '[[targets]]\nkind = "path"\npath = [[0, 0, 0], [1, 0, 0]]\nseeds = [[0, 0, 0]]\n'

# Each asks for a size past its documented limit, or for one that does not fit the type the
# library stores it in: refused by name, before anything is allocated.
HOSTILE = [
    (
        scene_with(
            UNIFORM,
            '[[targets]]\nkind = "reach"\nregion = { kind = "sphere", center = [0, 0, 0], '
            'radius = 1 }\nseeds = { kind = "box", lower = [0, 0, 0], upper = [1, 1, 1], '
            "count = 1000000000 }\n",
        ),
        "targets[0].seeds.count",
        "past the limit of 1,000,000",
    ),
    (
        scene_with(
            UNIFORM,
            PATH_TARGET.replace(
                "path = [[0, 0, 0], [1, 0, 0]]",
                "path = { control_points = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], "
                "samples = 1000000000 }",
            ),
        ),
        "targets[0].path.samples",
        "past the limit of 1,000,000",
    ),
    (
        scene_with(
            UNIFORM,
            '[[regularizers]]\nkind = "kinetic_energy"\npoints = { kind = "grid", '
            "lower = [0, 0, 0], upper = [1, 1, 1], shape = [10000, 10000, 10000] }\n",
        ),
        "regularizers[0].points.shape[0]",
        "past the limit of 1,024",
    ),
    (
        scene_with(
            UNIFORM,
            '[[regularizers]]\nkind = "kinetic_energy"\npoints = { kind = "grid", '
            "lower = [0, 0, 0], upper = [1, 1, 1], shape = [1024, 1024, 1024] }\n",
        ),
        "regularizers[0].points.shape",
        "expected at most 10,000,000 grid points",
    ),
    (
        scene_with(UNIFORM, TURBULENCE.format(extra="capacity = 1000000000000")),
        "primitives[1].capacity",
        "past the limit of 1,000,000",
    ),
    (
        scene_with(UNIFORM, TURBULENCE.format(extra="seed = 18446744073709551616")),
        "primitives[1].seed",
        "expected a seed, an integer in [0, 2**32 - 1]",
    ),
    (scene_with(UNIFORM, "[output]\nseed = 4294967296\n"), "output.seed", "[0, 2**32 - 1]"),
    (
        scene_with(UNIFORM, "[output]\ncapacity = 1000000000000\n"),
        "output.capacity",
        "past the limit of 10,000,000",
    ),
    (scene_with(UNIFORM, "[output]\ndpi = 1000000000\n"), "output.dpi", "past the limit of 1,200"),
    (
        scene_with(
            UNIFORM,
            "[output.camera]\nposition = [5, 5, 5]\ntarget = [0, 0, 0]\nwidth = 1000000000\n",
        ),
        "output.camera.width",
        "past the limit of 16,384",
    ),
    (
        scene_with(UNIFORM, '[[emitters]]\nkind = "point"\nposition = [0, 0, 0]\nrate = 1e30\n'),
        "emitters[0].rate",
        "past the limit of 1e+09",
    ),
    (
        scene_with(UNIFORM).replace("n_steps = 4", "n_steps = 1" + "0" * 30),
        "time.n_steps",
        "does not fit in 64 bits",
    ),
    (
        scene_with(UNIFORM).replace("n_steps = 4", "n_steps = 10000000"),
        "time.n_steps",
        "past the limit of 1,000,000",
    ),
    (
        scene_with('kind = "source"\nposition = [0, 0, 0]\nstrength = 1e39'),
        "primitives[0].strength",
        "does not fit in float32",
    ),
    (
        scene_with('kind = "spline_flow"\n[primitives.spline]\nclamped = true'),
        "primitives[0].spline.control_points",
        "missing (required)",
    ),
    (
        scene_with(UNIFORM, PATH_TARGET.replace("path = [[0, 0, 0], [1, 0, 0]]\n", "")),
        "targets[0].path",
        "missing (required)",
    ),
    (
        scene_with(UNIFORM, PATH_TARGET.replace("seeds = [[0, 0, 0]]\n", "")),
        "targets[0].seeds",
        "missing (required)",
    ),
]


@pytest.mark.parametrize("text, key, words", HOSTILE)
def test_hostile_sizes_and_missing_keys(text, key, words, tmp_path):
    test_validation_messages(text, key, words, tmp_path)


def test_memory_estimate_refuses_what_the_machine_cannot_hold(tmp_path, monkeypatch):
    # Each size within its own limit; together 10^6 frames of 10^6 seeds (12 TB of
    # positions alone), named by the key that drives it.
    text = scene_with(
        UNIFORM + '\nfit = ["velocity"]',
        PATH_TARGET.replace(
            "seeds = [[0, 0, 0]]",
            'seeds = { kind = "box", lower = [0, 0, 0], upper = [1, 1, 1], count = 1000000 }',
        ),
    ).replace("n_steps = 4", "n_steps = 1000000")
    test_validation_messages(text, "targets[0].seeds", "the fit (1000001 frames", tmp_path)
    # The same estimate against a smaller budget (a small machine, or a shared one).
    monkeypatch.setenv("FLOWJAX_MEMORY_BUDGET", "0.001")
    small = scene_with(UNIFORM, "[output]\ndpi = 1200\n")
    test_validation_messages(small, "output.dpi", "a plot at dpi 1200 needs about", tmp_path)
    monkeypatch.setenv("FLOWJAX_MEMORY_BUDGET", "1")
    flowjax.load_scene(write(tmp_path, "ok.toml", small))


def test_deep_nesting_is_refused_by_name(tmp_path):
    for depth, words in ((2000, "nested too deeply"), (100, "x[0][0]")):
        path = write(tmp_path, "deep.toml", HEAD + "x = " + "[" * depth + "]" * depth + "\n")
        with pytest.raises(flowjax.SceneError, match=r"deep\.toml") as info:
            flowjax.load_scene(path)
        assert "nested too deeply" in str(info.value) and words in str(info.value)


def test_a_found_line_break_is_escaped_in_the_problem(tmp_path):
    # U+0085 and U+2028 break lines for `str.splitlines`; the problem stays one line.
    path = write(tmp_path, "bad.toml", 'schema_version = "\\u0085\\u2028x"\n')
    with pytest.raises(flowjax.SceneError) as info:
        flowjax.load_scene(path)
    text = str(info.value)
    line = next(p for p in info.value.problems if ":schema_version:" in p)
    assert "\\u0085\\u2028x" in line
    assert any(row.strip() == line for row in text.splitlines())


def test_a_byte_order_mark_is_accepted(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + scene_with(UNIFORM).encode())
    assert flowjax.load_scene(path).primitives == ("p",)


# -- the scene fuzz test ---------------------------------------------------------------------
#
# Mutations of a scene that uses most of the schema (deleted keys, values of the wrong type,
# sizes past every limit, deep nesting) through `flowjax check`, in-process, under an address
# space cap: each must end with exit 0, or exit 1 and problems that name the file and a key;
# never a traceback, never an allocation past the cap.

FUZZ_TURBULENCE = TURBULENCE.format(extra="capacity = 16\nseed = 3")
FUZZ_BASE = scene_with(
    'kind = "spline_flow"\nstrength = 2.0\nradius = 0.3\nfit = ["control_points", "strength"]\n'
    "[primitives.spline]\ncontrol_points = [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0]]\n"
    "clamped = true\n",
    '[[primitives]]\nname = "wind"\nkind = "uniform"\nvelocity = [0.1, 0, 0]\n'
    f"weight = {KEYED}\n"
    '[[targets]]\nkind = "path"\nname = "follow"\npath = [[0, 0, 0], [1, 0, 0], [2, 1, 0]]\n'
    'seeds = { kind = "disc", center = [0, 0, 0], normal = [1, 0, 0], radius = 0.05, '
    "count = 4, seed = 1 }\n"
    '[[targets]]\nkind = "reach"\nregion = { kind = "box", lower = [2, 0, -1], '
    "upper = [4, 2, 1] }\nseeds = [[0, 0, 0]]\n"
    '[[regularizers]]\nkind = "smoothness"\nprimitive = "p"\n'
    '[[regularizers]]\nkind = "kinetic_energy"\npoints = { kind = "grid", lower = [0, 0, 0], '
    "upper = [1, 1, 1], shape = [2, 2, 2] }\n"
    '[[emitters]]\nkind = "disc"\ncenter = [0, 0, 0]\nnormal = [1, 0, 0]\nradius = 0.1\n'
    "rate = 10.0\nlifetime = 2.0\n"
    '[solver]\nmax_steps = 3\n[output]\nframes = 4\ncapacity = 64\ndpi = 40\nrender = ["exr"]\n'
    "[output.camera]\nposition = [5, 5, 5]\ntarget = [0, 0, 0]\nwidth = 32\nheight = 24\n"
    "[output.velocity]\nplane = { origin = [0, 0, 0], extent = [0, 1, 0, 1], resolution = 4 }\n",
)


def _key_paths(doc, prefix=()):
    """Every key path of a parsed document, tables and arrays included."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc)
    for k, v in items:
        out.append((*prefix, k))
        if isinstance(v, dict | list):
            out += _key_paths(v, (*prefix, k))
    return out


# The default suite fuzzes the scene without turbulence; the slow suite adds it, and builds
# each accepted scene's field (which simulates the vortex population, compiling a program
# for every new size): `flowjax check` itself simulates nothing.
FUZZ_BASES = {"core": FUZZ_BASE, "turbulence": FUZZ_BASE + FUZZ_TURBULENCE}


def _nested(depth, leaf):
    for _ in range(depth):
        leaf = [leaf]
    return leaf


HOSTILE_VALUES = st.one_of(
    st.booleans(),
    st.integers(),
    st.sampled_from([0, -1, 1, 2**31, 2**32, 2**63, 2**64, 10**12, 10**30, -(10**30)]),
    st.floats(),
    st.sampled_from([1e308, -1e308, 1e39, 1e30, 5e-324, math.inf, -math.inf, math.nan]),
    st.text(max_size=4),
    st.lists(st.one_of(st.integers(-3, 3), st.floats(-2, 2), st.text(max_size=2)), max_size=5),
    st.dictionaries(st.sampled_from(["kind", "x", "count", "values"]), st.integers(), max_size=2),
    st.builds(_nested, st.integers(1, 60), st.sampled_from([0, 1.5, "a"])),
)


def _mutations(base):
    return st.tuples(
        st.sampled_from(_key_paths(tomllib.loads(base))),
        st.one_of(st.just("delete"), st.tuples(st.just("set"), HOSTILE_VALUES)),
    )


def _mutate(doc, path, op):
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if isinstance(parent, dict) and not isinstance(path[-1], str):
        raise KeyError(path[-1])  # an earlier mutation made a table of a list: no TOML for it
    if op == "delete":
        del parent[path[-1]]
    else:
        parent[path[-1]] = op[1]


@contextlib.contextmanager
def _address_space_cap(extra_bytes):
    """Cap this process's address space at its current size plus `extra_bytes`."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    with open("/proc/self/statm") as f:
        size = int(f.read().split()[0]) * resource.getpagesize()
    cap = size + extra_bytes
    resource.setrlimit(resource.RLIMIT_AS, (cap if hard < 0 else min(cap, hard), hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def _fuzz_check(tmp_path, base, mutations, counts, build=False):
    import copy as copy_
    import io

    import flowjax._app._cli as cli

    doc = copy_.deepcopy(tomllib.loads(base))
    for path, op in mutations:
        try:
            _mutate(doc, path, op)
        except (KeyError, IndexError, TypeError):  # an earlier mutation removed the path
            pass
    path = tmp_path / "fuzz.toml"
    path.write_text(dumps(doc))
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        code = cli.main(["check", str(path)])
    text = out.getvalue()
    assert "Traceback" not in text, text
    if code == 0 and build:
        # `check` reads and checks the file; turbulence is simulated when the field is
        # first used, and what that finds is a SceneError too, naming the file's keys.
        try:
            flowjax.load_scene(path).field  # noqa: B018
        except flowjax.SceneError as err:
            code, text = 1, "\n".join([f"{path}: invalid", *err.problems])
    if code == 0:
        counts["ok"] += 1
        return
    assert code == 1, text
    problems = [line.strip() for line in text.splitlines()[1:]]
    assert problems, text
    for line in problems:
        assert line.startswith(f"{path}"), text
    # At least one problem names a key (file:key: ...), not just the file.
    assert any(line.startswith(f"{path}:") for line in problems), text
    counts["refused"] += 1


def _run_fuzz(tmp_path, n, base, build=False):
    import collections

    import hypothesis

    # Fuzzed scenes may ask for anything: the memory check refuses what needs more than
    # 1 GiB, so `check` stays far below the cap whatever it accepts.
    # The same scenes every run, so CI is repeatable; FLOWJAX_FUZZ_EXPLORE=<count> draws
    # that many fresh random scenes instead, to look for new failures.
    explore = os.environ.get("FLOWJAX_FUZZ_EXPLORE")
    counts = collections.Counter()
    n = int(explore) if explore else n
    test = hypothesis.settings(
        max_examples=n,
        derandomize=not explore,
        deadline=None,
        database=None,
        suppress_health_check=list(hypothesis.HealthCheck),
    )(
        given(st.lists(_mutations(base), min_size=1, max_size=3))(
            lambda m: _fuzz_check(tmp_path, base, m, counts, build)
        )
    )
    flowjax.load_scene(write(tmp_path, "base.toml", base))  # valid; compiled before the cap
    mp = pytest.MonkeyPatch()
    mp.setenv("FLOWJAX_MEMORY_BUDGET", "1")
    try:
        with _address_space_cap(8 * 2**30):
            test()
    finally:
        mp.undo()
    print(f"scene fuzz: {n} mutated scenes: {counts['ok']} OK, {counts['refused']} refused")
    assert counts["ok"] + counts["refused"] == n


def test_check_survives_mutated_scenes(tmp_path):
    _run_fuzz(tmp_path, 25, FUZZ_BASES["core"])


@pytest.mark.slow
@pytest.mark.parametrize("base", sorted(FUZZ_BASES))
def test_check_survives_many_mutated_scenes(tmp_path, base):
    _run_fuzz(tmp_path, 400, FUZZ_BASES[base], build=base == "turbulence")
