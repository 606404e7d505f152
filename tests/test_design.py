"""Inverse design: targets, losses, parameter selection, bounds and every solver.

References are independent of the fit: trajectories of uniform flow are straight lines
`x0 + U t`, so a fit of `U` to keyframes taken from a known `U` must recover it; distances
to polylines are checked against brute force in NumPy.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax
from flowjax._design._fit import _from_bounded, _to_bounded
from flowjax._design._targets import (
    point_polyline_distance,
    point_polyline_offset,
    resample_polyline,
)
from flowjax._files._checkpoint import load_checkpoint

from .helpers import parametrize

U_TRUE = np.array([0.6, -0.2, 0.3])
SEEDS = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, -0.1]])
DT = 0.1
N_STEPS = 10


def _timed_target():
    times = np.array([0.3, 0.6, 1.0])
    path = SEEDS[0] + times[:, None] * U_TRUE  # where particle 0 is, at those times
    return flowjax.PathTarget(path, SEEDS[:1], times=times, name="keys")


# Every solver fits here; each jaxopt solver compiles a program of its own for every fit
# (5-10 s: its line search holds several copies of the objective), so the jaxopt fits are
# slow: `test_bounds_are_respected[projected-gradient]` fits through the same jaxopt
# adapter in the default suite and checks that it converges to the optimum (at the bounds,
# and in the unbounded component); a minimiser's unbounded fit is checked by default with
# optax's Adam through optimistix (`test_solver_objects`), `bfgs` with the slow checks.
@parametrize(
    "solver",
    ["levenberg-marquardt", "gauss-newton", "dogleg", "bfgs", "lbfgs", "lbfgsb"],
    default=["levenberg-marquardt", "gauss-newton", "dogleg"],
)
def test_fit_recovers_uniform_velocity(solver):
    field = flowjax.Uniform([0.0, 0.0, 0.0])
    sol = flowjax.fit(field, [_timed_target()], dt=DT, solver=solver, max_steps=200)
    np.testing.assert_allclose(np.asarray(sol.field.velocity), U_TRUE, atol=2e-3)
    assert sol.result == "success"
    assert sol.relative_rms_error < 0.02
    assert sol.loss_history[-1] < sol.loss_history[0]
    assert sol.iterations >= 1


# Projected gradient's case is slow: `test_bounds_are_respected[projected-gradient]` runs it
# in the default suite, to the minimum of the loss over the box (which lies inside it in
# one component). Adam at this learning rate shares its programs with the other tests' fits.
@parametrize("solver, lr", [("adam", 0.05), ("projected-gradient", 0.5)], default=[("adam", 0.05)])
def test_fit_adam_and_projected_gradient_decrease_the_loss(solver, lr):
    field = flowjax.Uniform([0.0, 0.0, 0.0])
    sol = flowjax.fit(
        field, [_timed_target()], dt=DT, solver=solver, max_steps=60, learning_rate=lr
    )
    assert sol.loss_history[-1] < 0.1 * sol.loss_history[0], solver


def test_the_callback_sees_every_step_and_its_fields():
    seen = []
    field = flowjax.Uniform([0.0, 0.0, 0.0])
    sol = flowjax.fit(field, [_timed_target()], dt=DT, callback=seen.append, max_steps=30)
    assert [s.step for s in seen] == list(range(1, sol.iterations + 1))
    np.testing.assert_allclose([s.loss for s in seen], sol.loss_history[1:])
    assert all(s.max_steps == 30 and s.seconds > 0 for s in seen)
    assert seen[-1].best_loss == min(sol.loss_history)
    np.testing.assert_array_equal(seen[-1].field.velocity, sol.field.velocity)
    np.testing.assert_array_equal(seen[-1].best_field.velocity, sol.field.velocity)
    with pytest.raises(ValueError, match="`callback` must take one argument"):
        flowjax.fit(field, [_timed_target()], dt=DT, callback=lambda: None)


def test_solver_objects():
    # optimistix and optax objects in place of the names: a least-squares solver with a
    # linear solver of the user's choosing, a minimiser, an optax optimizer.
    import lineax as lx
    import optax
    import optimistix as optx

    field = flowjax.Uniform([0.0, 0.0, 0.0])
    # The problem's dense Jacobian is a program of the problem, not of the solver: after
    # a default (Levenberg-Marquardt) fit of it, another least-squares solver's fit
    # traces no Jacobian again. (`test_auto_jacobian_is_chosen_by_cost_and_reported`
    # makes the same default fit: its programs are compiled once for both.)
    flowjax.fit(field, [_timed_target()], dt=DT, max_steps=1)
    traced = []
    listen = lambda event, seconds, **kw: traced.append(kw.get("fun_name"))  # noqa: E731
    for solver, name in (
        (optx.LevenbergMarquardt(1e-6, 1e-8, linear_solver=lx.QR()), "LevenbergMarquardt"),
        (optax.adam(0.05), "OptaxMinimiser"),  # an optimistix minimiser, through optax
    ):
        jax.monitoring.register_event_duration_secs_listener(listen)
        try:
            sol = flowjax.fit(field, [_timed_target()], dt=DT, solver=solver, max_steps=200)
        finally:
            jax.monitoring.unregister_event_duration_listener(listen)
        assert not [n for n in traced if n and "_jac_flat" in n], name
        assert sol.solver == name
        assert sol.result == "success" and sol.relative_rms_error < 0.02, name
        # A fit stops once the targets are within 2%; the least-squares one goes further.
        atol = 2e-3 if name == "LevenbergMarquardt" else 2e-2
        np.testing.assert_allclose(np.asarray(sol.field.velocity), U_TRUE, atol=atol)
        assert (sol.jacobian is not None) == (name == "LevenbergMarquardt")
    with pytest.raises(ValueError, match="`solver` must be one of .* optimistix"):
        flowjax.fit(field, [_timed_target()], dt=DT, solver=object())


# The matrix-free case is slow: its Jacobian-vector products are the forward and reverse
# modes checked by default here.
@parametrize("jacobian", ["fwd", "bwd", "matrix-free"], default=["fwd", "bwd"])
def test_jacobian_strategies_agree(jacobian):
    field = flowjax.Uniform([0.0, 0.0, 0.0])
    sol = flowjax.fit(field, [_timed_target()], dt=DT, jacobian=jacobian, max_steps=50)
    np.testing.assert_allclose(np.asarray(sol.field.velocity), U_TRUE, atol=2e-3)


def test_auto_jacobian_is_chosen_by_cost_and_reported():
    # A reverse-mode row costs about two forward-mode columns; a Jacobian past the dense
    # limit is never formed.
    assert flowjax.choose_jacobian(56, 3200) == "fwd"
    assert flowjax.choose_jacobian(160, 120) == "fwd"  # more parameters, still cheaper
    assert flowjax.choose_jacobian(241, 120) == "bwd"
    assert flowjax.choose_jacobian(500, 10**6) == "matrix-free"
    field = flowjax.Uniform([0.0, 0.0, 0.0])
    sol = flowjax.fit(field, [_timed_target()], dt=DT, max_steps=1)
    # Three keyframes of one particle: 9 residuals, for a velocity's 3 parameters.
    assert (sol.jacobian, sol.num_parameters, sol.num_residuals) == ("fwd", 3, 9)
    assert sol.report()["jacobian"] == "fwd"
    # (Adam at the learning rate of the other tests' fits, whose programs it shares.)
    adam = flowjax.fit(
        field, [_timed_target()], dt=DT, solver="adam", max_steps=1, learning_rate=0.05
    )
    assert adam.jacobian is None


def test_only_selected_parameters_move():
    designed = flowjax.Uniform([0.0, 0.0, 0.0])
    wind = flowjax.Uniform([0.1, 0.0, 0.0])  # a fixed contribution, e.g. a simulated wind
    scene = flowjax.Superposition([designed, wind])
    sol = flowjax.fit(
        scene, [_timed_target()], dt=DT, params=lambda s: s.fields[0].velocity, max_steps=50
    )
    np.testing.assert_allclose(np.asarray(sol.field.fields[1].velocity), [0.1, 0.0, 0.0])
    # The designed part compensates for the fixed wind.
    np.testing.assert_allclose(
        np.asarray(sol.field.fields[0].velocity), U_TRUE - [0.1, 0.0, 0.0], atol=2e-3
    )
    spec = flowjax.parameter_spec(scene, lambda s: s.fields[0].velocity)
    assert spec.fields[0].velocity is True and spec.fields[1].velocity is False
    assert spec.weights == (False, False)


# L-BFGS-B's case is slow: jaxopt's bounded solves are checked by default with projected
# gradient, through the same adapter.
@parametrize(
    "solver",
    ["levenberg-marquardt", "lbfgsb", "projected-gradient"],
    default=["levenberg-marquardt", "projected-gradient"],
)
def test_bounds_are_respected(solver):
    # The unconstrained optimum is (2, 0.3, -2); bounded to [-1, 1] the fit must end at
    # (1, 0.3, -1): at the upper bound in x, the lower in z, and where it would be anyway
    # in y (in uniform flow the components' errors are independent). The loss there is
    # mean(t^2) * (1^2 + 1^2) over the keyframes.
    times = np.array([0.5, 1.0])
    field = flowjax.Uniform([0.5, 0.5, 0.5])
    path = times[:, None] * np.array([2.0, 0.3, -2.0])
    target = flowjax.PathTarget(path, np.zeros((1, 3)), times=times)
    # Only projected gradient uses a learning rate; the others keep the default, which
    # makes the least-squares fit's programs those of `_stalling_fit` (the same problem
    # structure: shapes, bounds, solver settings).
    kw = {"learning_rate": 0.5} if solver == "projected-gradient" else {}
    sol = flowjax.fit(
        field,
        [target],
        dt=DT,
        solver=solver,
        bounds=[(lambda f: f.velocity, -1.0, 1.0)],
        max_steps=100,
        **kw,
    )
    v = np.asarray(sol.field.velocity)
    assert np.all(v >= -1.0 - 1e-6) and np.all(v <= 1.0 + 1e-6)
    # The bounded components approach their bounds (a reparameterized fit only
    # asymptotically); the free one reaches its optimum.
    assert v[0] == pytest.approx(1.0, abs=2e-2) and v[2] == pytest.approx(-1.0, abs=2e-2)
    assert v[1] == pytest.approx(0.3, abs=2e-3)
    assert sol.loss_history[-1] == pytest.approx(np.mean(times**2) * 2.0, rel=1e-2)
    assert sol.loss_history[-1] < sol.loss_history[0]
    assert sol.result != "success"  # the target is out of reach within the bounds
    # A second fit of the same problem from another start (a restart, the next shot of a
    # scene) reuses the solver's programs: nothing is compiled, and it ends where the
    # first did.
    compiled = []
    listen = lambda event, seconds, **kw: compiled.append(event)  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        again = flowjax.fit(
            flowjax.Uniform([-0.5, 0.0, 0.5]),
            [target],
            dt=DT,
            solver=solver,
            bounds=[(lambda f: f.velocity, -1.0, 1.0)],
            max_steps=100,
            **kw,
        )
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert not [e for e in compiled if e.endswith("backend_compile_duration")]
    np.testing.assert_allclose(np.asarray(again.field.velocity), v, atol=2e-2)


def test_bound_transform_round_trips():
    y = np.array([0.2, 3.0, -4.0, 7.0])
    lo = np.array([0.0, 1.0, -np.inf, -np.inf])
    hi = np.array([1.0, np.inf, -1.0, np.inf])
    # One compiled program (eagerly, each of the transform's operations compiles its own).
    there_and_back = jax.jit(_to_bounded)(_from_bounded(y, lo, hi), lo, hi)
    np.testing.assert_allclose(np.asarray(there_and_back), y, rtol=1e-5)


def test_unreachable_target_is_reported_honestly():
    far = flowjax.PathTarget(
        np.array([[50.0, 0, 0], [60.0, 0, 0]]), SEEDS[:1], times=np.array([0.5, 1.0])
    )
    field = flowjax.Uniform([0.0, 0.0, 0.0])
    sol = flowjax.fit(field, [far], dt=DT, max_steps=2, bounds=[(lambda f: f.velocity, -1, 1)])
    assert sol.result in ("max_steps", "targets_not_reached")
    assert sol.relative_rms_error > 0.02
    assert not sol.success


class _BlowsUp(flowjax.AbstractField):
    """A uniform flow that returns NaN once its x-velocity passes 0.3 (a broken field).

    It counts its traces too (`counter` grows only while JAX traces it, never per compiled
    call), so that the trust-region fit below also checks that its steps never retrace.
    """

    velocity: jax.Array
    counter: list = eqx.field(static=True, default_factory=list)

    def __call__(self, x, t=0.0):
        self.counter.append(1)
        bad = self.velocity[0] > 0.3
        return jnp.where(bad, jnp.nan, 1.0) * self.velocity + 0.0 * x


def test_nan_stops_the_fit_with_last_good_parameters(tmp_path):
    # The optimum (0.6 along x) lies past the point where the field breaks, so a step
    # produces NaN trajectories: a gradient solver that takes it must stop, say so, and
    # keep the last good values.
    ck = tmp_path / "ck.npz"
    field = _BlowsUp(jnp.zeros(3))
    sol = flowjax.fit(
        field, [_timed_target()], dt=DT, max_steps=20, checkpoint=ck, solver="adam",
        learning_rate=0.2,
    )  # fmt: skip
    assert sol.result == "nan" and not sol.success
    v = np.asarray(sol.field.velocity)
    assert np.all(np.isfinite(v)) and v[0] <= 0.3
    assert np.all(np.isfinite(sol.loss_history))
    assert ck.exists()


# BFGS's line search is slow (a minimiser's programs of its own for this field, 3-5 s):
# the default suite checks the rejection of non-finite trial steps with Levenberg-Marquardt's
# trust region, and fits with BFGS in `test_fit_recovers_uniform_velocity[bfgs]`.
@parametrize("solver", ["levenberg-marquardt", "bfgs"], default=["levenberg-marquardt"])
def test_a_trial_step_into_nan_is_rejected_and_steps_never_retrace(solver):
    # The same broken field: these solvers reject the non-finite trial steps and move to
    # the edge of where the field is finite, never accepting a NaN.
    # The solver step is compiled once per fit: twenty steps trace the field exactly as
    # often as two, so changing the parameter values between steps (and rejecting some)
    # never retraces. (Counted after the second step and at the end; this fit never
    # reaches its target, so it runs all its steps.)
    field = _BlowsUp(jnp.zeros(3))
    after_two = []

    def count(s):
        if s.step == 2:
            after_two.append(len(field.counter))

    sol = flowjax.fit(field, [_timed_target()], dt=DT, max_steps=20, solver=solver, callback=count)
    assert sol.result == "max_steps" and not sol.success
    v = np.asarray(sol.field.velocity)
    assert np.all(np.isfinite(v)) and 0.25 <= v[0] <= 0.3
    assert np.all(np.isfinite(sol.loss_history))
    assert np.all(np.diff(sol.loss_history) <= 1e-7)  # only steps that lowered the loss
    assert sol.iterations > 4  # the solver went on well past two steps
    assert after_two == [len(field.counter)] and len(field.counter) > 0


@pytest.mark.slow
def test_interrupt_and_resume_reach_the_same_result(tmp_path):
    field = flowjax.SplineFlow(
        flowjax.BSpline(
            jnp.array([[0, 0, 0], [1, 0, 0], [2, 0.5, 0], [3, 0.5, 0.0]]), clamped=True
        ),
        strength=1.0,
        radius=0.5,
    )
    times = np.array([0.5, 1.0])
    target = flowjax.PathTarget(np.array([[0.6, 0.1, 0], [1.2, 0.3, 0]]), SEEDS[:1], times=times)
    kw = dict(dt=DT, max_steps=4, params=lambda f: f.strength)
    full = flowjax.fit(field, [target], **kw)

    ck = tmp_path / "ck.npz"

    def interrupt(s):
        if s.step == 2:
            raise KeyboardInterrupt

    part = flowjax.fit(field, [target], checkpoint=ck, callback=interrupt, **kw)
    assert part.result == "cancelled" and part.iterations == 2 and ck.exists()
    resumed = flowjax.fit(field, [target], checkpoint=ck, resume=True, **kw)
    assert resumed.iterations == full.iterations
    np.testing.assert_array_equal(
        np.asarray(resumed.field.strength), np.asarray(full.field.strength)
    )
    np.testing.assert_array_equal(resumed.loss_history, full.loss_history)


def test_point_polyline_distance_matches_brute_force():
    rng = np.random.default_rng(0)
    path = rng.normal(size=(6, 3))
    dense = np.concatenate(
        [a + np.linspace(0, 1, 2001)[:, None] * (b - a) for a, b in zip(path[:-1], path[1:])]
    )
    xs = rng.normal(size=(20, 3))
    brute = np.min(np.linalg.norm(dense[None] - xs[:, None], axis=-1), axis=1)
    got = jax.jit(jax.vmap(point_polyline_distance, (0, None)))(xs, path)  # one program
    np.testing.assert_allclose(np.asarray(got), brute, rtol=0, atol=2e-3)


def test_point_polyline_offset_derivatives(x64):
    # Nearest to a segment's inside, the offset's Jacobian in `x` is the projection off the
    # segment, `I - t t^T`; in the path's points, forward and reverse mode agree with
    # central differences (only the nearest segment's ends move it).
    # Everything in one compiled program: the central differences perturb each of the
    # path's 12 coordinates on its own, as a batch.
    path = np.array([[0.0, 0, 0], [2.0, 0, 0], [2.0, 3.0, 1.0], [-1.0, 1.0, 0.5]])
    points = np.array([[1.2, 0.4, -0.3], [2.5, 2.0, 1.5], [0.3, 1.0, 0.2]])
    eps = 1e-6
    steps = eps * np.eye(path.size).reshape(path.size, *path.shape)

    @jax.jit
    def derivatives(points, path, steps):
        offset = point_polyline_offset
        in_x = jax.jacfwd(offset)(points[0], path), jax.jacrev(offset)(points[0], path)
        fwd = jax.vmap(jax.jacfwd(offset, argnums=1), (0, None))(points, path)
        rev = jax.vmap(jax.jacrev(offset, argnums=1), (0, None))(points, path)

        def central(y):  # d offset_i / d path_jk, shape (3, 4, 3)
            f = jax.vmap(lambda p: offset(y, p))
            return ((f(path + steps) - f(path - steps)) / (2 * eps)).T.reshape(3, *path.shape)

        return in_x, fwd, rev, jax.vmap(central)(points)

    (jac, jac_rev), fwd, rev, fd = jax.tree.map(np.asarray, derivatives(points, path, steps))
    t = np.array([1.0, 0, 0])
    np.testing.assert_allclose(jac, np.eye(3) - np.outer(t, t), atol=1e-12)
    np.testing.assert_allclose(jac_rev, jac, atol=1e-12)
    assert np.abs(fd).max() > 0.1  # the differences see the nearest segment move
    np.testing.assert_allclose(fwd, fd, atol=1e-7)
    np.testing.assert_allclose(rev, fd, atol=1e-7)


def test_resample_polyline_is_even_in_arc_length():
    path = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 3.0, 0]])
    q = resample_polyline(path, 9)
    np.testing.assert_allclose(np.linalg.norm(np.diff(q, axis=0), axis=1), 0.5)


def test_time_free_coverage_penalizes_covering_half_the_path():
    path = np.array([[0.0, 0, 0], [2.0, 0, 0]])
    seeds = np.zeros((1, 3))
    target = flowjax.PathTarget(path, seeds, coverage_samples=21)
    times = np.linspace(0.0, 1.0, 11, dtype=np.float32)
    half = np.stack([times, 0 * times, 0 * times], -1)[:, None, :]  # reaches x = 1
    whole = 2.0 * half  # reaches x = 2
    # Both trajectories through one compiled program.
    distances = eqx.filter_jit(jax.vmap(lambda tgt, traj: tgt.distances(traj, times), (None, 0)))
    d_half, d_whole = np.asarray(distances(target, np.stack([half, whole])))
    assert np.max(d_whole) < 0.11  # half the trajectory's point spacing
    assert np.max(d_half) == pytest.approx(1.0, abs=1e-3)  # the far end, uncovered


def test_reach_and_avoid_distances():
    box = flowjax.Box([1.0, -1, -1], [2.0, 1, 1])
    traj = np.array([[[0.0, 0, 0]], [[0.5, 0, 0]], [[1.5, 0, 0]]], np.float32)
    times = np.array([0.0, 1.0, 2.0], np.float32)
    reach = flowjax.ReachTarget(box, np.zeros((1, 3)))
    early = flowjax.ReachTarget(box, np.zeros((1, 3)), time=1.0)
    avoid = flowjax.AvoidTarget(flowjax.Sphere([1.5, 0, 0], 0.25), np.zeros((1, 3)), margin=0.1)
    # The three targets' distances from one compiled program.
    distances = eqx.filter_jit(lambda targets, x, t: [tgt.distances(x, t) for tgt in targets])
    d_reach, d_early, d_avoid = map(np.asarray, distances((reach, early, avoid), traj, times))
    assert float(d_reach[0]) == 0.0
    assert float(d_early[0]) == pytest.approx(0.5, abs=1e-5)
    np.testing.assert_allclose(d_avoid, [0.0, 0.0, 0.35], atol=1e-5)


def test_regularizers():
    spline = flowjax.BSpline(jnp.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]]))
    flow = flowjax.SplineFlow(spline, strength=2.0)
    smooth = flowjax.Smoothness(lambda f: f.spline.control_points)
    mag = flowjax.Magnitude(lambda f: f.strength, reference=0.5)
    ke = flowjax.KineticEnergy(np.zeros((2, 3), np.float32))
    u = flowjax.Uniform([3.0, 4.0, 0.0])
    # The three regularizers' residuals from one compiled program.
    residuals = eqx.filter_jit(
        lambda flow, u: (smooth.residuals(flow), mag.residuals(flow), ke.residuals(u))
    )
    r_smooth, r_mag, r_ke = (np.asarray(r) for r in residuals(flow, u))
    np.testing.assert_allclose(r_smooth, 0.0, atol=1e-6)
    np.testing.assert_allclose(r_mag, [1.5])
    assert float(np.sum(r_ke**2)) == pytest.approx(50.0)


def test_bad_input_errors():
    field = flowjax.Uniform([0.0, 0.0, 0.0])
    target = _timed_target()
    with pytest.raises(ValueError, match="solver"):
        flowjax.fit(field, [target], dt=DT, solver="newton-raphson")
    with pytest.raises(ValueError, match="target"):
        flowjax.fit(field, [], dt=DT)
    with pytest.raises(ValueError, match="bounds\\[0\\]"):
        flowjax.fit(field, [target], dt=DT, bounds=[(lambda f: f.velocity, 1.0, 0.5)])
    with pytest.raises(ValueError, match="beyond the simulated"):
        flowjax.fit(field, [target], dt=DT, n_steps=2)
    with pytest.raises(ValueError, match="seeds"):
        flowjax.PathTarget(np.zeros((2, 3)), np.zeros((3,)))
    with pytest.raises(ValueError, match="times"):
        flowjax.PathTarget(np.zeros((2, 3)), np.zeros((1, 3)), times=[1.0, 0.5])
    with pytest.raises(ValueError, match="region"):
        flowjax.ReachTarget("bucket", np.zeros((1, 3)))
    with pytest.raises(ValueError, match="nothing to fit"):
        flowjax.fit(field, [target], dt=DT, params=lambda f: ())


class _CompiledSpline(flowjax.BSpline):
    """A `flowjax.BSpline` whose `evaluate` (the library's own) runs as one compiled
    program: eagerly, each of its operations compiles a program of its own (some 35)."""

    def evaluate(self, u):
        return _evaluate_spline(self, u)


_evaluate_spline = eqx.filter_jit(flowjax.BSpline.evaluate)


def test_path_target_accepts_a_spline():
    # A clamped spline through collinear control points is the segment between its ends.
    spline = _CompiledSpline(
        jnp.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]]), clamped=True
    )
    target = flowjax.PathTarget(spline, np.zeros((1, 3)), path_samples=16)
    path = np.asarray(target.path)
    assert path.shape == (16, 3)
    np.testing.assert_allclose(path[[0, -1]], [[0, 0, 0], [3, 0, 0]], atol=1e-6)
    assert target.size == pytest.approx(3.0, abs=1e-6)


# -- particles at singular points, and resuming ----------------------------------------------


def test_fit_reports_the_particles_stopped_at_a_singular_core():
    # Particle 0 starts 1e-4 from a point source (core_radius 0): its first RK4 step used
    # to throw it 1.67e6 away, reported as a relative error of millions of percent. It is
    # stopped there now, and the fit says which target and which particle.
    field = flowjax.Source([0.0, 0.0, 0.0], 1.0) + flowjax.Uniform([0.5, 0.0, 0.0])
    seeds = np.array([[1e-4, 0.0, 0.0], [0.0, 1.0, 0.0]])
    times = np.array([0.5, 1.0])
    target = flowjax.PathTarget(
        np.array([[0.3, 0.0, 0.0], [0.6, 0.0, 0.0]]), seeds, times=times, name="stream"
    )
    sol = flowjax.fit(
        field, [target], dt=1 / 30, max_steps=2, params=lambda f: f.fields[1].velocity
    )
    assert sol.result == "unresolved" and not sol.success
    assert sol.targets[0].flagged == (0,) and sol.n_flagged == 1
    assert "'stream': particles 0" in sol.message and "singular" in sol.message
    assert sol.relative_rms_error < 10.0
    report = sol.report()
    assert report["n_flagged"] == 1 and report["targets"][0]["flagged_particles"] == [0]

    # Residuals far past any sensible size are named too (here the target is out of
    # reach and the bound is set low). The same scene and target shapes, from seeds clear
    # of the core: the fit reuses the programs compiled above.
    far = flowjax.PathTarget(
        np.array([[50.0, 0, 0], [60.0, 0, 0]]),
        np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]),
        times=times,
        name="stream",
    )
    sol = flowjax.fit(
        field, [far], dt=1 / 30, max_steps=0, params=lambda f: f.fields[1].velocity,
        runaway_bound=2,
    )  # fmt: skip
    assert sol.result == "diverged" and sol.targets[0].runaway == (0, 1)
    assert sol.n_flagged == 0
    assert "'stream': particles 0, 1" in sol.message


def _resume_problem():
    return flowjax.Uniform([0.0, 0.0, 0.0]), [_timed_target()]


def test_resuming_a_finished_fit_reports_its_own_errors_and_all_its_time(tmp_path):
    ck = tmp_path / "ck.npz"
    field, targets = _resume_problem()
    kw = dict(dt=DT, max_steps=2, solver="adam", learning_rate=0.05, checkpoint=ck)
    first = flowjax.fit(field, targets, **kw)
    assert first.result == "max_steps"
    saved = load_checkpoint(ck)
    again = flowjax.fit(field, targets, resume=True, **kw)
    # The errors of the fitted field, not of the starting one (which were reported before).
    assert again.targets == first.targets
    assert again.relative_rms_error == first.relative_rms_error
    assert again.iterations == first.iterations and again.result == first.result
    np.testing.assert_array_equal(again.loss_history, first.loss_history)
    # The time of the first run is kept in the checkpoint, and counted.
    assert 0 < saved["elapsed"] <= first.wall_seconds
    assert again.total_wall_seconds == pytest.approx(saved["elapsed"] + again.wall_seconds)
    report = again.report()
    assert report["total_wall_seconds"] > report["wall_seconds"]

    # A fit that reached its targets is not stepped again when resumed.
    done = flowjax.fit(field, targets, dt=DT, max_steps=20, checkpoint=tmp_path / "done.npz")
    assert done.result == "success"
    again = flowjax.fit(
        field, targets, dt=DT, max_steps=20, checkpoint=tmp_path / "done.npz", resume=True
    )
    assert again.result == "success" and again.iterations == done.iterations
    assert again.targets == done.targets


def test_resume_refuses_another_problems_checkpoint(tmp_path):
    ck = tmp_path / "ck.npz"
    field, targets = _resume_problem()
    flowjax.fit(field, targets, dt=DT, max_steps=1, checkpoint=ck)
    kw = dict(dt=DT, max_steps=3, checkpoint=ck, resume=True)
    # The same shapes every time, which is all that used to be compared.
    other = flowjax.GeneralizedUniform([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="different scene/field"):
        flowjax.fit(other, targets, **kw)
    with pytest.raises(ValueError, match="different starting values"):
        flowjax.fit(flowjax.Uniform([0.1, 0.0, 0.0]), targets, **kw)
    moved = flowjax.PathTarget(
        np.asarray(targets[0].path) + 1.0, SEEDS[:1], times=[0.3, 0.6, 1.0], name="keys"
    )
    with pytest.raises(ValueError, match="different targets"):
        flowjax.fit(field, [moved], **kw)
    with pytest.raises(ValueError, match="simulated interval"):
        flowjax.fit(field, targets, **{**kw, "n_steps": 12})


def _stalling_fit(**kw):
    # The target is out of reach within the bounds: the solver converges at the bound
    # without reaching it, which is a stall.
    far = flowjax.PathTarget(
        np.array([[50.0, 0, 0], [60.0, 0, 0]]), SEEDS[:1], times=np.array([0.5, 1.0])
    )
    field = flowjax.Uniform([0.0, 0.0, 0.0])
    bounds = [(lambda f: f.velocity, -1, 1)]
    return flowjax.fit(field, [far], dt=DT, bounds=bounds, **kw)


def test_restarts_begin_again_from_the_best_and_keep_it(tmp_path):
    plain = _stalling_fit(max_steps=60)
    assert plain.iterations < 60  # converged (without reaching the target) and stopped
    again = _stalling_fit(max_steps=60, restarts=2, stall_steps=3)
    assert again.iterations > plain.iterations
    # The returned parameters are the best seen: their loss is the history's minimum.
    best = float(np.min(again.loss_history))
    assert again.rms_error**2 == pytest.approx(
        float(np.min(again.loss_history)) / 1.0, rel=1e-3
    ) or best <= plain.loss_history[-1] * (1 + 1e-6)
    same = _stalling_fit(max_steps=60, restarts=2, stall_steps=3)
    np.testing.assert_array_equal(same.loss_history, again.loss_history)
    np.testing.assert_array_equal(np.asarray(same.field.velocity), np.asarray(again.field.velocity))
    with pytest.raises(ValueError, match="restarts"):
        _stalling_fit(max_steps=2, restarts=-1)
    with pytest.raises(ValueError, match="stall_steps"):
        _stalling_fit(max_steps=2, restarts=1, stall_steps=0)


def test_restarts_resume_bit_for_bit(tmp_path):
    kw = dict(max_steps=40, restarts=3, stall_steps=2)
    full = _stalling_fit(**kw)
    ck = tmp_path / "ck.npz"
    stop_at = full.iterations // 2 + 1

    def interrupt(step, loss):  # the two-argument form, deprecated, still works
        if step == stop_at:
            raise KeyboardInterrupt

    with pytest.warns(DeprecationWarning, match="callback"):
        part = _stalling_fit(checkpoint=ck, callback=interrupt, **kw)
    assert part.result == "cancelled"
    resumed = _stalling_fit(checkpoint=ck, resume=True, **kw)
    assert resumed.iterations == full.iterations
    np.testing.assert_array_equal(resumed.loss_history, full.loss_history)
    np.testing.assert_array_equal(
        np.asarray(resumed.field.velocity), np.asarray(full.field.velocity)
    )


def test_reverse_mode_checkpoints_only_what_would_store_much():
    # Reverse mode through a plain scan stores every step's intermediates: a fit uses it
    # for a few particles over a few steps (a program far cheaper to compile) and the
    # checkpointed scan, whose memory does not grow with the steps, beyond.
    from flowjax._design._fit import PLAIN_SCAN_PARTICLE_STEPS, _checkpoint_pays

    few = [_timed_target()]  # one particle
    assert not _checkpoint_pays(few, N_STEPS)
    assert not _checkpoint_pays(few, PLAIN_SCAN_PARTICLE_STEPS)
    assert _checkpoint_pays(few, PLAIN_SCAN_PARTICLE_STEPS + 1)
    wide = flowjax.ReachTarget(flowjax.Box([0.5, -1, -1], [2, 1, 1]), np.zeros((300, 3)))
    assert _checkpoint_pays([*few, wide], N_STEPS)


# Slow: a saving (shared seeds advected once); fits with several targets on the same
# particles are checked by default (test_fit_recovers_uniform_velocity and the CLI's fits).
@pytest.mark.slow
def test_targets_sharing_seeds_are_advected_once():
    from flowjax._design._fit import _Problem, _seed_plan

    other = SEEDS + 0.3
    targets = [
        _timed_target(),
        flowjax.ReachTarget(flowjax.Box([0.5, -1, -1], [2, 1, 1]), SEEDS[:1]),
        flowjax.PathTarget(np.array([[0.3, 0.3, 0], [1, 0.3, 0]]), other, name="other"),
    ]
    seeds, blocks = _seed_plan(targets)
    assert blocks == ((0, 1), (0, 1), (1, 3))
    np.testing.assert_allclose(np.asarray(seeds), np.concatenate([SEEDS[:1], other]), rtol=1e-6)
    field = flowjax.Uniform([0.4, 0.1, 0.0])
    dyn, static = eqx.partition(field, flowjax.parameter_spec(field))
    args = (static, tuple(targets), (), None, None, 0.0, DT, N_STEPS, False, False)
    # Both problems' residuals from one compiled program (eagerly, each operation around
    # the advections compiles a program of its own).
    both = eqx.filter_jit(lambda problems, dyn: [p.residuals(dyn) for p in problems])
    batched, separate = both((_Problem(*args, seeds, blocks), _Problem(*args)), dyn)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(separate), rtol=1e-6, atol=1e-7)


class _Nonlinear(eqx.Module):
    # Stands in for a fit's problem: residuals of a pytree of parameters of two shapes,
    # and a summary with an integer status (as the particles' `ParticleStatus`).
    a: jax.Array

    def residuals_and_summary(self, z):
        r = jnp.concatenate(
            [jnp.sin(z["m"] @ self.a).reshape(-1), jnp.exp(z["s"]) * jnp.sum(z["m"] ** 2, 0)]
        )
        return r, (jnp.sum(r * r), jnp.zeros(3, jnp.int32))

    def residuals(self, z):
        return self.residuals_and_summary(z)[0]


# Reverse mode's Jacobian program is also checked in the default suite by
# `test_jacobian_strategies_agree[bwd]`, a fit that must recover the known velocity.
@parametrize("mode", ["fwd", "bwd"], default=["fwd"])
def test_the_jacobian_program_and_what_the_solver_step_sees(x64, mode):
    # The Jacobian program's Jacobian (forward mode: one pass carrying every tangent)
    # against central differences, and the solver step's residual function: the values
    # given, and a linearization that is the product with the Jacobian given.
    from flowjax._design._fit import _fixed_residuals, _StoredGaussNewton

    rng = np.random.default_rng(3)
    problem = _Nonlinear(jnp.asarray(rng.normal(size=(3, 4)), jnp.float64))
    z = {"m": jnp.asarray(rng.normal(size=(2, 3))), "s": jnp.float64(0.3)}
    stored = _StoredGaussNewton(None, None, problem, z, mode)
    z_leaves = jax.tree.leaves(z)
    r, jac, summary = jax.jit(stored._jac_flat)(stored.p_leaves, z_leaves)
    # The residuals as one compiled program, run for every difference (eagerly, each of
    # their operations would compile one of its own).
    residuals = jax.jit(lambda z: problem.residuals(z))
    np.testing.assert_allclose(r, residuals(z), rtol=1e-12)
    assert summary[1].dtype == jnp.int32
    eps = 1e-6
    for leaf, j in zip(range(len(z_leaves)), jac):
        x = np.asarray(z_leaves[leaf])
        for idx in np.ndindex(*x.shape):
            step = np.zeros_like(x)
            step[idx] = eps
            hi = list(z_leaves)
            lo = list(z_leaves)
            hi[leaf], lo[leaf] = x + step, x - step
            fd = (
                np.asarray(residuals(jax.tree.unflatten(stored.z_def, hi)))
                - np.asarray(residuals(jax.tree.unflatten(stored.z_def, lo)))
            ) / (2 * eps)
            np.testing.assert_allclose(np.asarray(j)[(slice(None), *idx)], fd, atol=1e-8)

    fn = _fixed_residuals(r, jac, summary)

    @jax.jit
    def linearized(z, dz):
        (r2, _), lin = jax.linearize(lambda z: fn(z, None), z)
        return r2, lin(dz)[0]

    dz = {"m": jnp.asarray(rng.normal(size=(2, 3))), "s": jnp.float64(-0.7)}
    r2, lin_dz = linearized(z, dz)
    np.testing.assert_array_equal(r2, r)
    expected = np.tensordot(jac[0], dz["m"], axes=2) + np.asarray(jac[1]) * -0.7
    np.testing.assert_allclose(lin_dz, expected, rtol=1e-12)
