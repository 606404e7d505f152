"""flowjax's design suite: the shipped inverse-design scenes, each from a naive start."""

import importlib.util
from pathlib import Path

import pytest

import flowjax

ROOT = Path(__file__).resolve().parent.parent
SUITE = [n for n in flowjax.example_names() if n != "hose"]


def test_the_shipped_scenes_are_what_the_generator_writes(capsys):
    # `python experiments/design_suite.py --check`, in this process (a new interpreter
    # would spend a few seconds importing JAX and SciPy before comparing text files).
    spec = importlib.util.spec_from_file_location(
        "design_suite", ROOT / "experiments" / "design_suite.py"
    )
    generator = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(generator)
    assert generator.main(["--check"]) == 0, capsys.readouterr().err


def test_the_suite_has_ten_scenes_that_start_naive():
    assert len(SUITE) >= 10
    for name in SUITE:
        scene = flowjax.load_scene(flowjax.example_scene(name))
        assert scene.description
        # Every spline flow is drawn from a target or starts straight: none hand-placed.
        for i, kind in enumerate(scene.kinds):
            if kind != "spline_flow":
                continue
            entry = scene._entries[i]
            if "from_target" in entry.spec["spline"]:
                continue
            cp = entry.spec["spline"]["control_points"]
            d = cp[1:] - cp[:-1]
            cross = d[1:, 0] * d[:-1, 1] - d[1:, 1] * d[:-1, 0]
            assert abs(cross).max() < 1e-6, f"{name}: {scene.primitives[i]} is not straight"


@pytest.mark.slow
@pytest.mark.parametrize("name", SUITE)
def test_every_suite_scene_meets_its_target(name):
    scene = flowjax.load_scene(flowjax.example_scene(name))
    kw = scene.fit_arguments()
    kw.pop("checkpoint_every", None)
    sol = flowjax.fit(scene.field, scene.targets, **kw)
    assert sol.result == "success", (name, sol.result, sol.message)
    assert sol.relative_rms_error <= 0.02


@pytest.mark.slow
def test_the_design_bench_reports_every_scene_and_the_step_bound():
    from flowjax._app._bench import _design

    rows = _design.run(quick=True, names=("s-curve", "keyframed"))
    names = [r["name"] for r in rows]
    assert names == ["design: s-curve", "design: keyframed", "design: demo solver step"]
    for r in rows[:2]:
        assert r["met"] is None  # quick: three steps, goals not judged
        assert "cold" in r["notes"] and "warm" in r["notes"]
    step = rows[-1]
    assert step["value"] > 0 and step["baseline_value"] > 0
    assert step["ratio"] == pytest.approx(step["baseline_value"] / step["value"])
