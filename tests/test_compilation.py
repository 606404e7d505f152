"""Compiled programs kept on disk (flowjax/_compilation.py) and the value checks as NaN
that let JAX keep them: what is loaded computes what was compiled, a program of another
structure is never taken for it, and a failed check still names itself."""

import gc
import json
import os
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental.compilation_cache import compilation_cache

import flowjax
import flowjax._compilation as C
import flowjax._design._fit as F
from flowjax._misc import checks_as_nan, error_if, filter_jit

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def cache(tmp_path):
    """The process's compilation cache in `tmp_path`, and off again afterwards."""
    before = jax.config.jax_compilation_cache_dir
    folder = C.enable_compilation_cache(tmp_path / "cache")
    assert folder == tmp_path / "cache"
    yield folder
    compilation_cache.reset_cache()
    jax.config.update("jax_compilation_cache_dir", before)
    C._FOLDER[0] = None


def _positive(x):
    return error_if(x, jnp.any(x <= 0), "test: `x` must be positive.")


def test_a_failed_check_raises_outside_and_is_nan_inside_checks_as_nan():
    x = jnp.array([1.0, -1.0])
    with pytest.raises(eqx.EquinoxRuntimeError, match="`x` must be positive"):
        eqx.filter_jit(_positive)(x)

    def poisoned(x):
        with checks_as_nan():
            return _positive(x)

    assert np.all(np.isnan(jax.jit(poisoned)(x)))
    assert np.array_equal(jax.jit(poisoned)(jnp.array([1.0, 2.0])), [1.0, 2.0])


def test_a_program_traced_raising_is_not_reused_with_checks_as_nan():
    # flowjax's own jitted functions are traced per mode: a trace cached while raising
    # must not put its host callback into a program traced with checks as NaN.
    checked = filter_jit(_positive)
    x = jnp.array([-1.0])
    with pytest.raises(eqx.EquinoxRuntimeError):
        checked(x)

    @jax.jit
    def outer(x):
        with checks_as_nan():
            return checked(x)

    assert np.isnan(outer(x)[0])
    with pytest.raises(eqx.EquinoxRuntimeError):
        checked(x)  # and the raising trace is still there


def test_checks_as_nan_in_one_thread_leaves_another_raising():
    # The editor traces a fit in a background thread while its page is drawn.
    inside, release = threading.Event(), threading.Event()

    def hold():
        with checks_as_nan():
            inside.set()
            release.wait(30)

    worker = threading.Thread(target=hold)
    worker.start()
    try:
        assert inside.wait(30)
        with pytest.raises(eqx.EquinoxRuntimeError, match="`x` must be positive"):
            eqx.filter_jit(lambda x: _positive(x) + 0.0)(jnp.array([-2.0]))
    finally:
        release.set()
        worker.join()


def test_structure_keys_follow_structure_not_values():
    a = flowjax.Source(position=jnp.zeros(3), strength=1.0)
    b = flowjax.Source(position=jnp.ones(3), strength=2.0)
    assert C.structure_key("p", a) == C.structure_key("p", b)
    assert C.structure_key("p", a) != C.structure_key("q", a)
    sink = flowjax.Sink(position=jnp.zeros(3), strength=1.0)
    assert C.structure_key("p", a) != C.structure_key("p", sink)
    assert C.structure_key("p", jnp.zeros(3)) != C.structure_key("p", jnp.zeros(4))
    assert C.structure_key("p", jnp.zeros(3)) != C.structure_key("p", jnp.zeros(3, jnp.int32))
    assert C.structure_key("p", (1, 2)) != C.structure_key("p", (1, 3))
    # What cannot be recognised in another process gets no key, so no stored program.
    assert C.structure_key("p", lambda t: t) is None
    assert C.structure_key("p", object()) is None


def test_the_default_folder_and_its_environment_variable(monkeypatch, tmp_path):
    monkeypatch.setenv("FLOWJAX_CACHE_DIR", str(tmp_path / "here"))
    assert C.default_cache_dir() == tmp_path / "here"
    for off in ("off", "0", "", "none"):
        monkeypatch.setenv("FLOWJAX_CACHE_DIR", off)
        assert C.default_cache_dir() is None
        assert C.enable_compilation_cache() is None
    monkeypatch.delenv("FLOWJAX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert C.default_cache_dir() == tmp_path / "xdg" / "flowjax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert C.default_cache_dir() == Path.home() / ".cache" / "flowjax"


def test_no_program_is_stored_in_or_loaded_from_a_folder_others_can_write(cache):
    stored = C.StoredJit(lambda x: x + 1.0, "test-shared-folder")
    stored(jnp.zeros(2))
    assert len(list((cache / "programs").glob("*.program"))) == 1
    key = C.structure_key("test-shared-folder", (jnp.zeros(2),))
    assert C.load_program(key) is not None
    cache.chmod(0o777)
    try:
        assert C._programs() is None
        assert C.load_program(key) is None
    finally:
        cache.chmod(0o700)
    assert C.load_program(key) is not None


def test_an_unwritable_folder_turns_the_cache_off(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert C.enable_compilation_cache(blocker / "cache") is None


U_TRUE = np.array([0.6, -0.2, 0.3])
SEEDS = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, -0.1]])


def _fit(max_steps=30):
    # A uniform velocity recovered from where particle 0 is at three times.
    times = np.array([0.3, 0.6, 1.0])
    target = flowjax.PathTarget(SEEDS[0] + times[:, None] * U_TRUE, SEEDS[:1], times=times)
    field = flowjax.Uniform([0.0, 0.0, 0.0])
    return flowjax.fit(field, [target], dt=0.1, n_steps=10, max_steps=max_steps)


