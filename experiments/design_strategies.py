"""Which start and strategy make inverse design converge on scenes nobody tuned.

On scenes of flowjax's design suite (`flowjax demo --list`), each fitted four ways with
Levenberg-Marquardt, the loss recorded against wall time:

- `straight`: what a new user writes: the spline straight from the path's start to its
  end (as many control points as `from_target` would choose), strength and radius as
  `from_target` chooses them;
- `straight + restarts`: the same, restarting up to 3 times from a perturbed copy of
  the best parameters when the solve stalls (`restarts = 3` in `[solver]`);
- `drawn`: the spline drawn `from_target` (the suite's own start, and the default);
- `drawn + restarts`: the drawn start with the same restarts;
- `coarse-to-fine`: drawn with half the control points, fitted, then every span split
  by exact knot insertion (`flowjax.BSpline.insert_knot`: the curve is unchanged) and
  fitted again.

Writes `--out`/design_strategies.png (loss against time, one panel per scene) and
prints a table (relative rms error, result, steps, wall time). The scene's solver step
is compiled before the strategies run, so their times are warm, except that coarse to
fine compiles the steps of its two other shapes in its own time; the machine's load
changes the times too: compare the steps, and the times within one run.

    python experiments/design_strategies.py --out docs/images
    python experiments/design_strategies.py --scenes s-curve --max-steps 5   # a quick look
"""

import argparse
import time
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

import flowjax
from flowjax._spline._from_path import refine

SCENES = ("figure-eight", "cross-wind", "helix", "loop")
STRATEGIES = ("straight", "straight + restarts", "drawn", "drawn + restarts", "coarse-to-fine")


def _drawn_index(scene) -> int:
    return next(
        i
        for i, e in enumerate(scene._entries)
        if e.kind == "spline_flow" and "from_target" in e.spec["spline"]
    )


def _with_flow(scene, i, flow):
    fields = list(scene.field.fields)
    fields[i] = flow
    return eqx.tree_at(lambda f: f.fields, scene.field, tuple(fields))


def _straight(flow: flowjax.SplineFlow) -> flowjax.SplineFlow:
    cp = np.asarray(flow.spline.control_points)
    n = cp.shape[0]
    line = cp[0] + np.linspace(0.0, 1.0, n)[:, None] * (cp[-1] - cp[0])
    spline = flowjax.BSpline(jnp.asarray(line, cp.dtype), clamped=True)
    return eqx.tree_at(lambda f: f.spline, flow, spline)


def _coarse(flow: flowjax.SplineFlow, path, duration, seeds) -> flowjax.SplineFlow:
    n = max(4, (flow.spline.num_control_points + 3) // 2)
    return flowjax.SplineFlow.from_path(
        path, duration, seeds=seeds, control_points=n, radius=float(flow.radius)
    )


def _refined(flow: flowjax.SplineFlow) -> flowjax.SplineFlow:
    cp = np.asarray(flow.spline.control_points)
    strength = np.broadcast_to(np.asarray(flow.strength), (cp.shape[0],))[:, None]
    knots, values = refine(np.asarray(flow.spline.knots), np.concatenate([cp, strength], 1))
    dtype = flow.spline.knots.dtype
    spline = flowjax.BSpline(jnp.asarray(values[:, :3], dtype), jnp.asarray(knots, dtype))
    return flowjax.SplineFlow(
        spline,
        strength=jnp.asarray(values[:, 3], dtype),
        radius=flow.radius,
        axial_extent=flow.axial_extent,
        order=flow.order,
        profile=flow.profile,
    )


def run(name: str, strategy: str, max_steps: int | None):
    scene = flowjax.load_scene(flowjax.example_scene(name))
    kw = scene.fit_arguments()
    kw.pop("checkpoint_every", None)
    if max_steps is not None:
        kw["max_steps"] = max_steps
    i = _drawn_index(scene)
    flow = scene.field.fields[i]
    curve = []
    start = time.perf_counter()

    def record(s):
        curve.append((time.perf_counter() - start, s.loss))

    field = scene.field
    if strategy.startswith("straight"):
        field = _with_flow(scene, i, _straight(flow))
    if strategy.endswith("+ restarts"):
        kw["restarts"] = 3
    elif strategy == "coarse-to-fine":
        drawn_from = scene._entries[i].spec["spline"]["from_target"]
        tgt = next(t for t in scene.targets if t.name == drawn_from)
        duration = scene.n_steps * scene.dt
        coarse = _coarse(flow, np.asarray(tgt.path), duration, np.asarray(tgt.seeds))
        first = flowjax.fit(
            _with_flow(scene, i, coarse),
            scene.targets,
            callback=record,
            **{**kw, "max_steps": max(1, kw["max_steps"] // 3)},
        )
        steps = first.iterations
        if first.success:
            sol = first
        else:
            field = _with_flow(scene, i, _refined(first.field.fields[i]))
            offset = curve[-1][0] if curve else 0.0
            begin = time.perf_counter()

            def record2(s):
                curve.append((offset + time.perf_counter() - begin, s.loss))

            sol = flowjax.fit(field, scene.targets, callback=record2, **kw)
            steps += sol.iterations
        wall = time.perf_counter() - start
        return sol, steps, wall, curve
    sol = flowjax.fit(field, scene.targets, callback=record, **kw)
    return sol, sol.iterations, time.perf_counter() - start, curve


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/design_strategies")
    parser.add_argument("--scenes", nargs="*", default=list(SCENES))
    parser.add_argument("--max-steps", type=int, default=None)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    head = f"{'scene':14s} {'strategy':18s} {'rel. rms':>9s} {'result':20s} {'steps':>5s}"
    print(f"{head} {'wall':>7s}")
    for name in args.scenes:
        # Compile the scene's solver step first, so every strategy below is timed warm
        # (coarse to fine still compiles its two other shapes inside its own time).
        run(name, "drawn", 1)
        for strategy in STRATEGIES:
            sol, steps, wall, curve = run(name, strategy, args.max_steps)
            results[name, strategy] = curve
            print(
                f"{name:14s} {strategy:18s} {100 * sol.relative_rms_error:8.2f}% "
                f"{sol.result:20s} {steps:5d} {wall:6.1f}s",
                flush=True,
            )
    fig, axes = plt.subplots(1, len(args.scenes), figsize=(4.2 * len(args.scenes), 3.6))
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, args.scenes):
        for strategy in STRATEGIES:
            curve = np.asarray(results[name, strategy]).reshape(-1, 2)
            ax.semilogy(curve[:, 0], curve[:, 1], marker=".", label=strategy)
        ax.set_title(name)
        ax.set_xlabel("wall time (s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("loss")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path = out / "design_strategies.png"
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
