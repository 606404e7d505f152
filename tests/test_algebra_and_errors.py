"""Superposition and the field algebra, `sample`, dtypes, and every documented error."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax

from .helpers import FAST_COMPILE, Ramp, parametrize, values

X = [0.9, -0.4, 0.3]
POINTS = np.random.default_rng(0).uniform(-2, 2, (6, 3)) + np.array([0.0, 0.0, 2.5])


def _three():
    return (
        flowjax.Source([0.1, 0.2, 0.3], 1.5),
        flowjax.LineVortex([0.0, 0.0, 0.0], [0.0, 1.0, 1.0], 0.7),
        flowjax.Uniform([0.5, -1.0, 0.25]),
    )


# ---------------------------------------------------------------------------------------
# Superposition (Gates 1994, eq. 4.18-4.19) and the algebra.


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _values_of(fields, points, t):
    return [jax.vmap(lambda x: f(x, t))(points) for f in fields]


def values_of(fields, points=POINTS, t=0.0) -> list[np.ndarray]:
    """The velocities of each of `fields` at `points`: one compiled program for a test's
    fields (a program apiece would pay XLA's fixed cost per program for each)."""
    points = jnp.asarray(np.asarray(points, dtype=np.float32))
    return [np.asarray(v) for v in _values_of(list(fields), points, jnp.asarray(t, points.dtype))]


def test_superposition_is_the_weighted_sum():
    f, g, h = _three()
    t = 0.7
    field = flowjax.Superposition([f, g, h], [2.0, lambda t: t**2, Ramp(0.5, -1.0)])
    default = flowjax.Superposition([f, g, h])
    vf, vg, vh, v_field, _ = values_of([f, g, h, field, default], POINTS, t)
    expected = 2.0 * vf + t**2 * vg + (0.5 - t) * vh
    np.testing.assert_allclose(v_field, expected, rtol=1e-5, atol=1e-6)
    # The same program at t = 0, for the default weights.
    vf, vg, vh, _, v_default = values_of([f, g, h, field, default], POINTS, 0.0)
    np.testing.assert_allclose(v_default, vf + vg + vh, rtol=1e-5, atol=1e-6)


def test_sum_flattens():
    f, g, h = _three()
    total = f + g + h
    assert isinstance(total, flowjax.Superposition)
    assert total.fields == (f, g, h)
    assert [float(w) for w in total.weights] == [1.0, 1.0, 1.0]
    four = (f + g) + (h + f)
    assert len(four.fields) == 4
    weighted = 2.0 * f + 3.0 * g
    assert weighted.fields == (f, g)
    assert [float(w) for w in weighted.weights] == [2.0, 3.0]
    v_weighted, vf, vg = values_of([weighted, f, g])
    np.testing.assert_allclose(v_weighted, 2 * vf + 3 * vg, rtol=1e-5)


def test_negation_and_difference():
    f, g, _ = _three()
    v_neg, v_diff, v_zero, vf, vg = values_of([-f, f - g, f - f, f, g])
    np.testing.assert_allclose(v_neg, -vf)
    np.testing.assert_allclose(v_diff, vf - vg, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(v_zero, 0.0)


def test_python_sum():
    f, g, h = _three()
    assert sum([f]) is f
    v_sum, v_plus = values_of([sum([f, g, h]), f + g + h])
    np.testing.assert_allclose(v_sum, v_plus, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    "weight",
    [2.5, 3, jnp.array(2.5), np.float32(2.5), np.array(2.5), lambda t: 2.5, Ramp(2.5, 0.0)],
    ids=["float", "int", "jax", "np-scalar", "np-0d", "callable", "module"],
)
def test_scaling_by_a_scalar(weight):
    f, _, _ = _three()
    left, right = weight * f, f * weight
    assert isinstance(left, flowjax.Superposition) and isinstance(right, flowjax.Superposition)
    v_left, v_right, vf = values_of([left, right, f])
    expected = float(weight(0.0) if callable(weight) else weight) * vf
    np.testing.assert_allclose(v_left, expected, rtol=1e-6)
    np.testing.assert_allclose(v_right, expected, rtol=1e-6)


def test_algebra_errors():
    f, g, _ = _three()
    with pytest.raises(TypeError):
        f * g
    with pytest.raises(TypeError):
        f + 1.0
    with pytest.raises(TypeError):
        f - 1.0
    with pytest.raises(ValueError, match="scalar"):
        f * jnp.ones(3)
    with pytest.raises(ValueError, match="scalar"):
        jnp.ones(3) * f


def test_superposition_validation():
    f, g, _ = _three()
    with pytest.raises(ValueError, match=r"`fields\[1\]`"):
        flowjax.Superposition([f, "g"])
    with pytest.raises(ValueError, match="2 fields but 1 weights"):
        flowjax.Superposition([f, g], [1.0])
    with pytest.raises(ValueError, match=r"`weights\[0\]`"):
        flowjax.Superposition([f], [jnp.ones(3)])


# ---------------------------------------------------------------------------------------
# Parameters: trainable leaves and dtypes.


def _every_primitive():
    u = flowjax.Uniform([1.0, 0.0, 0.0])
    return {
        "uniform": (flowjax.Uniform([1, 2, 3]), 1),
        "generalized-uniform": (
            flowjax.GeneralizedUniform([0.0, 1.0, 0.0], fx=lambda y, z, t: y * z),
            1,
        ),
        "source": (flowjax.Source([0, 0, 0], 1.0), 3),
        "sink": (flowjax.Sink([0.0, 0.0, 1.0], 2, core_radius=0.5), 3),
        "dipole": (flowjax.Dipole([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 2),
        "vortex": (flowjax.LineVortex([0.0, 0.0, 0.0], [0, 0, 1], 1.0, 0.2, "lamb-oseen"), 4),
        "directed": (flowjax.DirectedFlow([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0, 2.0, 3), 5),
        "rigid": (flowjax.RigidMotion(u, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 0.5), 5),
        "sum": (u + 2.0 * u, 4),
    }


def test_trainable_leaves_are_arrays():
    for name, (field, count) in _every_primitive().items():
        params, _ = eqx.partition(field, eqx.is_inexact_array)
        leaves = jax.tree_util.tree_leaves(params)
        assert len(leaves) == count, name
        assert all(isinstance(leaf, jax.Array) for leaf in leaves), name
        assert all(leaf.dtype == jnp.float32 for leaf in leaves), name
        # Nothing numeric is left in the static part.
        rest = jax.tree_util.tree_leaves(eqx.filter(field, eqx.is_inexact_array, inverse=True))
        assert not any(isinstance(leaf, int | float | np.ndarray) for leaf in rest), name


# float64 by default: there a leaf or constant left in float32 would show (in float32, the
# default precision, every other test's fields are float32 too); float32 in the slow suite.
@parametrize("precision", ["float32", "float64"], default=["float64"])
def test_output_dtype(precision, request):
    if precision == "float64":
        request.getfixturevalue("x64")
    fields = {name: field for name, (field, _) in _every_primitive().items()}
    for name, field in fields.items():
        for leaf in jax.tree_util.tree_leaves(eqx.filter(field, eqx.is_inexact_array)):
            assert leaf.dtype == precision, name
    # One evaluation of everything at once: any stray dtype would promote the sum. The
    # dtype is decided when `sample` is traced, so it is read from the trace
    # (`jax.eval_shape`), without compiling a program that would not change it.
    everything = flowjax.Superposition(list(fields.values()))

    def dtype_of_sample(field, points):
        return jax.eval_shape(lambda: flowjax.sample(field, points)).dtype

    assert dtype_of_sample(everything, POINTS[:2]) == precision
    # Integer points are converted to the default float (`sample` converts them, whatever
    # the field: one whose velocity depends on the point shows it, and traces quickly).
    assert dtype_of_sample(fields["source"], np.array([[1, 2, 3], [0, 1, 2]])) == precision


# ---------------------------------------------------------------------------------------
# sample.


def test_sample_shapes_and_chunks():
    field = 0.5 * flowjax.Source([0.1, 0.2, 0.3], 1.5)
    rng = np.random.default_rng(1)
    # float32, as the field: a float64 array would be converted by an eager program per shape.
    flat = (rng.uniform(-2, 2, (8, 3)) + 2.5).astype(np.float32)
    by_vmap = values(field, flat, 0.3)  # a plain jitted `jax.vmap`
    assert flowjax.sample(field, flat[0], 0.3).shape == (3,)
    np.testing.assert_allclose(
        flowjax.sample(field, flat[0], 0.3), by_vmap[0], rtol=1e-5, atol=1e-7
    )
    np.testing.assert_allclose(
        flowjax.sample(field, flat[:5], 0.3), by_vmap[:5], rtol=1e-5, atol=1e-7
    )
    grid = flowjax.sample(field, flat.reshape(2, 4, 3), 0.3)
    assert grid.shape == (2, 4, 3)
    np.testing.assert_allclose(grid.reshape(8, 3), by_vmap, rtol=1e-5, atol=1e-7)
    # Chunks smaller than the batch, dividing it or not.
    for chunk_size in (3, 4):
        chunked = flowjax.sample(field, flat, 0.3, chunk_size=chunk_size)
        np.testing.assert_allclose(chunked, by_vmap, rtol=1e-5, atol=1e-7)
    assert flowjax.sample(field, np.zeros((0, 3))).shape == (0, 3)


@pytest.mark.parametrize("shape", [(5, 2), (3, 4), (), (2,), (4, 3, 1)])
def test_sample_rejects_bad_points(shape):
    with pytest.raises(ValueError, match="`points`"):
        flowjax.sample(flowjax.Uniform([1.0, 0.0, 0.0]), np.zeros(shape))


def test_sample_rejects_bad_arguments():
    with pytest.raises(ValueError, match="`chunk_size`"):
        flowjax.sample(flowjax.Uniform([1.0, 0.0, 0.0]), np.zeros((4, 3)), chunk_size=0)
    with pytest.raises(ValueError, match="`field`"):
        flowjax.sample(lambda x, t: x, np.zeros((4, 3)))


# ---------------------------------------------------------------------------------------
# Shape errors at trace time, naming the argument.


@pytest.mark.parametrize("name", list(_every_primitive()))
def test_point_of_wrong_shape(name):
    field, _ = _every_primitive()[name]
    for bad in (jnp.zeros(2), jnp.zeros((1, 3)), jnp.zeros(())):
        with pytest.raises(ValueError, match="`x`"):
            field(bad, 0.0)
    with pytest.raises(ValueError, match="`x`"):
        flowjax.jacobian(field, jnp.zeros(2))


_P, _D = [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]
_U = flowjax.Uniform([1.0, 0.0, 0.0])
BAD_SHAPES = [
    (lambda: flowjax.Uniform([1.0, 2.0]), "velocity"),
    (lambda: flowjax.GeneralizedUniform([1.0]), "velocity"),
    (lambda: flowjax.GeneralizedUniform([1.0, 0.0, 0.0], fx=3.0), "fx"),
    (lambda: flowjax.Source([0.0, 0.0], 1.0), "position"),
    (lambda: flowjax.Source(_P, [1.0, 2.0]), "strength"),
    (lambda: flowjax.Source(_P, 1.0, core_radius=[0.1]), "core_radius"),
    (lambda: flowjax.Source(_P, 1j), "strength"),
    (lambda: flowjax.Sink([[0.0, 0.0, 0.0]], 1.0), "position"),
    (lambda: flowjax.Sink(_P, jnp.ones((1,))), "strength"),
    (lambda: flowjax.Dipole([0.0], [1.0, 0.0, 0.0]), "position"),
    (lambda: flowjax.Dipole(_P, 1.0), "moment"),
    (lambda: flowjax.LineVortex([0.0, 0.0], _D, 1.0), "position"),
    (lambda: flowjax.LineVortex(_P, [0.0, 1.0], 1.0), "axis"),
    (lambda: flowjax.LineVortex(_P, _D, [1.0, 1.0]), "strength"),
    (lambda: flowjax.LineVortex(_P, _D, 1.0, core_radius=[0.1, 0.2]), "core_radius"),
    (lambda: flowjax.LineVortex(_P, _D, 1.0, core="gaussian"), "core"),
    (lambda: flowjax.DirectedFlow([0.0, 0.0], _D), "position"),
    (lambda: flowjax.DirectedFlow(_P, [1.0, 0.0, 0.0, 0.0]), "direction"),
    (lambda: flowjax.DirectedFlow(_P, _D, a=[1.0, 2.0]), "a"),
    (lambda: flowjax.DirectedFlow(_P, _D, b=[1.0]), "b"),
    (lambda: flowjax.DirectedFlow(_P, _D, c=np.ones((2, 2))), "c"),
    (lambda: flowjax.DirectedFlow(_P, _D, profile="gaussian"), "profile"),
    (lambda: flowjax.RigidMotion(3.0), "field"),
    (lambda: flowjax.RigidMotion(_U, translation=[1.0, 0.0]), "translation"),
    (lambda: flowjax.RigidMotion(_U, axis=[1.0]), "axis"),
    (lambda: flowjax.RigidMotion(_U, angle=[0.1, 0.2]), "angle"),
    (lambda: flowjax.RigidMotion(_U, center=[0.0, 0.0]), "center"),
    (lambda: flowjax.translate(_U, [1.0, 2.0]), "translation"),
    (lambda: flowjax.rotate(_U, [0.0, 1.0], 0.3), "axis"),
    (lambda: flowjax.rotation_matrix(jnp.array([1.0, 0.0]), 0.3), "axis"),
]


@pytest.mark.parametrize("make, argument", BAD_SHAPES, ids=[a for _, a in BAD_SHAPES])
def test_parameter_of_wrong_shape(make, argument):
    with pytest.raises(ValueError, match=f"`{argument}`"):
        make()


@pytest.mark.parametrize(
    "make, argument",
    [
        (lambda: flowjax.Superposition([_U], [lambda t: jnp.ones(3)]), "weights[0]"),
        (lambda: flowjax.Source(_P, lambda t: jnp.ones(3)), "strength"),
        (lambda: flowjax.LineVortex(_P, _D, lambda t: jnp.ones(3)), "strength"),
    ],
    ids=["weight", "source-strength", "vortex-strength"],
)
def test_time_varying_parameter_of_wrong_shape(make, argument):
    # Only known when the function is called: a trace-time error naming the parameter.
    message = f"time-varying `{argument}` must return shape".replace("[", r"\[").replace("]", r"\]")
    with pytest.raises(ValueError, match=message):
        make()(jnp.array(X), 0.0)
    with pytest.raises(ValueError, match=message):
        _call(make(), jnp.array(X), jnp.asarray(0.0))


# ---------------------------------------------------------------------------------------
# Value errors at run time, inside jit.


@eqx.filter_jit(compiler_options=FAST_COMPILE)
def _call(field, x, t):
    return field(x, t)


def _raises_naming(field, message):
    with pytest.raises(eqx.EquinoxRuntimeError, match=message):
        jax.block_until_ready(_call(field, jnp.array(X), jnp.asarray(0.0)))


nan = float("nan")
BAD_VALUES = [
    (lambda: flowjax.Uniform([nan, 0.0, 0.0]), "Uniform: `velocity` holds NaN or inf"),
    (lambda: flowjax.Source(_P, nan), "Source: `strength` holds NaN or inf"),
    (lambda: flowjax.Source([0.0, float("inf"), 0.0], 1.0), "Source: `position` holds NaN"),
    (lambda: flowjax.Source(_P, lambda t: jnp.nan * t), "Source: `strength` holds NaN"),
    (lambda: flowjax.Source(_P, 1.0, -0.1), "Source: `core_radius` must be finite and >= 0"),
    (lambda: flowjax.Source(_P, 1.0, nan), "Source: `core_radius` must be finite and >= 0"),
    (lambda: flowjax.Sink(_P, nan), "Sink: `strength` holds NaN or inf"),
    (lambda: flowjax.Sink(_P, 1.0, -1.0), "Sink: `core_radius` must be finite and >= 0"),
    (lambda: flowjax.Dipole(_P, [nan, 0.0, 0.0]), "Dipole: `moment` holds NaN or inf"),
    (lambda: flowjax.Dipole([nan, 0.0, 0.0], _D), "Dipole: `position` holds NaN or inf"),
    (lambda: flowjax.LineVortex(_P, _D, nan), "LineVortex: `strength` holds NaN or inf"),
    (lambda: flowjax.LineVortex(_P, [nan, 0.0, 0.0], 1.0), "LineVortex: `axis` holds NaN"),
    (lambda: flowjax.LineVortex(_P, [0.0, 0.0, 0.0], 1.0), "LineVortex: `axis` must be nonzero"),
    (
        lambda: flowjax.LineVortex(_P, _D, 1.0, -0.2, "lamb-oseen"),
        "LineVortex: `core_radius` must be finite and >= 0",
    ),
    (lambda: flowjax.DirectedFlow(_P, _D, c=nan), "DirectedFlow: `c` holds NaN or inf"),
    (lambda: flowjax.DirectedFlow(_P, [0.0, 0.0, 0.0]), "DirectedFlow: `direction` must be"),
    (lambda: flowjax.DirectedFlow(_P, _D, a=0.0), "DirectedFlow: `a` must be finite and positive"),
    (lambda: flowjax.DirectedFlow(_P, _D, b=nan), "DirectedFlow: `b` must be finite and positive"),
    (
        lambda: flowjax.translate(flowjax.Source(_P, nan), [1.0, 0.0, 0.0]),
        "Source: `strength` holds NaN or inf",
    ),
    (
        lambda: flowjax.GeneralizedUniform([nan, 0.0, 0.0]),
        "GeneralizedUniform: `velocity` holds NaN or inf",
    ),
    (
        lambda: flowjax.RigidMotion(flowjax.Source(_P, 1.0), translation=[nan, 0.0, 0.0]),
        "RigidMotion: `translation` holds NaN or inf",
    ),
    (lambda: flowjax.RigidMotion(_U, axis=[nan, 0.0, 0.0], angle=1.0), "RigidMotion: `axis` holds"),
    (lambda: flowjax.RigidMotion(_U, axis=[0.0, 0.0, 0.0], angle=1.0), "`axis` must be nonzero"),
    (lambda: flowjax.RigidMotion(_U, angle=nan), "RigidMotion: `angle` holds NaN or inf"),
    # (The moved field must depend on the point: checks on values that cannot change the
    # result, a uniform flow's translation say, are free to be compiled away.)
    (
        lambda: flowjax.RigidMotion(flowjax.Source(_P, 1.0), center=[0.0, nan, 0.0]),
        "RigidMotion: `center` holds NaN",
    ),
    (lambda: flowjax.Superposition([_U], [nan]), r"Superposition: `weights\[0\]` is NaN"),
    (
        lambda: flowjax.Superposition([_U, _U], [1.0, lambda t: jnp.nan]),
        r"Superposition: `weights\[1\]` is NaN",
    ),
]


@pytest.mark.parametrize("make, message", BAD_VALUES, ids=[m for _, m in BAD_VALUES])
def test_bad_parameter_values_raise_inside_jit(make, message):
    _raises_naming(make(), message)


def test_bad_values_raise_from_sample():
    with pytest.raises(eqx.EquinoxRuntimeError, match="Source: `strength` holds NaN or inf"):
        jax.block_until_ready(flowjax.sample(flowjax.Source(_P, nan), POINTS))
