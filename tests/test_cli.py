"""The `flowjax` command line, run in-process on tiny scenes (a few frames, seeds and steps)."""

import json
import textwrap

import numpy as np
import pytest

import flowjax
import flowjax._cli as cli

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


def test_fit_writes_report_and_fitted_scene(tmp_path, capsys):
    scene = tiny(tmp_path)
    out = tmp_path / "out"
    code = cli.main(["fit", str(scene), "--out", str(out)])
    captured = capsys.readouterr()
    report = json.loads((out / "report.json").read_text())
    assert REPORT_KEYS <= set(report)
    assert report["iterations"] == 3 and report["solver"] == "levenberg-marquardt"
    assert report["scene"] == str(scene) and report["flowjax_version"] == flowjax.__version__
    assert code == (0 if report["result"] == "success" else 3)
    assert "goal: relative rms error" in captured.out
    assert "fit levenberg-marquardt [" in captured.err  # the progress bar
    # The fitted scene loads back and holds the fitted velocity, which moved the particles
    # towards the path's end (1, 0, 0.2) after 1 s from (0, 0, 0).
    fitted = flowjax.load_scene(out / "scene.toml")
    v = np.asarray(fitted.field.fields[0].velocity)
    assert np.linalg.norm(v - [1.0, 0.0, 0.2]) < np.linalg.norm(np.array([0.5, 0, 0]) - [1, 0, 0.2])
    assert report["loss_history"][-1] < report["loss_history"][0]
    for name in ("before.png", "after.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files


def test_resume_gives_the_uninterrupted_result(tmp_path, monkeypatch, capsys):
    scene = tiny(tmp_path, max_steps=3)
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    cli.main(["fit", str(scene), "--out", str(whole), "--no-plots"])

    # Ctrl-C after the first step: simulated by the progress callback raising it.
    real = cli.Progress.update

    def interrupt(self, count, info=""):
        real(self, count, info)
        if count == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(cli.Progress, "update", interrupt)
    assert cli.main(["fit", str(scene), "--out", str(parts), "--no-plots"]) == 130
    err = capsys.readouterr().err
    assert "--resume" in err and str(parts / "checkpoint.npz") in err
    assert json.loads((parts / "report.json").read_text())["result"] == "cancelled"
    assert not (parts / "scene.toml").exists()
    monkeypatch.setattr(cli.Progress, "update", real)
    cli.main(["fit", str(scene), "--out", str(parts), "--no-plots", "--resume"])

    a = flowjax.load_scene(whole / "scene.toml").field.fields[0].velocity
    b = flowjax.load_scene(parts / "scene.toml").field.fields[0].velocity
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ra = json.loads((whole / "report.json").read_text())
    rb = json.loads((parts / "report.json").read_text())
    assert ra["loss_history"] == rb["loss_history"] and ra["iterations"] == rb["iterations"] == 3


def test_unreachable_target_is_reported_honestly(tmp_path, capsys):
    # The path is 50 units away and 1 s long: no wind within the bounds gets there.
    scene = tiny(tmp_path, max_steps=2, path="[[50.0, 0.0, 0.0], [51.0, 0.0, 0.0]]")
    out = tmp_path / "out"
    assert cli.main(["fit", str(scene), "--out", str(out), "--no-plots"]) == 3
    report = json.loads((out / "report.json").read_text())
    assert report["result"] != "success" and report["relative_rms_error"] > 1.0
    assert "NOT met" in capsys.readouterr().out


def test_failure_mid_fit_leaves_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    from flowjax._io._checkpoint import load_checkpoint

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


def test_render_writes_plots_and_frames(tmp_path, capsys):
    out = tmp_path / "render"
    assert cli.main(["render", str(tiny(tmp_path)), "--out", str(out)]) == 0
    frames = sorted((out / "frames").glob("frame_*.png"))
    assert len(frames) == 5  # frames 0..4
    assert (out / "trajectories.png").exists() and (out / "animation.gif").exists()
    summary = json.loads((out / "render.json").read_text())
    assert summary["frames"] == 4 and summary["seeds"] == 2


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
