"""The editor without a browser: its model (edits, undo and redo, add and delete, save),
its preview (against the library's own particle animation and analytic flows), the
fit worker (cancel keeps the best so far), and the viser server it runs (which serves
its own page only, and takes only values of the right kind from it)."""

import base64
import contextlib
import http.client
import math
import os
import re
import textwrap
import threading
import time
import urllib.parse
import urllib.request

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax
import flowjax._app._cli as cli
from flowjax._app._edit import (
    EditError,
    FitWorker,
    Preview,
    SceneModel,
    _preview,
    new_emitter,
    new_primitive,
)

BREEZE = """\
schema_version = 1
name = "breeze"
[time]
dt = 0.05
n_steps = 20
[[primitives]]
name = "wind"
kind = "uniform"
velocity = [1.0, 0.0, 0.0]
fit = ["velocity"]
[[primitives]]
name = "spring"
kind = "source"
position = [1.0, 0.0, 0.0]
strength = 0.5
core_radius = 0.1
[[targets]]
kind = "reach"
name = "goal"
region = { kind = "sphere", center = [1.0, 0.5, 0.0], radius = 0.05 }
seeds = [[0.0, 0.0, 0.0]]
[[emitters]]
kind = "disc"
center = [0.0, 0.0, 0.0]
normal = [1.0, 0.0, 0.0]
radius = 0.1
rate = 200.0
lifetime = 1.0
"""

# A wind fitted by Adam with a large step, so the loss overshoots and rises again after a
# few steps: the last parameters are then not the best ones.
DRIFT = """\
schema_version = 1
name = "drift"
[time]
dt = 0.1
n_steps = 10
[solver]
name = "adam"
max_steps = 40
learning_rate = 0.3
tolerance = 0.0001
[[primitives]]
name = "wind"
kind = "uniform"
velocity = [0.2, 0.0, 0.0]
fit = ["velocity"]
[[targets]]
kind = "reach"
name = "goal"
region = { kind = "sphere", center = [1.0, 0.5, 0.0], radius = 0.01 }
seeds = [[0.0, 0.0, 0.0]]
"""


@pytest.fixture
def breeze(tmp_path):
    path = tmp_path / "breeze.toml"
    path.write_text(BREEZE)
    return path


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


def _same(a, b):
    la, lb = _leaves(a), _leaves(b)
    return len(la) == len(lb) and all(
        x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(la, lb)
    )


# The fields' values at a point, from one compiled program per list of fields (eagerly,
# every operation of every primitive compiles a program of its own).
_values_at = eqx.filter_jit(lambda fields, x: [f(x, 0.0) for f in fields])


def _values(fields, x):
    return [np.asarray(v) for v in _values_at(list(fields), np.asarray(x, np.float32))]


# -- the model ---------------------------------------------------------------------------------


