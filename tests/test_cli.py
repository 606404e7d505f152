"""The `flowjax` command line, run in-process on tiny scenes (a few frames, seeds and steps)."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import flowjax
import flowjax._app._cli as cli

# A uniform wind whose velocity is fitted so two particles follow a timed path: tiny and
# fast (3 parameters, 10 frames), but a real fit.
TINY = """\
schema_version = 1
name = "tiny"
[time]
dt = 0.1
n_steps = 10
[solver]
max_steps = {max_steps}
tolerance = 0.05
[output]
frames = 4
render = ["trajectories", "frames", "animation"]
view = "xz"
dpi = 40
[[primitives]]
name = "wind"
kind = "uniform"
velocity = [0.5, 0.0, 0.0]
fit = ["velocity"]
bounds = {{ velocity = [-2.0, 2.0] }}
[[targets]]
kind = "path"
name = "line"
path = {path}
times = [0.0, 1.0]
seeds = [[0.0, 0.0, 0.0], [0.0, 0.05, 0.0]]
"""

REPORT_KEYS = {
    "rms_error",
    "max_error",
    "target_size",
    "relative_rms_error",
    "iterations",
    "wall_seconds",
    "solver",
    "result",
    "scene",
    "flowjax_version",
}


def tiny(tmp_path, name="tiny.toml", max_steps=3, path="[[0.0, 0.0, 0.0], [1.0, 0.0, 0.2]]"):
    p = tmp_path / name
    p.write_text(TINY.format(max_steps=max_steps, path=path))
    return p


def test_help_explains_every_command(capsys):
    assert cli.main(["--help"]) == 0
    text = capsys.readouterr().out
    for command in ("demo", "check", "fit", "render", "figures"):
        assert command in text
    assert "flowjax fit hose.toml --out out/hose" in text and "Exit codes" in text
    for command in ("demo", "check", "fit", "render"):
        assert cli.main([command, "--help"]) == 0
        assert "example" in capsys.readouterr().out


def test_no_command_prints_help(capsys):
    assert cli.main([]) == 2
    assert "Commands:" in capsys.readouterr().out


def test_check_ok(capsys):
    assert cli.main(["check", str(flowjax.example_scene())]) == 0
    out = capsys.readouterr().out
    assert "OK" in out and "hose (spline_flow)" in out and "loop" in out


def test_check_lists_every_problem(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        textwrap.dedent("""\
        schema_version = 1
        [time]
        n_steps = 10
        [[primitives]]
        kind = "source"
        position = [0, 0, 0]
        strength = "fast"
        strenght = 1
    """)
    )
    assert cli.main(["check", str(bad)]) == 1
    out = capsys.readouterr().out
    assert f'{bad}:primitives[0].strength: expected a number or a keyframe table, got "fast"' in out
    assert f'{bad}:primitives[0].strenght: unknown key; did you mean "strength"?' in out


def test_fit_writes_report_fitted_scene_and_design_plot(tmp_path, capsys):
    from PIL import Image

    # The tiny scene with a stream from a disc at the seeds (rendering only: the design
    # plot draws it), fitted for the three steps of `--max-steps` (the scene says five).
    # One command for every file the fit writes: each costs its plots (about a second).
    emitter = '[[emitters]]\nkind = "disc"\ncenter = [0.0, 0.0, 0.0]\nnormal = [1.0, 0.0, 0.0]\n'
    emitter += "radius = 0.05\nrate = 60.0\nlifetime = 1.0\n"
    scene = tiny(tmp_path, max_steps=5)
    scene.write_text(
        scene.read_text().replace("[output]\n", "[output]\ncapacity = 128\n") + emitter
    )
    out = tmp_path / "out"
    code = cli.main(["fit", str(scene), "--out", str(out), "--max-steps", "3"])
    captured = capsys.readouterr()
    report = json.loads((out / "report.json").read_text())
    assert REPORT_KEYS <= set(report)
    assert report["iterations"] == 3 and report["solver"] == "levenberg-marquardt"
    assert report["scene"] == str(scene) and report["flowjax_version"] == flowjax.__version__
    assert code == (0 if report["result"] == "success" else 3)
    # Judged by the scene's own tolerance (5%); the demo's goals are the demo's alone.
    assert "tolerance: relative rms error" in captured.out
    assert "the scene's tolerance 5%" in captured.out and "goal" not in captured.out
    assert report["tolerance"] == {
        "relative_rms_error": 0.05,
        "met": report["relative_rms_error"] <= 0.05,
    }
    assert "goal" not in report
    assert "fit levenberg-marquardt [" in captured.err  # the progress bar
    # The fitted scene loads back and holds the fitted velocity, which moved the particles
    # towards the path's end (1, 0, 0.2) after 1 s from (0, 0, 0).
    fitted = flowjax.load_scene(out / "scene.toml")
    v = np.asarray(fitted.field.fields[0].velocity)
    assert np.linalg.norm(v - [1.0, 0.0, 0.2]) < np.linalg.norm(np.array([0.5, 0, 0]) - [1, 0, 0.2])
    assert report["loss_history"][-1] < report["loss_history"][0]
    for name in ("before.png", "after.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The design problem, drawn with the emitter stream.
    assert f"  {out / 'design.png'}" in captured.out.splitlines()
    with Image.open(out / "design.png") as im:
        assert im.format == "PNG"
        width, height = im.size
        pixels = np.asarray(im.convert("L"), float)
    assert width > 2 * height  # before | after | loss, side by side
    assert pixels.std() > 10  # not blank
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files


def _interrupted_fit(monkeypatch, scene, out):
    """Run a fit of `scene` into `out` that Ctrl-C stops after its first step (simulated
    by the progress callback raising it)."""
    real = cli.Progress.update

    def interrupt(self, count, info=""):
        real(self, count, info)
        if count == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(cli.Progress, "update", interrupt)
    assert cli.main(["fit", str(scene), "--out", str(out), "--no-plots"]) == 130
    monkeypatch.setattr(cli.Progress, "update", real)


def test_resume_gives_the_uninterrupted_result(tmp_path, monkeypatch, capsys):
    scene = tiny(tmp_path, max_steps=3)
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    cli.main(["fit", str(scene), "--out", str(whole), "--no-plots"])

    _interrupted_fit(monkeypatch, scene, parts)
    err = capsys.readouterr().err
    assert "--resume" in err and str(parts / "checkpoint.npz") in err
    assert json.loads((parts / "report.json").read_text())["result"] == "cancelled"
    assert not (parts / "scene.toml").exists()
    cli.main(["fit", str(scene), "--out", str(parts), "--no-plots", "--resume"])

    a = flowjax.load_scene(whole / "scene.toml").field.fields[0].velocity
    b = flowjax.load_scene(parts / "scene.toml").field.fields[0].velocity
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ra = json.loads((whole / "report.json").read_text())
    rb = json.loads((parts / "report.json").read_text())
    assert ra["loss_history"] == rb["loss_history"] and ra["iterations"] == rb["iterations"] == 3
    # The wall time of the resumed run, and of both runs together.
    assert rb["total_wall_seconds"] > rb["wall_seconds"] > 0


def test_fit_refuses_to_start_over_an_unfinished_checkpoint(tmp_path, monkeypatch, capsys):
    scene, out = tiny(tmp_path), tmp_path / "out"
    _interrupted_fit(monkeypatch, scene, out)
    saved = (out / "checkpoint.npz").read_bytes()
    capsys.readouterr()
    assert cli.main(["fit", str(scene), "--out", str(out), "--no-plots"]) == 1
    err = capsys.readouterr().err
    assert f"{out / 'checkpoint.npz'} holds an unfinished fit (step 1)" in err
    assert "--resume" in err and "--force" in err
    assert (out / "checkpoint.npz").read_bytes() == saved
    # --force starts over from the scene's values: three steps, not two more.
    assert cli.main(["fit", str(scene), "--out", str(out), "--no-plots", "--force"]) in (0, 3)
    assert len(json.loads((out / "report.json").read_text())["loss_history"]) == 4
    # The fit in `out` finished, so a new one loses nothing and needs no --force.
    assert cli.main(["fit", str(scene), "--out", str(out), "--no-plots"]) in (0, 3)


def test_fit_never_overwrites_its_input(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    scene = tiny(out, name="scene.toml")
    text = "# the animator's notes\n" + scene.read_text()
    scene.write_text(text)
    assert cli.main(["fit", str(scene), "--out", str(out)]) == 1
    assert "which is the input scene" in capsys.readouterr().err
    assert scene.read_text() == text
    assert sorted(p.name for p in out.iterdir()) == ["scene.toml"]


def test_unreachable_target_is_reported_honestly(tmp_path, capsys):
    # The path is 50 units away and 1 s long: no wind within the bounds gets there.
    scene = tiny(tmp_path, max_steps=2, path="[[50.0, 0.0, 0.0], [51.0, 0.0, 0.0]]")
    out = tmp_path / "out"
    assert cli.main(["fit", str(scene), "--out", str(out), "--no-plots"]) == 3
    report = json.loads((out / "report.json").read_text())
    assert report["result"] != "success" and report["relative_rms_error"] > 1.0
    assert "NOT met" in capsys.readouterr().out


def test_failure_mid_fit_leaves_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    from flowjax._files._checkpoint import load_checkpoint

    scene = tiny(tmp_path, max_steps=3)
    real = cli.Progress.update

    def fail(self, count, info=""):
        real(self, count, info)
        if count == 2:
            raise RuntimeError("advect: a trajectory became NaN or inf")

    monkeypatch.setattr(cli.Progress, "update", fail)
    out = tmp_path / "out"
    assert cli.main(["fit", str(scene), "--out", str(out), "--no-plots"]) == 1
    err = capsys.readouterr().err
    assert "the fit failed: advect: a trajectory became NaN or inf" in err
    assert str(out / "checkpoint.npz") in err
    assert load_checkpoint(out / "checkpoint.npz")["step"] == 1  # the last good step


def test_unwritable_out_is_a_clear_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    out = blocker / "out"
    assert cli.main(["fit", str(tiny(tmp_path)), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"cannot write to the output directory {out}" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "tiny.toml"]


def test_fit_refuses_a_scene_with_nothing_to_fit(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(
        TINY.format(max_steps=3, path="[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]")
        .replace('fit = ["velocity"]\n', "")
        .replace("bounds = { velocity = [-2.0, 2.0] }\n", "")
    )
    assert cli.main(["fit", str(p), "--out", str(tmp_path / "o")]) == 1
    assert "nothing to fit" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# Slow: the drawn plots of `flowjax render` (frames, animation); the command's files and
# summary are checked by default (test_render_reports_particles_stopped_at_a_singular_core
# renders this scene's simulation, tests/test_render_cli.py every renderer output).
@pytest.mark.slow
def test_render_writes_plots_and_frames(tmp_path, capsys):
    # The sink scene below (two seeds, an emitter, three frames: each drawn frame costs
    # its plot), asked for every output:
    # `test_render_reports_particles_stopped_at_a_singular_core` renders the same
    # simulation, with the programs compiled here.
    scene = tmp_path / "sink.toml"
    scene.write_text(
        SINK.replace(
            'render = ["trajectories"]', 'render = ["trajectories", "frames", "animation"]'
        )
    )
    out = tmp_path / "render"
    assert cli.main(["render", str(scene), "--out", str(out)]) == 0
    frames = sorted((out / "frames").glob("frame_*.png"))
    assert len(frames) == 4  # frames 0..3
    assert (out / "trajectories.png").exists() and (out / "animation.gif").exists()
    summary = json.loads((out / "render.json").read_text())
    assert summary["frames"] == 3 and summary["seeds"] == 2


@pytest.mark.slow
def test_demo_meets_the_goal(tmp_path, capsys):
    out = tmp_path / "demo"
    code = cli.main(["demo", "--out", str(out)])
    report = json.loads((out / "report.json").read_text())
    assert code == 0 and report["result"] == "success"
    assert report["relative_rms_error"] <= 0.02
    assert "goal: relative rms error" in capsys.readouterr().out
    for name in ("scene.toml", "before.png", "after.png"):
        assert (out / name).exists()


# -- Ctrl-C ------------------------------------------------------------------------------------

_INTERRUPT_MODULE = Path(flowjax.__file__).with_name("_interrupt.py")
# The first lines of a script that imports `flowjax/_interrupt.py` alone, as `m` (not
# flowjax, whose import would take seconds).
_LOAD_INTERRUPTS = f"""
import importlib.util
spec = importlib.util.spec_from_file_location("i", {str(_INTERRUPT_MODULE)!r})
m = importlib.util.module_from_spec(spec)
spec.loader.exec_module(m)
"""


def _interrupt_after(cmd, ready, delay=0.0, timeout=120):
    """Start `cmd`, wait for `ready` on its stdout (or for `delay` seconds when `ready` is
    None), send SIGINT; return (exit code, seconds from the signal to the exit, stderr)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # Children of a non-interactive shell's background jobs inherit SIGINT ignored: restore
    # it in a small launcher that then execs `cmd` (a `preexec_fn` would fork this process,
    # which JAX warns against once it runs).
    launch = "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    launch += "os.execv(sys.argv[1], sys.argv[1:])"
    p = subprocess.Popen(
        [sys.executable, "-c", launch, *cmd],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        if ready is not None:
            for line in p.stdout:
                if ready in line:
                    break
        time.sleep(delay)
        start = time.perf_counter()
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=timeout)
        return p.returncode, time.perf_counter() - start, err
    finally:
        p.kill()


