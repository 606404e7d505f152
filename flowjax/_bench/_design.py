"""The inverse-design demo: the built-in hose/loop/bucket scene fitted with its settings.

Goal: the particles' relative rms distance to the loop at most 2% of its diameter, in a
fit of at most 30 s (wall clock, including compilation). `--quick` caps the fit at 3
steps (a smoke test; the goal is then not judged).
"""

import time

from ._common import row

SUITE = "design"


def run(*, quick: bool = False) -> list[dict]:
    import flowjax

    scene = flowjax.load_scene(flowjax.example_scene())
    kw = scene.fit_arguments()
    kw.pop("checkpoint_every", None)
    if quick:
        kw["max_steps"] = 3
    start = time.perf_counter()
    sol = flowjax.fit(scene.field, scene.targets, **kw)
    wall = time.perf_counter() - start
    loop = next(t for t in sol.targets if t.name == "loop")
    err = float(loop.relative_rms_error)
    return [
        row(
            SUITE,
            "inverse design: loop error",
            100 * err,
            "% of diameter",
            goal="<= 2%",
            met=None if quick else err <= 0.02,
            notes=f"result {sol.result}, {sol.iterations} steps",
        ),
        row(
            SUITE,
            "inverse design: fit wall time",
            wall,
            "s",
            baseline="goal 30 s",
            baseline_value=30.0,
            ratio=30.0 / wall,
            goal="<= 30 s",
            met=None if quick else wall <= 30.0,
            notes="including compilation",
        ),
    ]
