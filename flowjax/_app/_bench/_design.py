"""The design suite: every shipped inverse-design scene fitted from its naive start.

For each scene of [`flowjax.example_names`][] (the hand-placed `hose` demo and the
suite, whose splines start drawn `from_target` or straight), one row per scene: the
largest relative rms error of its targets (value) and, in the notes, the result, the
steps, the cold wall time (the first fit of the scene in this process, compilation
included) and the warm one (the same scene loaded again and fitted: the compiled step is
reused). Goals: success at <= 2% relative rms error, <= 30 s cold and <= 10 s warm; the
demo (`hose`) <= 5 s warm. Then the demo's solver step against its arithmetic bound, and
the keyframed scene with 6, 40 and 64 control points fitted with a forward-mode and a
reverse-mode Jacobian: the choice of `jacobian="auto"` should be the faster (within 10%).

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


def step_time_and_bound(name: str = "hose", steps: int = 5) -> dict:
    """One solver step of a scene's fit, warm, against its arithmetic bound.

    The bound: a forward-mode Levenberg-Marquardt step evaluates the spline sums once
    per fitted parameter plus once (the Jacobian's columns and the residual), each time
    for every particle, frame and RK4 stage against every quadrature node; at the
    point-node throughput of the batched spline sum measured here, that many
    evaluations take `bound` seconds. The solve's own linear algebra is left out (tiny).
    """
    import equinox as eqx
    import jax
    import numpy as np

    import flowjax

    from ._common import best_time, block

    scene = flowjax.load_scene(flowjax.example_scene(name))
    kw = scene.fit_arguments()
    kw.pop("checkpoint_every", None)
    kw.update(max_steps=steps, stop_when_reached=False)
    flowjax.fit(scene.field, scene.targets, **{**kw, "max_steps": 1})  # compile
    ticks = []
    flowjax.fit(
        scene.field, scene.targets, callback=lambda s: ticks.append(time.perf_counter()), **kw
    )
    # The median time between steps: the step itself, without the fit's set-up.
    per_step = float(np.median(np.diff(ticks)))

    flows = [f for f in scene.field.fields if isinstance(f, flowjax.SplineFlow)]
    nodes = sum(int(f.nodes()[0].shape[0]) for f in flows)
    spec = flowjax.parameter_spec(scene.field, kw["params"])
    n_par = sum(int(x.size) for x in jax.tree.leaves(eqx.partition(scene.field, spec)[0]))
    # The fit advects each distinct set of seeds once (targets sharing seeds share it).
    from ..._design._fit import _seed_plan

    seeds, _ = _seed_plan(scene.targets)
    particles = int(seeds.shape[0])
    evaluations = (n_par + 1) * particles * scene.n_steps * 4 * nodes
    prepared = flowjax.prepare(scene.field)
    pts = jax.random.normal(jax.random.key(0), (4096, 3))
    fn = jax.jit(lambda p: prepared.evaluate_many(p, 0.0))
    block(fn(pts))
    rate = 4096 * nodes / best_time(lambda: block(fn(pts)), repeats=5, min_seconds=0.5)
    bound = evaluations / rate
    return {
        "step_seconds": per_step,
        "bound_seconds": bound,
        "evaluations": evaluations,
        "rate": rate,
        "n_par": n_par,
        "nodes": nodes,
        "particles": particles,
    }


JACOBIAN_CONTROL_POINTS = (6, 40, 64)


def jacobian_choice(control_points: int, steps: int = 5) -> dict:
    """One solver step of the keyframed scene with `control_points` per spline, with a
    forward-mode and a reverse-mode Jacobian (warm: the median time between steps), and
    what `jacobian="auto"` picks ([`flowjax.choose_jacobian`][])."""
    import tempfile
    from pathlib import Path

    import numpy as np

    import flowjax

    text = Path(flowjax.example_scene("keyframed")).read_text()
    if "control_points = 6" not in text:
        raise RuntimeError("bench: the keyframed scene no longer has 6 control points.")
    with tempfile.TemporaryDirectory(prefix="flowjax-bench-jacobian-") as tmp:
        path = Path(tmp) / "keyframed.toml"
        path.write_text(text.replace("control_points = 6", f"control_points = {control_points}"))
        scene = flowjax.load_scene(path)
    kw = scene.fit_arguments()
    kw.pop("checkpoint_every", None)
    kw["stop_when_reached"] = False
    out = {"control_points": control_points}
    for jac in ("fwd", "bwd"):
        flowjax.fit(scene.field, scene.targets, **{**kw, "jacobian": jac, "max_steps": 1})
        ticks: list[float] = []
        sol = flowjax.fit(
            scene.field,
            scene.targets,
            **{**kw, "jacobian": jac, "max_steps": steps},
            callback=lambda s: ticks.append(time.perf_counter()),
        )
        out[jac] = float(np.median(np.diff(ticks)))
    out["n_par"], out["n_res"] = sol.num_parameters, sol.num_residuals
    auto = flowjax.fit(scene.field, scene.targets, **{**kw, "max_steps": 0})
    out["auto"] = auto.jacobian
    return out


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
    # After the scenes, so that their cold times are cold.
    s = step_time_and_bound("hose", steps=2 if quick else 5)
    rows.append(
        row(
            SUITE,
            "design: demo solver step",
            s["step_seconds"],
            "s",
            baseline="arithmetic bound",
            baseline_value=s["bound_seconds"],
            ratio=s["bound_seconds"] / s["step_seconds"],
            goal="<= 5x the bound",
            met=None if quick else s["step_seconds"] <= 5 * s["bound_seconds"],
            notes=(
                f"{s['evaluations']:.3g} point-node evaluations ({s['n_par']} parameters + 1, "
                f"{s['particles']} particles, 4 RK4 stages, {s['nodes']} nodes) at "
                f"{s['rate']:.3g}/s"
            ),
        )
    )
    if not quick:
        for cp in JACOBIAN_CONTROL_POINTS:
            j = jacobian_choice(cp)
            best = min(j["fwd"], j["bwd"])
            rows.append(
                row(
                    SUITE,
                    f"design: jacobian, {j['n_par']} parameters, {j['n_res']} residuals",
                    j[j["auto"]] if j["auto"] in j else float("nan"),
                    "s",
                    baseline="the faster of fwd and bwd",
                    baseline_value=best,
                    ratio=best / j[j["auto"]] if j["auto"] in j else None,
                    goal="auto within 1.1x of the faster",
                    met=j["auto"] in j and j[j["auto"]] <= 1.1 * best,
                    notes=(
                        f"keyframed, {cp} control points: fwd {j['fwd']:.3g} s, bwd "
                        f"{j['bwd']:.3g} s per step; auto picks {j['auto']}"
                    ),
                )
            )
    return rows
