"""The design suite: every shipped inverse-design scene fitted from its naive start.

For each scene of [`flowjax.example_names`][] (the hand-placed `hose` demo and the
suite, whose splines start drawn `from_target` or straight), one row per scene: the
largest relative rms error of its targets (value) and, in the notes, the result, the
steps, the cold wall time (the first fit of the scene in this process, compilation
included) and the warm one (the same scene loaded again and fitted: the compiled step is
reused). Goals: success at <= 2% relative rms error, <= 30 s cold and <= 10 s warm; the
demo (`hose`) <= 5 s warm.

`--quick` fits three scenes for at most 3 steps (a smoke test; goals not judged).
"""

import time

from ._common import row

SUITE = "design"
COLD_GOAL, WARM_GOAL, DEMO_WARM_GOAL, RMS_GOAL = 30.0, 10.0, 5.0, 0.02
QUICK = ("hose", "s-curve", "detour")


def _fit(name: str, max_steps: int | None):
    import flowjax

    scene = flowjax.load_scene(flowjax.example_scene(name))
    kw = scene.fit_arguments()
    kw.pop("checkpoint_every", None)
    if max_steps is not None:
        kw["max_steps"] = max_steps
    start = time.perf_counter()
    sol = flowjax.fit(scene.field, scene.targets, **kw)
    return sol, time.perf_counter() - start


def fit_scene(name: str, *, max_steps: int | None = None) -> dict:
    """Fit one shipped scene cold, then warm; returns the figures of one suite row."""
    sol, cold = _fit(name, max_steps)
    again, warm = _fit(name, max_steps)
    return {
        "scene": name,
        "relative_rms_error": sol.relative_rms_error,
        "result": sol.result,
        "steps": sol.iterations,
        "cold_seconds": cold,
        "warm_seconds": warm,
        "warm_result": again.result,
        "targets": {t.name: t.relative_rms_error for t in sol.targets},
    }


def run(*, quick: bool = False, names=None) -> list[dict]:
    import flowjax

    names = tuple(names or (QUICK if quick else flowjax.example_names()))
    rows = []
    for name in names:
        r = fit_scene(name, max_steps=3 if quick else None)
        warm_goal = DEMO_WARM_GOAL if name == "hose" else WARM_GOAL
        met = (
            r["result"] == "success"
            and r["relative_rms_error"] <= RMS_GOAL
            and r["cold_seconds"] <= COLD_GOAL
            and r["warm_seconds"] <= warm_goal
        )
        rows.append(
            row(
                SUITE,
                f"design: {name}",
                100 * r["relative_rms_error"],
                "% rel. rms",
                baseline="cold fit / warm fit",
                baseline_value=r["cold_seconds"],
                ratio=r["cold_seconds"] / max(r["warm_seconds"], 1e-9),
                goal=f"success <= 2%, <= {COLD_GOAL:g} s cold, <= {warm_goal:g} s warm",
                met=None if quick else met,
                notes=(
                    f"{r['result']}, {r['steps']} steps, cold {r['cold_seconds']:.1f} s, "
                    f"warm {r['warm_seconds']:.1f} s"
                ),
            )
        )
    return rows