def test_a_stored_fit_program_is_loaded_without_tracing_and_computes_the_same(cache, monkeypatch):
    first = _fit()
    programs = sorted((cache / "programs").glob("*.program"))
    assert len(programs) == 3  # the Jacobian, the solver's init and its step

    def no_tracing(*args, **kwargs):
        raise AssertionError("traced although a stored program was there")

    for name in ("_jac_flat", "_init_flat", "_step_flat"):
        monkeypatch.setattr(F._StoredGaussNewton, name, no_tracing)
    again = _fit()
    assert np.array_equal(again.loss_history, first.loss_history)
    assert np.array_equal(np.asarray(again.field.velocity), np.asarray(first.field.velocity))
    np.testing.assert_allclose(np.asarray(first.field.velocity), U_TRUE, atol=2e-3)


def test_a_damaged_stored_program_is_compiled_again(cache):
    first = _fit(max_steps=1)
    for path in (cache / "programs").glob("*.program"):
        path.write_bytes(b"cut short")
    again = _fit(max_steps=1)
    assert np.array_equal(again.loss_history, first.loss_history)
    assert all(p.stat().st_size > 1000 for p in (cache / "programs").glob("*.program"))


def test_stored_jit_keeps_results_and_poisons_a_failed_check(cache):
    stored = C.StoredJit(lambda x, n: (_positive(x) * n, jnp.sum(x)), "test-stored")
    out = stored(jnp.array([1.0, 2.0]), 3)
    assert np.array_equal(out[0], [3.0, 6.0]) and float(out[1]) == 3.0
    assert stored.cache_size() == 1
    assert len(list((cache / "programs").glob("*.program"))) == 1
    fresh = C.StoredJit(stored.fn, "test-stored")  # another process, in effect
    again = fresh(jnp.array([4.0, 5.0]), 3)
    assert np.array_equal(again[0], [12.0, 15.0])
    assert np.all(np.isnan(fresh(jnp.array([-1.0, 5.0]), 3)[0]))
    fresh(jnp.array([1.0, 2.0]), 4)  # another static value: another program
    assert fresh.cache_size() == 2


# A small scene with a target (whose seeds the preview advects): the preview's programs
# for it compile in a fraction of the time the built-in example's spline flow takes.
PREVIEW_SCENE = """\
schema_version = 1
[time]
dt = 0.1
n_steps = 4
[[primitives]]
name = "wind"
kind = "uniform"
velocity = [0.5, 0.0, 0.2]
[[targets]]
kind = "path"
name = "line"
path = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.2]]
times = [0.0, 0.4]
seeds = [[0.0, 0.0, 0.0], [0.0, 0.4, 0.0]]
"""


# Slow: the preview's stored program; checks named under jit are checked by
# default in tests/test_checks_under_jit.py.
@pytest.mark.slow
def test_a_preview_whose_flow_goes_non_finite_still_names_the_check(tmp_path):
    from flowjax._app._edit import _preview

    (tmp_path / "wind.toml").write_text(PREVIEW_SCENE)
    scene = flowjax.load_scene(tmp_path / "wind.toml")
    preview = _preview.Preview(scene, capacity=16, n_traces=2, trace_steps=4)
    traces, arrows, paths = preview.inspect()
    assert np.all(np.isfinite(paths))
    # A velocity of inf everywhere: every trajectory leaves the finite numbers. Only the
    # value changes (as the editor's sliders change it), so the program that computed the
    # finite preview, with its checks as NaN, runs again and gives NaN: the preview must
    # then find the check that failed.
    preview.field = eqx.tree_at(
        lambda f: f.fields[0].velocity, scene.field, jnp.array([jnp.inf, 0.0, 0.0])
    )
    with pytest.raises(eqx.EquinoxRuntimeError, match="NaN or inf"):
        preview.inspect()


@pytest.mark.slow
def test_a_second_fit_process_loads_the_first_ones_programs(tmp_path):
    env = dict(os.environ, FLOWJAX_CACHE_DIR=str(tmp_path / "cache"))
    reports = []
    for run in ("cold", "warm"):
        out = tmp_path / run
        done = subprocess.run(
            [sys.executable, "-m", "flowjax", "fit", flowjax.example_scene("hose"), "--out",
             str(out), "--no-plots", "--max-steps", "2"],
            env=env, cwd=REPO, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert done.returncode == 3, done.stderr  # 2 steps do not reach the tolerance
        reports.append(json.loads((out / "report.json").read_text()))
        if run == "cold":
            stored = sorted((tmp_path / "cache" / "programs").glob("*.program"))
            mtimes = [p.stat().st_mtime_ns for p in stored]
    assert len(stored) == 3  # the Jacobian, the solver's init and its step
    # The warm run used them as they were (not compiled and written again).
    assert [p.stat().st_mtime_ns >= m for p, m in zip(stored, mtimes)] == [True] * 3
    assert sorted((tmp_path / "cache" / "programs").glob("*.program")) == stored
    assert reports[0]["loss_history"] == reports[1]["loss_history"]


@pytest.mark.slow
def test_the_startup_benchmark_measures_every_command_cold_and_warm():
    from flowjax._app._bench import _startup

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        rows = _startup.run()
        gc.collect()
    # The editor's output pipe is closed (a leaked one surfaced in a later test).
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)]
    assert [r["name"].split(",")[0] for r in rows] == [
        "flowjax check",
        "first fit step",
        "first fit step",
        "flowjax edit ready",
        "flowjax edit ready",
    ]
    for r in rows:
        assert r["unit"] == "s" and 0 < r["value"] < 600 and r["baseline_value"] > 0
        assert r["ratio"] == pytest.approx(r["baseline_value"] / r["value"])