def test_open_reports_the_files_problems(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(BREEZE.replace("strength = 0.5", 'strength = "strong"'))
    with pytest.raises(flowjax.SceneError, match=r"bad\.toml:primitives\[1\]\.strength"):
        SceneModel.from_file(bad)


def test_edits_become_the_scenes_values(breeze):
    m = SceneModel.from_file(breeze)
    m.set(("primitives", 1, "strength"), 2.25)
    m.set(("primitives", 1, "position"), [0.5, 0.25, -0.125])
    m.set(("primitives", 0, "weight"), 0.75)
    spring = m.scene.field.fields[1]
    assert isinstance(spring, flowjax.Source)
    assert float(spring.strength) == 2.25
    np.testing.assert_array_equal(np.asarray(spring.position), [0.5, 0.25, -0.125])
    assert float(m.scene.field.weights[0]) == 0.75
    # The field is the weighted sum of independently built primitives.
    wind = flowjax.Uniform(jnp.array([1.0, 0.0, 0.0]))
    source = flowjax.Source(jnp.array([0.5, 0.25, -0.125]), jnp.asarray(2.25), jnp.asarray(0.1))
    v, v_wind, v_source = _values([m.scene.field, wind, source], [0.3, -0.2, 0.4])
    np.testing.assert_allclose(v, 0.75 * v_wind + v_source, rtol=1e-6)


def test_a_bad_edit_is_refused_and_changes_nothing(breeze):
    m = SceneModel.from_file(breeze)
    before, version = m.doc, m.version
    with pytest.raises(EditError, match=r"primitives\[1\]\.core_radius"):
        m.set(("primitives", 1, "core_radius"), -1.0)
    with pytest.raises(EditError, match="no such entry"):
        m.set(("primitives", 7, "strength"), 1.0)
    assert m.doc == before and m.version == version and not m.can_undo


def test_undo_redo_and_one_drag_is_one_step(breeze):
    m = SceneModel.from_file(breeze)
    p0 = m.get(("primitives", 1, "position"))
    for z in (0.1, 0.2, 0.3):
        m.set(("primitives", 1, "position"), [1.0, 0.0, z], merge="drag")
    m.end_merge()
    m.set(("primitives", 1, "strength"), 1.5)
    assert m.get(("primitives", 1, "position")) == [1.0, 0.0, 0.3]
    m.undo()
    assert m.get(("primitives", 1, "strength")) == 0.5
    assert m.get(("primitives", 1, "position")) == [1.0, 0.0, 0.3]
    m.undo()  # the whole drag at once
    assert m.get(("primitives", 1, "position")) == p0
    assert not m.can_undo
    with pytest.raises(EditError, match="nothing to undo"):
        m.undo()
    m.redo()
    assert m.get(("primitives", 1, "position")) == [1.0, 0.0, 0.3]
    m.set(("primitives", 1, "strength"), 0.25)  # a new edit forgets what was undone
    assert not m.can_redo


def test_add_and_delete_primitives_and_emitters(breeze):
    m = SceneModel.from_file(breeze)
    before = m.scene.field
    name = m.unique_name("vortex")
    i = m.add_primitive(new_primitive("line_vortex", name, at=(0.5, 0.5, 0.0)))
    assert m.scene.primitives[i] == name and m.scene.kinds[i] == "line_vortex"
    added = m.scene.field
    vortex = flowjax.LineVortex(
        jnp.array([0.5, 0.5, 0.0]), jnp.array([0.0, 0.0, 1.0]), jnp.asarray(1.0), jnp.asarray(0.1)
    )
    m.delete_primitive(i)
    deleted = m.scene.field
    for kind in ("spline_flow", "source", "dipole", "directed_flow", "vortex_blob", "uniform"):
        j = m.add_primitive(new_primitive(kind, m.unique_name(kind)))
        assert m.scene.kinds[j] == kind
    # Every field the edits made, evaluated at the end (fields are values: an edit builds
    # a new one), through one program.
    fields = [before, added, vortex, deleted, m.scene.field]
    v0, v_added, v_vortex, v_deleted, v_all = _values(fields, [0.4, 0.3, -0.2])
    np.testing.assert_allclose(v_added, v0 + v_vortex, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(v_deleted, v0)
    assert np.all(np.isfinite(v_all))
    n = len(m.scene.emitters)
    m.add_emitter(new_emitter("sphere", at=(0.0, 1.0, 0.0)))
    assert len(m.scene.emitters) == n + 1
    assert isinstance(m.scene.emitters[-1], flowjax.SphereEmitter)
    m.delete_emitter(n)
    assert len(m.scene.emitters) == n


@pytest.mark.slow
def test_add_turbulence(breeze):
    # Turbulence is carried by the mean flow: adding it simulates its blobs.
    m = SceneModel.from_file(breeze)
    j = m.add_primitive(new_primitive("turbulence", "gusts", at=(0.5, 0.0, 0.0)))
    assert m.scene.kinds[j] == "turbulence"
    x = jnp.array([0.5, 0.1, 0.0])
    assert np.all(np.isfinite(np.asarray(eqx.filter_jit(m.scene.field)(x, 0.5))))
    m.undo()
    assert "gusts" not in m.scene.primitives


def test_numbers_must_be_numbers_the_scene_holds(breeze):
    from flowjax._app._edit._model import check_number

    m = SceneModel.from_file(breeze)
    before, version = m.doc, m.version
    # 1e308 is finite, but it is inf in float32: refused, naming the parameter.
    with pytest.raises(EditError, match=r"emitters\[0\]\.radius: .*float32.*1e\+308"):
        m.set(("emitters", 0, "radius"), 1e308)
    with pytest.raises(EditError, match=r"primitives\[1\]\.position\[2\]: .*float32"):
        m.set(("primitives", 1, "position"), [1.0, 0.0, -1e300])
    for bad in (True, "abc", None, [1.0]):  # booleans are not numbers
        with pytest.raises(EditError, match=r"emitters\[0\]\.radius"):
            m.set(("emitters", 0, "radius"), bad)
    assert m.doc == before and m.version == version and not m.can_undo
    assert check_number(3, "x") == 3.0 and check_number(-3.4e38, "x") == -3.4e38
    for bad, why in (
        (True, "got true"),
        ("1", 'got "1"'),
        (None, "got null"),
        (1e39, "float32"),
        (10**400, "finite"),
        (math.nan, "finite"),
        (math.inf, "finite"),
    ):
        with pytest.raises(EditError, match=f"^radius: expected a .*{why}"):
            check_number(bad, "radius")


def test_edits_address_primitives_and_emitters_by_name(breeze):
    m = SceneModel.from_file(breeze)
    # The file names no emitter: the model names it, so that edits can address it.
    assert m.primitive_names() == ["wind", "spring"] and m.emitter_names() == ["emitter0"]
    m.add_primitive(new_primitive("source", "well", at=(0.0, 1.0, 0.0)))
    m.add_emitter(new_emitter("point", at=(0.0, 1.0, 0.0)))
    assert m.emitter_names() == ["emitter0", "emitter1"]
    assert {c.path[:2] for c in m.controls(1)} == {("primitives", "spring")}
    assert m.controls("spring") == m.controls(1)
    m.set(("primitives", "spring", "strength"), 2.0)
    m.delete_primitive("wind")  # spring is now primitive 0, and still "spring"
    m.set(("primitives", "spring", "strength"), 3.0)
    m.set(("emitters", "emitter1", "rate"), 50.0)
    assert m.get(("primitives", 0, "strength")) == 3.0 and m.where(("primitives", "well")) == (
        "primitives[1]"
    )
    with pytest.raises(EditError, match="no primitive named 'wind'"):
        m.delete_primitive("wind")  # a second click on its Delete button
    with pytest.raises(EditError, match="nothing named 'wind'"):
        m.set(("primitives", "wind", "weight"), 0.5)
    m.delete_emitter("emitter0")
    with pytest.raises(EditError, match="no emitter named 'emitter0'"):
        m.delete_emitter("emitter0")
    assert m.primitive_names() == ["spring", "well"] and m.emitter_names() == ["emitter1"]
    assert float(m.scene.emitters[0].rate) == 50.0


def test_a_scene_keeps_one_primitive(tmp_path):
    path = tmp_path / "one.toml"
    path.write_text(DRIFT)
    m = SceneModel.from_file(path)
    with pytest.raises(EditError, match="at least one primitive"):
        m.delete_primitive(0)


def test_controls_cover_the_kinds_values(breeze):
    from flowjax._app._edit._model import NEW_KINDS
    from flowjax._app._scene._kinds import KINDS

    # Every kind's controls are its schema's: one per key a new primitive gives or the
    # format fills in, in the order of the scene format's keys.
    m = SceneModel.from_file(breeze)
    for kind in set(NEW_KINDS) - {"turbulence"}:  # (simulated when added: slow)
        name = m.unique_name(kind)
        m.add_primitive(new_primitive(kind, name))
        labels = [c.label for c in m.controls(name)]
        keys = [k for k in KINDS[kind].keys if k in labels]
        assert labels == ["weight", *keys], kind
        assert {d.name for d in KINDS[kind].schema if getattr(d, "required", False)} <= set(labels)
    m = SceneModel.from_file(flowjax.example_scene("hose"))
    labels = {c.label: c for c in m.controls(0)}
    assert {"weight", "strength", "radius", "order", "profile"} <= set(labels)
    assert labels["order"].kind == "integer" and labels["order"].value == 4
    assert labels["strength"].kind == "list" and len(labels["strength"].value) == 14
    m.set(labels["order"].path, 6)
    assert m.scene.field.fields[0].order == 6


def test_save_is_atomic_and_loads_back_identically(breeze, tmp_path, capsys):
    m = SceneModel.from_file(breeze)
    m.set(("primitives", 1, "strength"), 0.1 + 0.2)  # not exact in float32
    m.set(("emitters", 0, "center"), [0.0, 0.1, 0.0])
    m.add_primitive(new_primitive("spline_flow", "curl", at=(0.0, -0.5, 0.0)))
    out = tmp_path / "edited" / "scene.toml"
    assert m.save(out) == out and not m.dirty
    assert sorted(os.listdir(out.parent)) == ["scene.toml"]  # no temporary file left
    back = flowjax.load_scene(out)
    assert _same(back.field, m.scene.field)
    assert back.primitives == m.scene.primitives and back.kinds == m.scene.kinds
    assert _same(back.emitters, m.scene.emitters) and _same(back.targets, m.scene.targets)
    assert float(back.field.fields[1].strength) == float(np.float32(0.1 + 0.2))
    # Saving what was loaded writes the same text: nothing drifts.
    again = tmp_path / "again.toml"
    flowjax.save_scene(back, again)
    assert again.read_text() == out.read_text()
    assert cli.main(["check", str(out)]) == 0
    assert "OK" in capsys.readouterr().out


def test_a_failed_save_leaves_the_old_file(breeze, monkeypatch):
    m = SceneModel.from_file(breeze)
    original = breeze.read_bytes()
    m.set(("primitives", 1, "strength"), 3.0)

    def broken(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("flowjax._files._atomic.os.replace", broken)
    with pytest.raises(ValueError, match="No space left"):
        m.save()
    assert breeze.read_bytes() == original
    assert sorted(os.listdir(breeze.parent)) == ["breeze.toml"]
    assert m.dirty


def test_apply_field_is_one_undoable_edit(breeze):
    m = SceneModel.from_file(breeze)
    field = eqx.tree_at(lambda f: f.fields[0].velocity, m.scene.field, jnp.array([0.5, 0.5, 0.0]))
    m.apply_field(field)
    assert m.get(("primitives", 0, "velocity")) == [0.5, 0.5, 0.0]
    assert m.get(("primitives", 1, "strength")) == 0.5
    m.undo()
    assert m.get(("primitives", 0, "velocity")) == [1.0, 0.0, 0.0]


# -- the preview -------------------------------------------------------------------------------


def test_seek_is_the_librarys_particle_animation(breeze):
    scene = flowjax.load_scene(breeze)
    # The editor's capacity for the breeze (and the preview's default traces and arrows):
    # this file's breeze previews share their compiled programs with its editors'.
    p = Preview(scene, capacity=128)
    p.seek(7)
    ref = flowjax.simulate_particles(
        scene.field, list(scene.emitters), p.key, scene.t0, scene.output.dt, 7, 128
    )
    alive, positions = np.asarray(ref.alive)[-1], np.asarray(ref.positions)[-1]
    np.testing.assert_array_equal(np.asarray(p.buffer.alive), alive)
    np.testing.assert_allclose(np.asarray(p.buffer.positions), positions, rtol=1e-6, atol=1e-6)
    assert p.particles().shape[0] == int(np.sum(alive)) > 0
    p.step()  # playing one more frame is seeking to it
    q = Preview(scene, capacity=128)
    q.seek(8)
    np.testing.assert_allclose(p.particles(), q.particles(), rtol=1e-6, atol=1e-6)


def test_traces_and_arrows_in_a_uniform_flow(tmp_path):
    path = tmp_path / "u.toml"
    path.write_text(DRIFT.replace("[0.2, 0.0, 0.0]", "[0.6, 0.8, 0.0]"))
    scene = flowjax.load_scene(path)
    p = Preview(scene, capacity=16, n_traces=5, trace_steps=10, arrow_resolution=4)
    traces, arrows, paths = p.inspect()
    direction = np.array([0.6, 0.8, 0.0])
    # Straight streamlines along the wind, each of the trace length (section 5.1.2).
    chords = traces[:, -1] - traces[:, 0]
    np.testing.assert_allclose(
        chords, np.broadcast_to(float(p.trace_length) * direction, chords.shape), atol=1e-4
    )
    # The seeds lie on a disc normal to the flow, of the disc's radius.
    offsets = traces[:, 0] - np.asarray(p.disc_center)
    np.testing.assert_allclose(offsets @ direction, 0.0, atol=1e-6)
    assert np.max(np.linalg.norm(offsets, axis=1)) == pytest.approx(float(p.disc_radius), 1e-5)
    # Arrows along the wind, as long as a grid cell.
    vec = arrows[:, 1] - arrows[:, 0]
    cell = float(p.plane_size) / 3
    np.testing.assert_allclose(
        vec, np.broadcast_to(cell * direction, vec.shape), rtol=1e-5, atol=1e-6
    )
    # The targets' seed moves with the wind: x(t) = x0 + v t.
    t = scene.t0 + scene.dt * np.arange(scene.n_steps + 1)
    np.testing.assert_allclose(paths[:, 0], t[:, None] * direction[None], atol=1e-5)


def test_value_edits_reuse_the_compiled_preview(breeze):
    m = SceneModel.from_file(breeze)
    p = Preview(m.scene, capacity=128)  # as the editor's (see test_seek_...)
    p.snapshot()
    p.step()
    sizes = (_preview._inspect.cache_size(), _preview._advance.cache_size())
    before = p.inspect()[0]
    for k, s in enumerate((0.25, 1.0, 2.0)):
        m.set(("primitives", 1, "strength"), s)
        m.set(("primitives", 1, "position"), [1.0, 0.1 * k, 0.0], merge="drag")
        m.set(("emitters", 0, "center"), [0.0, 0.0, 0.05 * k])
        p.set_scene(m.scene)
        p.step()
        after = p.snapshot().traces
    assert not np.allclose(before, after)
    assert (
        _preview._inspect.cache_size(),
        _preview._advance.cache_size(),
    ) == sizes


# -- fitting -----------------------------------------------------------------------------------


def _loss(field, scene):
    # The loss of `field`, as `flowjax.fit` computes it, from a fit of no steps.
    return float(
        flowjax.fit(field, scene.targets, **scene.fit_arguments(max_steps=0)).loss_history[0]
    )


# Slow: cancelling; the editor's fit worker is checked by default
# (test_a_fit_runs_to_the_end), and a fit's callback in test_design.py.
@pytest.mark.slow
def test_cancel_keeps_the_best_so_far(tmp_path):
    path = tmp_path / "drift.toml"
    path.write_text(DRIFT)
    scene = flowjax.load_scene(path)
    seen = []

    def progress(p):
        seen.append(p)
        if p.step == 6:
            worker.cancel()

    worker = FitWorker(scene, on_progress=progress)
    out = worker.start().join(timeout=120)
    assert out is not None and out.result == "cancelled" and out.steps == 6
    assert [p.step for p in seen] == list(range(1, 7))
    # The loss went down and then up again, so the last step is not the best one...
    assert out.history[-1] > min(out.history)
    # ...and the kept field is the best: its own loss, computed afresh, is the lowest seen.
    assert out.loss == pytest.approx(min(out.history), rel=1e-6)
    assert _loss(out.field, scene) == pytest.approx(out.loss, rel=1e-5)
    # The progress reports carried the best field so far for the preview.
    assert seen[-1].field is not None and seen[-1].best_loss >= out.loss


def test_a_fit_runs_to_the_end(tmp_path):
    # The drift's own Adam, uncancelled: it overshoots, comes back and reaches the target
    # (in 30 of its 40 steps), with the programs `test_cancel_keeps_the_best_so_far`
    # compiled.
    path = tmp_path / "drift.toml"
    path.write_text(DRIFT)
    m = SceneModel.from_file(path)
    out = FitWorker(m.scene).run()
    assert out.result == "success"
    # Reaching the sphere around (1, 0.5, 0) in 1 s: the wind must be about (1, 0.5, 0).
    np.testing.assert_allclose(np.asarray(out.field.fields[0].velocity), [1.0, 0.5, 0.0], atol=0.02)
    m.apply_field(out.field)
    back = m.get(("primitives", 0, "velocity"))
    np.testing.assert_array_equal(np.float32(back), np.asarray(out.field.fields[0].velocity))


def test_fit_worker_says_when_there_is_nothing_to_fit(breeze):
    scene = flowjax.load_scene(breeze)
    m = SceneModel(SceneModel.from_file(breeze).doc, breeze)
    m.set(("primitives", 0), {"name": "wind", "kind": "uniform", "velocity": [1.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match="nothing to fit"):
        FitWorker(m.scene)
    assert scene.fit.parameters  # the file itself fits the wind


# -- the server --------------------------------------------------------------------------------


def test_editor_serves_edits_and_saves(breeze, tmp_path):
    pytest.importorskip("viser")
    from flowjax._app._edit import Editor

    out = tmp_path / "saved.toml"
    with Editor(breeze, save_to=out, capacity=128) as editor:
        assert editor.url.startswith("http://127.0.0.1:") and editor.port > 0
        assert editor.url == f"http://127.0.0.1:{editor.port}/?token={editor.token}"
        assert editor.url in editor._repr_html_()  # what a notebook cell shows
        try:
            import IPython  # noqa: F401
        except ImportError:
            pass
        else:
            frame = editor.show(height=500)  # the notebook embedding: the live page
            assert frame.src.startswith(editor.url) and frame.height == 500
            # ... whose websocket carries the token too (a frame may get no cookie).
            assert f"websocket=ws%3A%2F%2F127.0.0.1%3A{editor.port}%2F%3Ftoken%3D" in frame.src
        with urllib.request.urlopen(editor.url, timeout=30) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        before = editor.preview.snapshot().traces
        path = ("primitives", 1, "position")
        for phase, z in (("start", 0.0), ("update", 0.2), ("update", 0.4), ("end", 0.5)):
            editor.drag(path, [1.0, 0.0, z], phase)
        assert editor.model.get(path) == [1.0, 0.0, 0.5]
        assert not np.allclose(before, editor.preview.snapshot().traces)
        editor.undo()
        assert editor.model.get(path) == [1.0, 0.0, 0.0]
        editor.redo()
        editor.set_value(("primitives", 1, "strength"), 1.25)
        editor.save()
        port = editor.port
    assert flowjax.load_scene(out).field.fields[1].strength == 1.25
    assert _same(flowjax.load_scene(out).field, editor.model.scene.field)
    with pytest.raises(OSError):  # the server is gone
        urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5)


# A page open in the browser, of any site, can reach the editor's port: the server must
# serve its own page only. One editor for these tests (each one compiles the preview): the
# breeze with a gust before its wind, so that deleting the gust gives the breeze's field,
# whose preview `test_editor_serves_edits_and_saves` compiled already (same capacity).
GUSTY = BREEZE.replace(
    "[[primitives]]",
    '[[primitives]]\nname = "gust"\nkind = "uniform"\nvelocity = [0.0, 0.5, 0.0]\n[[primitives]]',
    1,
)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    pytest.importorskip("viser")
    from flowjax._app._edit import Editor

    path = tmp_path_factory.mktemp("served") / "gusty.toml"
    path.write_text(GUSTY)
    with Editor(path, capacity=128) as editor:
        yield editor


def _request(editor, path="/", *, host=None, origin=None, cookie=None, websocket=True):
    # The status of one raw request (a websocket handshake, or a GET of the page),
    # with the headers a hostile page (or DNS rebinding) would send.
    import viser

    conn = http.client.HTTPConnection("127.0.0.1", editor.port, timeout=30)
    try:
        conn.putrequest("GET", path, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", host or f"127.0.0.1:{editor.port}")
        for name, value in (("Origin", origin), ("Cookie", cookie)):
            if value is not None:
                conn.putheader(name, value)
        if websocket:
            conn.putheader("Upgrade", "websocket")
            conn.putheader("Connection", "Upgrade")
            conn.putheader("Sec-WebSocket-Key", base64.b64encode(os.urandom(16)).decode())
            conn.putheader("Sec-WebSocket-Version", "13")
            conn.putheader("Sec-WebSocket-Protocol", f"viser-v{viser.__version__}")
        conn.endheaders()
        response = conn.getresponse()
        return response.status, response.getheader("Set-Cookie")
    finally:
        conn.close()


def test_the_server_refuses_other_sites(served):
    editor, scene = served, served.model.path
    text, version = scene.read_bytes(), editor.model.version
    own, port = f"http://127.0.0.1:{editor.port}", editor.port
    token = urllib.parse.parse_qs(urllib.parse.urlsplit(editor.url).query).get("token", ["t"])[0]
    q = f"/?token={token}"
    refused = {
        "another site's page": dict(path=q, origin="http://evil.example"),
        "another port's page": dict(path=q, origin=f"http://127.0.0.1:{port + 1}"),
        "a sandboxed page": dict(path=q, origin="null"),
        "a rebound name": dict(path=q, host=f"evil.example:{port}"),
        "a rebound name with our origin": dict(path=q, host=f"evil.example:{port}", origin=own),
        "a name hidden in the host": dict(path=q, host=f"127.0.0.1:{port}@evil.example"),
        "another port": dict(path=q, host=f"127.0.0.1:{port + 1}"),
        "no token": dict(origin=own),
        "a wrong token": dict(path="/?token=" + "x" * len(token), origin=own),
        "a wrong cookie": dict(origin=own, cookie=f"flowjax-edit-{port}=nope"),
    }
    for what, kw in refused.items():
        assert _request(editor, **kw)[0] == 403, what  # the websocket
        assert _request(editor, websocket=False, **kw)[0] == 403, what  # the page
    assert len(token) >= 32 and editor.url == f"{own}{q}"
    # The editor's own page, with its token, is served, and keeps the token in a cookie
    # (the client opens its websocket at the page's address, without the query).
    status, cookie = _request(editor, q, websocket=False)
    assert status == 200 and cookie.startswith(f"flowjax-edit-{port}={token};")
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    jar = cookie.partition(";")[0]
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"):
        origin = "http://" + host
        assert _request(editor, q, host=host, origin=origin)[0] == 101, host
        assert _request(editor, host=host, origin=origin, cookie=jar)[0] == 101, host
    assert _request(editor, q)[0] == 101  # a program, not a browser: no Origin
    assert _request(editor, websocket=False, cookie="a=b; " + jar)[0] == 200
    # What the hostile page sent never reached the scene, nor its file.
    assert scene.read_bytes() == text and editor.model.version == version


def test_the_gates_hosts():
    pytest.importorskip("websockets")
    from websockets.datastructures import Headers
    from websockets.http11 import Request

    from flowjax._app._edit._guard import Gate

    def refused(gate, host, origin=None, path="/", local=None):
        headers = Headers([("Host", host)] + ([("Origin", origin)] if origin else []))
        return gate.refusal(Request(path, headers), local) is not None

    loopback = Gate("127.0.0.1", 8080, None)  # `--no-token`: the host and origin checks stay
    assert not refused(loopback, "localhost:8080", "http://localhost:8080")
    assert refused(loopback, "evil.example:8080") and refused(loopback, "localhost")
    assert refused(loopback, "localhost:8080", "http://localhost:8080.evil.example")
    assert refused(loopback, "192.168.1.5:8080", local=("192.168.1.5", 8080))
    lan = Gate("192.168.1.5", 8080, "t")  # `--host 192.168.1.5`: that host is its own too
    assert not refused(lan, "192.168.1.5:8080", "http://192.168.1.5:8080", "/?token=t")
    assert refused(lan, "192.168.1.6:8080", path="/?token=t") and refused(lan, "192.168.1.5:8080")
    anywhere = Gate("0.0.0.0", 80, "t")  # every interface: the address it was reached at
    assert not refused(anywhere, "10.0.0.7", "http://10.0.0.7", "/?token=t", ("10.0.0.7", 80))
    assert not refused(anywhere, "10.0.0.7", path="/?token=t", local=("::ffff:10.0.0.7", 80))
    assert refused(anywhere, "10.0.0.8", path="/?token=t", local=("10.0.0.7", 80))
    assert refused(anywhere, "evil.example", path="/?token=t", local=("10.0.0.7", 80))


def test_the_address_carries_the_token():
    pytest.importorskip("viser")
    from types import SimpleNamespace

    from flowjax._app._edit import Editor

    # The address alone, without starting a server (`token=False` leaves `token` None).
    editor = object.__new__(Editor)
    editor.server = SimpleNamespace(get_port=lambda: 8080)
    for host, token, url in (
        ("127.0.0.1", "abc", "http://127.0.0.1:8080/?token=abc"),
        ("0.0.0.0", "abc", "http://127.0.0.1:8080/?token=abc"),
        ("::1", None, "http://[::1]:8080/"),
    ):
        editor.host, editor.token = host, token
        assert editor.url == url


@contextlib.contextmanager
def _page(editor):
    # A client as the editor's own page is (the page's address, token and origin), that
    # sends what a hostile or broken page could send.
    import msgspec
    import viser
    from viser import _messages
    from websockets.sync.client import connect

    url = editor.url.replace("http://", "ws://")
    origin = f"http://127.0.0.1:{editor.port}"
    protocol = f"viser-v{viser.__version__}"
    with connect(url, origin=origin, subprotocols=[protocol], max_queue=None) as ws:

        def send(message):
            ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

        n = len(editor.server.get_clients())
        camera = ((1.0, 0.0, 0.0, 0.0), (0.0, -3.0, 1.0), 1.0, 0.01, 100.0, 100, 100)
        send(_messages.ViewerCameraMessage(*camera, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)))
        _wait(lambda: len(editor.server.get_clients()) > n, "the page to connect")

        def update(handle, value, prop="value"):
            send(_messages.GuiUpdateMessage(handle._impl.uuid, {prop: value}))

        yield update


def _wait(predicate, what, timeout=60.0):
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.02)


def _button(editor, label):
    handles = editor.server.gui._gui_input_handle_from_uuid.values()
    return next(h for h in handles if re.fullmatch(label, str(getattr(h, "label", ""))))


def test_the_page_may_send_values_of_the_right_kind_only(served):
    editor = served
    radius = "emitters[0].radius"
    handles = {p[-1]: h for p, (h, _) in editor._control_handles.items() if p[0] == "emitters"}
    with _page(editor) as update:
        update(handles["radius"], 0.25)  # a good value is applied
        _wait(lambda: editor.model.get(("emitters", 0, "radius")) == 0.25, "the edit")
        assert editor.sync()
        doc, version = editor.model.doc, editor.model.version
        for handle, value, why in (
            (handles["radius"], True, f"{radius}: expected a number, got true"),
            (handles["radius"], 1e308, f"{radius}: expected a number that float32 holds"),
            (handles["radius"], "abc", f'{radius}: expected a number, got "abc"'),
            (handles["radius"], None, f"{radius}: expected a number, got null"),
            (handles["center"], [0.0, 1.0], "emitters[0].center: expected 3 values"),
            (handles["center"], [0.0, True, 0.0], "emitters[0].center[1]: expected a number"),
            (_button(editor, "Cancel fit"), True, "'Cancel fit': the control is disabled"),
        ):
            editor.last_error = None
            update(handle, value)
            _wait(lambda: editor.last_error is not None, f"the refusal of {value!r}", 10)
            assert editor.sync()
            assert why in editor.last_error
            assert editor._status_md.content.startswith("**not applied**: " + why)
            assert editor.model.doc == doc and editor.model.version == version
        editor.last_error = None
        update(handles["radius"], 0.5, prop="max")  # the page sets values, nothing else
        _wait(lambda: editor.last_error is not None, "the refusal of a slider's range")
        assert "value only" in editor.last_error
    editor.undo()
    assert editor.sync() and editor.model.get(("emitters", 0, "radius")) == 0.1


def test_quick_deletes_remove_what_was_clicked(served):
    # Two clicks on a Delete button before the first has run: the second must not
    # delete the primitive that took the first one's place. (Emitters: see
    # test_edits_address_primitives_and_emitters_by_name.)
    editor = served
    assert editor.model.scene.primitives == ("gust", "wind", "spring")
    hold = threading.Event()
    editor._jobs.submit(None, hold.wait)  # the job thread is busy with something else
    try:
        with _page(editor) as update:
            for _ in range(2):
                update(_button(editor, "Delete gust"), True)
            _wait(lambda: len(editor._jobs._pending) == 2, "the clicks to be queued")
    finally:
        hold.set()
    assert editor.sync()
    assert editor.model.scene.primitives == ("wind", "spring")
    assert "no primitive named 'gust'" in editor._status_md.content
    editor.undo()
    assert editor.sync() and editor.model.scene.primitives == ("gust", "wind", "spring")


def test_cli_edit_rejects_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(textwrap.dedent(BREEZE).replace("n_steps = 20", "n_steps = 0"))
    assert cli.main(["edit", str(bad)]) == cli.EXIT_INVALID
    assert "time.n_steps" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text(BREEZE)
    assert cli.main(["edit", str(good), "--port", "-3"]) == cli.EXIT_USAGE
    assert "--port" in capsys.readouterr().err
    assert math.isfinite(1.0)


@pytest.mark.slow
def test_flowjax_edit_serves_until_interrupted(breeze):
    # The command as a user runs it: prints the address, serves the page, and stops
    # cleanly (exit code 0, no process left) on Ctrl-C.
    pytest.importorskip("viser")
    import signal
    import subprocess
    import sys

    with subprocess.Popen(
        [sys.executable, "-m", "flowjax", "edit", str(breeze), "--capacity", "64"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    ) as proc:
        try:
            line = proc.stdout.readline()
            match = re.search(r"at (http://127\.0\.0\.1:\d+/\?token=\S+)", line)
            assert match, line
            with urllib.request.urlopen(match.group(1), timeout=30) as r:
                assert r.status == 200
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
            assert proc.returncode == 0, err
        finally:
            if proc.poll() is None:
                proc.kill()


@pytest.mark.slow
def test_the_edit_benchmark_runs():
    pytest.importorskip("viser")
    from flowjax._app._bench import _edit
    from flowjax._app._bench._common import ROW_KEYS

    rows = _edit.run(quick=True)
    assert [r["suite"] for r in rows] == ["edit", "edit"]
    for r in rows:
        assert set(ROW_KEYS) <= set(r) and r["unit"] == "ms" and r["value"] > 0
    assert rows[0]["baseline_value"] > 0 and rows[0]["ratio"] > 0
    assert "no recompilation during drags" in rows[0]["notes"]


def test_preview_counts_particles_stopped_at_a_singular_core(tmp_path):
    # The breeze with its wind stilled and its spring turned into a sink with no core
    # (strength -0.5, core radius 0), with the emitter's disc (radius 0.1) around it:
    # every emitted particle reaches the centre within a frame (from r0 = 0.1 in
    # r0**3 / (3 * 0.5) < 1 ms) and is stopped there. The same structure as the breeze, so
    # the preview reuses the programs compiled for the breeze's previews above.
    scene = (
        BREEZE.replace("velocity = [1.0, 0.0, 0.0]", "velocity = [0.0, 0.0, 0.0]")
        .replace("strength = 0.5\ncore_radius = 0.1", "strength = -0.5\ncore_radius = 0.0")
        .replace("center = [0.0, 0.0, 0.0]\nnormal", "center = [1.0, 0.0, 0.0]\nnormal")
    )
    path = tmp_path / "sink.toml"
    path.write_text(scene)
    p = Preview(flowjax.load_scene(path), capacity=128)
    p.seek(4)
    frame = p.snapshot()
    assert frame.unresolved > 0 and frame.particles.shape[0] == 0