def test_ctrl_c_inside_a_long_native_call_ends_the_command_within_two_seconds():
    # A long call that releases the GIL and never looks at signals, as XLA's compiler does:
    # Python's handler cannot run until it returns, so the watcher thread must end it.
    script = _LOAD_INTERRUPTS + textwrap.dedent(
        """
        import hashlib
        with m.Interrupts() as it:
            it.farewell = lambda: "saved: step 3\\n"
            print("ready", flush=True)
            hashlib.pbkdf2_hmac("sha256", b"p", b"s", 10**9)
        """
    )
    code, seconds, err = _interrupt_after([sys.executable, "-c", script], "ready", delay=0.5)
    assert code == 130 and seconds < 2.0
    assert err == "saved: step 3\n"


def test_ctrl_c_inside_a_gc_callback_or_del_reaches_the_command():
    # A Ctrl-C whose handler runs inside code Python cannot raise from (JAX's garbage-
    # collector callback, a `__del__`) must not print "Exception ignored" with a traceback:
    # it reaches the command's own code as `KeyboardInterrupt`, once.
    script = _LOAD_INTERRUPTS + textwrap.dedent(
        """
        import gc, signal, sys

        class Dropped:
            def __del__(self):
                signal.raise_signal(signal.SIGINT)

        def in_gc(phase, info):
            if phase == "start":
                signal.raise_signal(signal.SIGINT)

        for where in ("del", "gc"):
            with m.Interrupts(grace=60) as it:
                try:
                    if where == "del":
                        Dropped()
                    else:
                        gc.callbacks.append(in_gc)
                        gc.collect()
                    for _ in range(10**6):
                        pass
                    print(where, "missed", flush=True)
                except KeyboardInterrupt:
                    print(where, "caught", it.interrupted, flush=True)
                finally:
                    if in_gc in gc.callbacks:
                        gc.callbacks.remove(in_gc)
            assert sys.unraisablehook is sys.__unraisablehook__
        """
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert r.stdout.splitlines() == ["del caught True", "gc caught True"]


def test_ctrl_c_while_the_libraries_load_prints_one_line(tmp_path):
    # Importing JAX takes over a second: a signal 0.6 s after the start arrives inside it.
    cmd = [sys.executable, "-m", "flowjax", "check", str(tiny(tmp_path))]
    code, seconds, err = _interrupt_after(cmd, None, delay=0.6)
    assert code == 130 and seconds < 2.0
    assert err == "flowjax: interrupted\n"


@pytest.mark.slow
def test_ctrl_c_while_the_first_fit_step_compiles_exits_130_and_resumes(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "flowjax", "demo", "--out", str(out)]
    code, seconds, err = _interrupt_after(cmd, "flowjax demo: fitting", delay=1.0)
    assert code == 130 and seconds < 2.0, err
    # The fit's progress lines may come first (a fast machine reaches them within the
    # delay); the command's last word is the interruption, with no traceback.
    lines = err.splitlines()
    assert "Traceback" not in err and lines and lines[-1].startswith("flowjax: interrupted"), err
    # Whatever was saved, --resume (or --force) continues from it to the goal.
    flag = "--resume" if (out / "checkpoint.npz").exists() else "--force"
    assert cli.main(["demo", "--out", str(out), flag]) == 0


SINK = """\
schema_version = 1
[time]
dt = 0.1
n_steps = 3
[output]
frames = 3
render = ["trajectories"]
view = "xz"
dpi = 40
capacity = 64
[[primitives]]
kind = "sink"
position = [0.0, 0.0, 0.0]
strength = 0.5
[[targets]]
kind = "reach"
region = { kind = "sphere", center = [0.0, 0.0, 0.0], radius = 0.1 }
seeds = [[0.2, 0.0, 0.0], [0.0, 3.0, 0.0]]
[[emitters]]
kind = "point"
position = [0.0, 0.0, 0.2]
rate = 20.0
"""


def test_render_reports_particles_stopped_at_a_singular_core(tmp_path, capsys):
    # A sink with no core swallows the near seed and every emitted particle within a frame
    # (r0 = 0.2 reaches the centre at r0**3 / (3 m) = 5 ms); the far seed is untouched.
    scene = tmp_path / "sink.toml"
    scene.write_text(SINK)
    out = tmp_path / "out"
    assert cli.main(["render", str(scene), "--out", str(out)]) == 0
    summary = json.loads((out / "render.json").read_text())
    stopped = summary["particles_stopped"]
    assert set(stopped) == {"unresolved"} and stopped["unresolved"] >= 2
    assert "stopped early: a step could not resolve the flow" in capsys.readouterr().err


def test_a_fit_that_cannot_start_names_the_primitive(tmp_path, capsys):
    # A wind of 1e30 (finite in float32) throws the seeds past any path in one frame.
    # Bounded, far out of its way, it is the tiny scene's problem (the same shapes and
    # bounds, other values): the fit reuses the programs the other tests compiled.
    p = tmp_path / "gale.toml"
    p.write_text(
        TINY.format(max_steps=2, path="[[0.0, 0.0, 0.0], [1.0, 0.0, 0.2]]")
        .replace("velocity = [0.5, 0.0, 0.0]", "velocity = [1e30, 0.0, 0.0]")
        .replace("velocity = [-2.0, 2.0]", "velocity = [-1e31, 1e31]")
    )
    assert cli.main(["fit", str(p), "--out", str(tmp_path / "o"), "--no-plots"]) == 1
    err = capsys.readouterr().err
    assert "flowjax: error: " in err and "Traceback" not in err
    assert f"{p}:primitives[0] (wind) moves the seeds at speed 1e+30" in err


def test_progress_says_what_it_waits_for_with_the_elapsed_time():
    import io
    import time

    stream = io.StringIO()
    bar = cli.Progress(10, "fit levenberg-marquardt", stream=stream)
    bar.wait("compiling the solver step", every=0.05)
    time.sleep(0.3)
    bar.update(1, "loss 1.0e-02")
    time.sleep(0.15)  # no more waiting lines once the first step is in
    bar.close()
    lines = stream.getvalue().splitlines()
    waiting = [line for line in lines if "compiling the solver step" in line]
    assert len(waiting) >= 3, lines
    seconds = [float(line.rsplit(" ", 1)[1].rstrip("s")) for line in waiting]
    assert seconds == sorted(seconds) and seconds[-1] >= 0.2
    assert all("compiling" not in line for line in lines[len(waiting) :])
    assert "1/10" in lines[len(waiting)]  # the first step is shown, even in a log


def test_demo_lists_the_design_suite(capsys):
    import tomllib

    assert cli.main(["demo", "--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = [line.split()[0] for line in lines]
    assert names[0] == "hose" and len(names) >= 10
    assert set(names) == set(flowjax.example_names())
    for name, line in zip(names, lines):
        with open(flowjax.example_scene(name), "rb") as f:
            assert tomllib.load(f)["description"] in line


def test_demo_of_an_unknown_example_names_the_choices(capsys):
    assert cli.main(["demo", "nope"]) == 2
    err = capsys.readouterr().err
    assert "'nope'" in err and "figure-eight" in err and "--list" in err


def test_check_prints_what_a_drawn_spline_chose(capsys):
    assert cli.main(["check", str(flowjax.example_scene("loop"))]) == 0
    out = capsys.readouterr().out
    assert "spline from target 'loop'" in out
    assert "control points" in out and "strength" in out and "radius" in out


# Slow: a hint in the report; `flowjax fit` and its report are checked by default
# (test_fit_writes_report_fitted_scene_and_design_plot).
@pytest.mark.slow
def test_a_fit_that_stops_short_suggests_the_drawn_start(tmp_path, capsys):
    # A straight hand-placed spline under an arc it cannot follow in one step.
    scene = tmp_path / "straight.toml"
    scene.write_text(
        textwrap.dedent(
            """\
            schema_version = 1
            [time]
            dt = 0.1
            n_steps = 10
            [solver]
            max_steps = 1
            [[primitives]]
            name = "hose"
            kind = "spline_flow"
            strength = 1.0
            radius = 0.3
            fit = ["control_points"]
            [primitives.spline]
            control_points = [[0, 0, 0], [0.3, 0, 0], [0.7, 0, 0], [1, 0, 0]]
            clamped = true
            [[targets]]
            kind = "path"
            name = "arc"
            path = [[0, 0, 0], [0.3, 0, 0.3], [0.7, 0, 0.3], [1, 0, 0]]
            seeds = [[0, 0, 0]]
            """
        )
    )
    code = cli.main(["fit", str(scene), "--out", str(tmp_path / "out"), "--no-plots"])
    out = capsys.readouterr().out
    assert code == cli.EXIT_NOT_REACHED, out
    assert "hint: start 'hose' on the drawn path" in out and 'from_target = "arc"' in out
    assert "restarts = 3" in out
