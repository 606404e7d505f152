"""Splines from drawn paths: least squares, the control-point count, knot insertion, and
scene spline flows drawn `from_target`."""

import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.interpolate

import flowjax
from flowjax._spline._from_path import (
    choose_control_points,
    clamped_knots,
    curve_deviation,
    design_from_path,
    insert_knot,
    least_squares_control_points,
    path_length,
    refine,
)


def _random_clamped(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)), clamped_knots(n)


@pytest.mark.parametrize("u", [0.3, 1.0, 2.5, 3.99])
def test_knot_insertion_matches_scipy(u):
    cp, knots = _random_clamped(7)
    t_ours, c_ours = insert_knot(knots, cp, u)
    t_ref, c_ref, _ = scipy.interpolate.insert(u, (knots, cp.T, 3))
    n = c_ours.shape[0]
    np.testing.assert_allclose(t_ours, t_ref)
    np.testing.assert_allclose(c_ours, np.asarray(c_ref).T[:n], atol=1e-12)


def test_refine_keeps_the_curve_and_its_per_point_values():
    cp, knots = _random_clamped(6, seed=3)
    strength = np.linspace(1.0, 2.0, 6)[:, None]
    t2, v2 = refine(knots, np.concatenate([cp, strength], axis=1))
    assert v2.shape[0] == 6 + 3  # one knot per span of the domain [0, 3]
    u = np.linspace(0.0, 3.0, 101)
    before = scipy.interpolate.BSpline(knots, np.concatenate([cp, strength], 1), 3)(u)
    after = scipy.interpolate.BSpline(t2, v2, 3)(u)
    np.testing.assert_allclose(after, before, atol=1e-12)
    # And flowjax's own BSpline agrees on the refined (non-uniform) curve (built and
    # evaluated in one compiled program: eagerly, each operation compiles its own).
    evaluate = jax.jit(lambda cp, knots, u: flowjax.BSpline(cp, knots).evaluate(u))
    ours = evaluate(v2[:, :3].astype(np.float32), t2.astype(np.float32), u.astype(np.float32))
    np.testing.assert_allclose(np.asarray(ours), before[:, :3], atol=1e-5)


def test_insert_knot_refuses_a_parameter_outside_the_domain():
    cp, knots = _random_clamped(5)
    with pytest.raises(ValueError, match="inside the domain"):
        insert_knot(knots, cp, 2.0)


def test_least_squares_recovers_a_sampled_spline():
    # Points of a clamped spline, parameterized by its own arc length (so chord-length
    # parameterization is nearly its own): the fit lies on the curve.
    cp = np.array([[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 1], [4, 0, 1], [5, 0, 0.0]])
    curve = scipy.interpolate.BSpline(clamped_knots(6), cp, 3)
    u = np.linspace(0.0, 3.0, 2001)
    pts = curve(u)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    path = np.stack([np.interp(np.linspace(0, s[-1], 200), s, pts[:, i]) for i in range(3)], 1)
    fitted = least_squares_control_points(path, 6)
    np.testing.assert_array_equal(fitted[[0, -1]], cp[[0, -1]])
    assert curve_deviation(fitted, path) < 0.02 * np.ptp(path, axis=0).max()


def test_the_count_follows_the_turning():
    s = np.linspace(0.0, 1.0, 80)[:, None]
    line = s * np.array([3.0, 0.0, 0.0])
    a = 4 * np.pi * s[:, 0]
    coil = np.stack([np.cos(a), np.sin(a), 0.3 * a], axis=1)
    n_line = choose_control_points(line, 0.01)
    n_coil = choose_control_points(coil, 0.02)
    assert n_line == 5
    assert n_coil > 12
    assert curve_deviation(least_squares_control_points(coil, n_coil), coil) <= 0.02


