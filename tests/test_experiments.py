"""The example scripts in experiments/ run to the end and write what they promise.

Each test runs one script in-process (the scripts are not a package, so they are loaded by
path) into a temporary folder. They take tens of seconds each, so all are `slow`; CI runs
them with `-m slow`. The physics inside each script is checked by the library's own tests;
these only catch a script broken by a change of API.
"""

import importlib.util
import json
import runpy
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"

pytestmark = pytest.mark.slow


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"_experiment_{name}", EXPERIMENTS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def written(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir() if p.stat().st_size > 0}


@pytest.fixture(autouse=True)
def close_figures():
    # The scripts draw with pyplot; figures left open would pile up across tests (and
    # matplotlib warns, an error here, at more than 20).
    yield
    import matplotlib.pyplot as plt

    plt.close("all")


def test_thesis_figures(tmp_path):
    load("thesis_figures").main(["--out", str(tmp_path)])
    assert {
        "fig4_1_source.png",
        "fig4_2_sink.png",
        "fig4_3_vortex.png",
        "fig4_6_spline.png",
        "fig4_7_spline_view2.png",
        "fig4_8_two_splines.png",
    } <= written(tmp_path)


def test_candle_smoke(tmp_path):
    # Two seconds of the eight-second animation (60 frames): the same script end to end,
    # simulation, frames, strip and GIF, at a quarter of its cost.
    load("candle_smoke").main(["--out", str(tmp_path), "--duration", "2"])
    files = written(tmp_path)
    assert {"strip.png", "candle_smoke.gif"} <= files
    assert len([f for f in files if f.startswith("frame_") and f.endswith(".png")]) == 4


def test_rock_in_river(tmp_path):
    # Two seconds of the nine-second animation (60 frames), as for the candle above.
    load("rock_in_river").main(["--out", str(tmp_path), "--duration", "2"])
    files = written(tmp_path)
    assert {"strip.png", "rock_in_river.gif"} <= files
    assert len([f for f in files if f.startswith("frame_") and f.endswith(".png")]) == 3


def test_flow_around_sphere(tmp_path, capsys):
    load("flow_around_sphere").main(["--out", str(tmp_path)])
    assert "fig5_1_flow_around_sphere.png" in written(tmp_path)
    assert "speed at the equator / U: 1.5000" in capsys.readouterr().out


def test_liquid_skull(tmp_path, capsys):
    load("liquid_skull").main(["--out", str(tmp_path)])
    files = written(tmp_path)
    assert {"liquid_skull_frames.png", "liquid_skull.gif"} <= files
    assert len([f for f in files if f.startswith("frame_") and f.endswith(".png")]) == 8
    objs = sorted((tmp_path / "obj").glob("skull_*.obj"))
    assert len(objs) == 97
    # Every frame keeps the icosphere's connectivity (4 subdivisions: 2562 vertices, 5120
    # triangles), and the script reports a volume change.
    lines = objs[-1].read_text().splitlines()
    assert sum(line.startswith("v ") for line in lines) == 2562
    assert sum(line.startswith("f ") for line in lines) == 5120
    out = capsys.readouterr().out
    change = float(out.split("max |V / V0 - 1| over all 97 frames:")[1].split()[0])
    assert change < 0.02  # the flow is divergence-free; what is lost is the triangles' error


def test_inverse_design_walkthrough(tmp_path, monkeypatch):
    # A plain top-to-bottom script (also a jupytext notebook) with no main(): it reads its
    # output folder and its number of solver steps from the environment at import time.
    monkeypatch.setenv("FLOWJAX_WALKTHROUGH_STEPS", "2")
    monkeypatch.setenv("FLOWJAX_WALKTHROUGH_OUT", str(tmp_path))
    monkeypatch.setattr(sys, "argv", [str(EXPERIMENTS / "inverse_design_walkthrough.py")])
    runpy.run_path(str(EXPERIMENTS / "inverse_design_walkthrough.py"), run_name="__main__")
    assert {"1-scene.png", "3-loss.png", "4-before-after.png", "hose-fitted.toml"} <= written(
        tmp_path
    )


def test_design_walkthrough_notebook_runs(tmp_path, monkeypatch):
    # A notebook with no stored outputs: its code cells run in order in one namespace, as a
    # kernel would run them, with the straight start's fit capped at 3 solver steps.
    import matplotlib

    notebook = json.loads((EXPERIMENTS / "design_walkthrough.ipynb").read_text())
    assert notebook["nbformat"] == 4
    cells = notebook["cells"]
    assert cells and all({"cell_type", "metadata", "source"} <= set(c) for c in cells)
    assert {c["cell_type"] for c in cells} == {"markdown", "code"}
    code = [c for c in cells if c["cell_type"] == "code"]
    assert all(c["outputs"] == [] and c["execution_count"] is None for c in code)

    matplotlib.use("Agg")
    monkeypatch.setenv("FLOWJAX_WALKTHROUGH_STEPS", "3")
    monkeypatch.delenv("FLOWJAX_WALKTHROUGH_OUT", raising=False)
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__main__"}
    for i, cell in enumerate(code):
        source = "".join(cell["source"])
        exec(compile(source, f"design_walkthrough.ipynb, code cell {i}", "exec"), namespace)

    straight, drawn = namespace["straight"], namespace["drawn"]
    assert straight.iterations <= 3
    assert drawn.result == "success"  # from the drawn start: the 2% goal in about 7 steps
    assert drawn.relative_rms_error < straight.relative_rms_error
    assert "figure-eight-fitted.toml" in written(tmp_path / "out" / "design_walkthrough")


def test_jacobian_modes(tmp_path, monkeypatch):
    out = tmp_path / "modes.json"
    monkeypatch.setattr(sys, "argv", ["jacobian_modes.py", "--quick", "--json", str(out)])
    load("jacobian_modes").main()
    rows = json.loads(out.read_text())
    assert [r["jacobian"] for r in rows] == ["fwd", "bwd"]
    assert all(r["num_parameters"] == 24 and r["num_residuals"] == 36 for r in rows)
    assert all(r["step_seconds"] > 0 for r in rows)


def test_scaling_processes(tmp_path):
    # One and two processes of a tiny advection: the script's harness, not its figures.
    report = load("scaling_processes").main(
        [
            "--out",
            str(tmp_path),
            "--particles",
            "2000",
            "--frames",
            "2",
            "--repeats",
            "1",
            "--processes",
            "1",
            "2",
        ]
    )
    assert [r["processes"] for r in report["rows"]] == [1, 2]
    assert all(r["strong_seconds"] > 0 and r["weak_seconds"] > 0 for r in report["rows"])
    assert report["rows"][0]["strong_speedup"] == 1.0
    assert json.loads((tmp_path / "scaling_processes.json").read_text())["rows"] == report["rows"]


def test_scaling_fit(tmp_path):
    # The fit without a mesh and over one process, tiny: the script's harness, not its
    # figures (tests/test_distributed.py checks the fit over two processes).
    report = load("scaling_fit").main(
        [
            "--out",
            str(tmp_path),
            "--particles",
            "50",
            "--frames",
            "4",
            "--steps",
            "2",
            "--processes",
            "0",
            "1",
        ]
    )
    assert [r["processes"] for r in report["rows"]] == [0, 1]
    assert all(r["steps_seconds"] > 0 and r["iterations"] == 2 for r in report["rows"])
    assert report["rows"][1]["loss_rel_diff"] < 1e-5
    assert json.loads((tmp_path / "scaling_fit.json").read_text())["rows"] == report["rows"]
