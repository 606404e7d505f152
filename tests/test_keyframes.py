"""`flowjax.Keyframes`: through the keys, held outside them, C1 (cubic), linear and step
modes, vector values, and use as a time-varying parameter and superposition weight."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax

TIMES = np.array([0.0, 0.5, 1.75, 2.0, 4.0])  # unequal spacing on purpose
VALUES = np.array([1.0, -2.0, 0.5, 3.0, 0.0])


@eqx.filter_jit
def _values(keys, t):
    return jax.vmap(keys)(t)


@eqx.filter_jit
def _slopes(keys, t):
    return jax.vmap(jax.jacfwd(keys))(t)


def _padded(fn, keys, t):
    # Every call is padded to a power of two of at least 32 times, so that one compiled
    # program per keyframe structure serves every test that evaluates it, whatever the
    # number of times it asks for.
    t = np.atleast_1d(np.asarray(t, dtype=float))
    size = max(32, 1 << int(np.ceil(np.log2(max(len(t), 1)))))
    out = fn(keys, jnp.asarray(np.pad(t, (0, size - len(t)), mode="edge")))
    return np.asarray(out)[: len(t)]


def _at(keys, t):
    """`keys` at each of the times `t`, as NumPy."""
    return _padded(_values, keys, t)


def _slope(keys, t):
    """The derivative of `keys` (by `jax.jacfwd`) at each of the times `t`, as NumPy."""
    return _padded(_slopes, keys, t)


@pytest.mark.parametrize("mode", ["cubic", "linear", "step"])
def test_passes_through_keys_and_holds_outside(x64, mode):
    keys = flowjax.Keyframes(TIMES, VALUES, interpolation=mode)
    np.testing.assert_allclose(np.asarray(_at(keys, TIMES)), VALUES, atol=1e-14)
    np.testing.assert_allclose(np.asarray(_at(keys, [-10.0, -1e-9])), VALUES[0], atol=1e-14)
    np.testing.assert_allclose(np.asarray(_at(keys, [4.0 + 1e-9, 100.0])), VALUES[-1], atol=1e-14)


def test_cubic_is_c1_across_keys(x64):
    keys = flowjax.Keyframes(TIMES, VALUES)
    h = 1e-5
    for tk in TIMES[1:-1]:
        # Second-order one-sided differences from either side of the key agree to O(h^2):
        # the first derivative is continuous.
        f = np.asarray(_at(keys, tk + h * np.array([-2.0, -1, 0, 1, 2])))
        left = (3 * f[2] - 4 * f[1] + f[0]) / (2 * h)
        right = (-3 * f[2] + 4 * f[3] - f[4]) / (2 * h)
        assert abs(left - right) < 1e-4 * max(1.0, abs(left)), (tk, left, right)
        # And it is the Catmull-Rom (centred-difference) slope.
        i = int(np.searchsorted(TIMES, tk))
        slope = (VALUES[i + 1] - VALUES[i - 1]) / (TIMES[i + 1] - TIMES[i - 1])
        np.testing.assert_allclose(left, slope, rtol=1e-3, atol=1e-4)
    # Zero slope at the end keys, matching the held values outside.
    d = np.asarray(_slope(keys, [TIMES[0] + 1e-9, TIMES[-1] - 1e-9]))
    np.testing.assert_allclose(d, 0.0, atol=1e-6)
    # Derivatives from autodiff agree with the finite differences away from keys.
    t = np.array([0.2, 1.0, 1.9, 3.0])
    fd = (np.asarray(_at(keys, t + h)) - np.asarray(_at(keys, t - h))) / (2 * h)
    np.testing.assert_allclose(np.asarray(_slope(keys, t)), fd, rtol=1e-6, atol=1e-8)


def test_linear_interpolates_linearly_and_is_only_c0(x64):
    keys = flowjax.Keyframes(TIMES, VALUES, interpolation="linear")
    mid = (TIMES[:-1] + TIMES[1:]) / 2
    np.testing.assert_allclose(
        np.asarray(_at(keys, mid)), (VALUES[:-1] + VALUES[1:]) / 2, atol=1e-14
    )
    np.testing.assert_allclose(
        np.asarray(_at(keys, [0.125])), VALUES[0] + 0.25 * (VALUES[1] - VALUES[0])
    )
    # The slopes either side of a key are those of the two segments.
    h = 1e-6
    tk = TIMES[1]
    left = (float(_at(keys, [tk])[0]) - float(_at(keys, [tk - h])[0])) / h
    right = (float(_at(keys, [tk + h])[0]) - float(_at(keys, [tk])[0])) / h
    np.testing.assert_allclose(left, (VALUES[1] - VALUES[0]) / (TIMES[1] - TIMES[0]), rtol=1e-6)
    np.testing.assert_allclose(right, (VALUES[2] - VALUES[1]) / (TIMES[2] - TIMES[1]), rtol=1e-6)


def test_step_holds_the_last_key(x64):
    keys = flowjax.Keyframes(TIMES, VALUES, interpolation="step")
    t = np.array([0.0, 0.49, 0.5, 1.0, 1.75, 1.99, 2.0, 3.9, 4.0, 5.0])
    want = np.array([1.0, 1.0, -2.0, -2.0, 0.5, 0.5, 3.0, 3.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(_at(keys, t)), want)


@pytest.mark.parametrize("mode", ["cubic", "linear", "step"])
def test_vector_and_array_values(x64, mode):
    rng = np.random.default_rng(0)
    values = rng.normal(size=(5, 4, 3))
    keys = flowjax.Keyframes(TIMES, values, interpolation=mode)
    assert keys.value_shape == (4, 3)
    out = np.asarray(_at(keys, np.array([-1.0, 0.5, 1.1, 9.0])))
    assert out.shape == (4, 4, 3)
    np.testing.assert_allclose(out[[0, 1, 3]], values[[0, 1, 4]], atol=1e-14)
    # Each entry is interpolated on its own, exactly as a scalar keyframe would be.
    for idx in [(0, 0), (3, 2)]:
        scalar = flowjax.Keyframes(TIMES, values[(slice(None),) + idx], interpolation=mode)
        np.testing.assert_allclose(out[2][idx], float(_at(scalar, [1.1])[0]), atol=1e-14)


def test_a_single_key_is_constant():
    keys = flowjax.Keyframes([1.0], [[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(np.asarray(_at(keys, [-5.0, 1.0, 7.0])), [[1.0, 2, 3]] * 3)


# Slow: keyframes in two places of one scene, in float64; keyframed weights and
# strengths in a superposition are checked by default (tests/test_simulated_field.py's
# test_sample_bake_and_superposition_with_keyframes), the curves themselves above.
@pytest.mark.slow
def test_as_source_strength_and_superposition_weight(x64):
    key_values = np.array([0.0, 2.0, 0.5])  # scaled in NumPy below (eagerly, a program)
    keys = flowjax.Keyframes([0.0, 1.0, 2.0], key_values)
    x = jnp.array([0.3, -0.4, 1.2])
    moving = flowjax.Source(position=[0.0, 0.0, 0.0], strength=keys)
    base = flowjax.Uniform([0.0, 1.0, 0.0])
    weighted = flowjax.Superposition([base], [keys])

    def along(field, ts):
        return jax.vmap(lambda t: field(x, t))(ts)

    # Every evaluation in one compiled program (a program apiece would pay XLA's fixed
    # cost three times more): the keyed source and weight at every time, the source of
    # each fixed strength `k_i` at its time `t_i` (the fixed sources differ only in that
    # leaf, so they are mapped over it), and the gradient of the weighted field (jitted:
    # an eager backward pass would compile a small program per operation).
    @eqx.filter_jit
    def evaluate(moving, weighted, fixed, ts_and_ks):
        ts, ks = ts_and_ks
        grad = eqx.filter_grad(lambda f: along(f, ts[1:2] * 2.0)[0, 1])(weighted)
        with_k = lambda k: eqx.tree_at(lambda s: s.strength, fixed, k)  # noqa: E731
        by_time = jax.vmap(lambda k, t: with_k(k)(x, t))(ks, ts)
        return along(moving, ts), along(weighted, ts), by_time, grad

    # (The times are arrays: `filter_jit` would compile a program for every distinct
    # Python float; the values are computed in NumPy, as slicing a JAX array eagerly
    # compiles a program per slice.)
    ts = np.array([0.0, 0.3, 1.0, 1.6, 2.5])
    ks = _at(keys, ts)
    fixed = flowjax.Source(position=[0.0, 0.0, 0.0], strength=1.0)
    v_moving, v_weighted, v_fixed, grad = jax.tree.map(
        np.asarray, evaluate(moving, weighted, fixed, jax.device_put(np.stack([ts, ks])))
    )
    for i, k in enumerate(ks):
        np.testing.assert_allclose(v_moving[i], v_fixed[i], rtol=1e-13)
        np.testing.assert_allclose(v_weighted[i], [0.0, k, 0.0], rtol=1e-13)
    # The keys are trainable leaves of the field, and gradients reach them (at t = 0.6).
    g_values = np.asarray(grad.weights[0].values)
    assert g_values.shape == (3,) and np.all(np.isfinite(g_values)) and g_values[1] > 0
    # Changing key values does not retrace.
    counted = eqx.filter_jit(eqx.debug.assert_max_traces(lambda f, t: f(x, t), max_traces=1))
    for scale in (1.0, 2.0, 3.0):
        counted(
            flowjax.Source([0.0, 0, 0], flowjax.Keyframes([0.0, 1, 2], scale * key_values)), 0.5
        )


@pytest.mark.parametrize(
    "args, match",
    [
        (([0.0, 1.0, 1.0], [1.0, 2.0, 3.0]), "times"),
        (([0.0, 2.0, 1.0], [1.0, 2.0, 3.0]), "times"),
        (([0.0, np.nan, 1.0], [1.0, 2.0, 3.0]), "times"),
        (([[0.0, 1.0]], [1.0, 2.0]), "times"),
        (([], []), "times"),
        (([0.0, 1.0], [1.0, 2.0, 3.0]), "values"),
        (([0.0, 1.0], 1.0), "values"),
        (([0.0, 1.0], [1.0, 2.0], "quadratic"), "interpolation"),
    ],
)
def test_bad_input_names_the_argument(args, match):
    with pytest.raises(ValueError, match=match):
        flowjax.Keyframes(*args)


def test_monotone_keys_never_overshoot():
    # A weight keyed 0 -> 1 -> 0 with a plateau: Catmull-Rom overshoots (its tangents at
    # the plateau's ends are nonzero); Fritsch-Carlson stays within every pair of keys.
    times, values = [0.0, 1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 1.0, 1.0, 0.0]
    ts = np.linspace(0.0, 4.0, 801)
    cubic = _at(flowjax.Keyframes(times, values), ts)
    mono = _at(flowjax.Keyframes(times, values, "monotone"), ts)
    assert cubic.min() < -0.01 or cubic.max() > 1.01
    assert mono.min() >= 0.0 and mono.max() <= 1.0
    np.testing.assert_allclose(mono[::200], values, atol=1e-6)
    # Monotone between monotone keys, and C^1: the slope is continuous at the keys.
    rising = mono[(ts >= 1.0) & (ts <= 2.0)]
    assert np.all(np.diff(rising) >= -1e-7)
    slope = np.gradient(mono, ts)
    for key in (1.0, 2.0, 3.0):
        i = int(round(key * 200))
        assert abs(slope[i - 2] - slope[i + 2]) < 0.15  # a kink (linear keys) gives ~1