def test_from_path_chooses_strength_radius_and_stays_divergence_free():
    s = np.linspace(0.0, 1.0, 50, dtype=np.float32)
    path = np.stack([3 * s, np.sin(3 * s), 0 * s], axis=1)
    seeds = np.array([[0.0, 0.05, 0.0], [0.0, -0.05, 0.0], [0.0, 0.0, 0.05]], np.float32)
    flow = flowjax.SplineFlow.from_path(path, 2.0, seeds=seeds)
    d = design_from_path(np.asarray(path), 2.0, seeds=np.asarray(seeds))
    np.testing.assert_allclose(flow.strength, path_length(np.asarray(path)) / 2.0, rtol=1e-6)
    spread = float(np.max(np.linalg.norm(seeds - seeds.mean(0), axis=1)))
    assert 1.5 * spread <= float(flow.radius) == pytest.approx(d["radius"])
    np.testing.assert_allclose(flow.spline.control_points, d["control_points"], atol=1e-6)
    x = np.array([[1.0, 0.8, 0.1], [2.0, 0.5, -0.05], [0.5, 0.4, 0.0]], np.float32)

    @eqx.filter_jit  # one program (eagerly, every operation of the flow compiles its own)
    @jax.vmap
    def divergence_and_speed(x):
        # The Jacobian and the velocity from one trace of the flow.
        jac, v = jax.jacfwd(lambda q: (flow(q, 0.0),) * 2, has_aux=True)(x)
        return jnp.trace(jac), jnp.linalg.norm(v)

    div, speed = map(np.asarray, divergence_and_speed(x))
    assert np.all(np.abs(div) <= 1e-4 * (1 + np.max(speed)))
    assert np.max(speed) > 0.1  # the points are in the flow, not beside it
    with pytest.raises(ValueError, match="duration"):
        flowjax.SplineFlow.from_path(path, 0.0)
    with pytest.raises(ValueError, match="control_points"):
        flowjax.SplineFlow.from_path(path, 1.0, control_points=2)


SCENE = """
schema_version = 1
[time]
fps = 30.0
n_steps = 30
[[primitives]]
name = "hose"
kind = "spline_flow"
fit = ["control_points", "strength"]
{extra}
[primitives.spline]
{spline}
[[targets]]
kind = "path"
name = "arc"
path = [[0, 0, 0], [0.5, 0.2, 0], [1.0, 0.3, 0], [1.5, 0.2, 0], [2.0, 0, 0]]
seeds = [[0, 0.02, 0], [0, -0.02, 0]]
"""


def _scene(tmp_path, spline, extra=""):
    path = tmp_path / "drawn.toml"
    path.write_text(textwrap.dedent(SCENE.format(spline=spline, extra=extra)))
    return path


def test_a_scene_spline_drawn_from_its_target(tmp_path):
    path = _scene(tmp_path, 'from_target = "arc"\ncontrol_points = 6')
    scene = flowjax.load_scene(path)
    flow = scene.field.fields[0]
    tgt = scene.targets[0]
    d = design_from_path(np.asarray(tgt.path), 1.0, seeds=np.asarray(tgt.seeds), control_points=6)
    np.testing.assert_allclose(flow.spline.control_points, d["control_points"], atol=1e-6)
    np.testing.assert_allclose(flow.strength, np.full(6, d["strength"]), rtol=1e-6)
    assert any("from target 'arc'" in line for line in scene.choices)
    # Written back, the spline is explicit: the file reads the same without the target.
    out = tmp_path / "saved.toml"
    flowjax.save_scene(scene, out)
    assert "from_target" not in out.read_text()
    again = flowjax.load_scene(out).field.fields[0]
    np.testing.assert_array_equal(again.spline.control_points, flow.spline.control_points)
    assert flowjax.load_scene(out).choices == ()


@pytest.mark.parametrize(
    "spline, extra, key, words",
    [
        ('from_target = "nope"', "", "primitives[0].spline.from_target", 'expected one of "arc"'),
        (
            'from_target = "arc"\ncontrol_points = 2',
            "",
            "primitives[0].spline.control_points",
            "in [4, 64]",
        ),
        (
            'from_target = "arc"\ncontrol_points = 6',
            "strength = [1.0, 2.0]",
            "primitives[0].strength",
            "(6)",
        ),
        ('from_target = "arc"\nknots = [0, 1]', "", "primitives[0].spline", "knots"),
    ],
)
def test_drawn_spline_problems_name_the_key(tmp_path, spline, extra, key, words):
    path = _scene(tmp_path, spline, extra)
    with pytest.raises(flowjax.SceneError) as info:
        flowjax.load_scene(path)
    lines = info.value.problems
    assert any(line.startswith(f"{path}:{key}") and words in line for line in lines), lines
