"""Benchmark: the built-in hose/loop/bucket fit against its goals and against baselines.

Goal (issue: inverse design): relative rms error of the particles to the loop at most 2% of
the loop's diameter, with a fit wall time of at most 30 s on a 2-core CPU. The same fit is
run with other solvers and Jacobian strategies in the same process, and each is reported
as a ratio to the default (Levenberg-Marquardt, forward-mode Jacobian).

    python experiments/bench_inverse_design.py [--json out/bench_inverse_design.json]
"""

import argparse
import json
import os
import platform
import time

import jax

import flowjax

RUNS = [
    ("levenberg-marquardt", "fwd", "default: dense forward-mode Jacobian"),
    ("levenberg-marquardt", "matrix-free", "Jacobian-vector products only (CG)"),
    ("bfgs", "auto", "quasi-Newton on the summed loss (reverse mode)"),
]


def run(solver: str, jacobian: str, max_steps: int) -> dict:
    scene = flowjax.load_scene(flowjax.example_scene())
    kw = scene.fit_arguments()
    kw.update(solver=solver, jacobian=jacobian, max_steps=max_steps)
    kw.pop("checkpoint_every", None)
    start = time.perf_counter()
    sol = flowjax.fit(scene.field, scene.targets, **kw)
    wall = time.perf_counter() - start
    loop = next(t for t in sol.targets if t.name == "loop")
    return {
        "solver": solver,
        "jacobian": jacobian,
        "result": sol.result,
        "iterations": sol.iterations,
        "wall_seconds": wall,
        "loop_relative_rms_error": loop.relative_rms_error,
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default="out/bench_inverse_design.json")
    parser.add_argument("--max-steps", type=int, default=30)
    args = parser.parse_args(argv)
    rows = []
    for solver, jacobian, what in RUNS:
        row = run(solver, jacobian, args.max_steps)
        row["what"] = what
        rows.append(row)
    base = rows[0]["wall_seconds"]
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} on {jax.default_backend()}"
    )
    print(
        f"{'solver':22s} {'jacobian':12s} {'result':20s} {'steps':>5s} {'wall s':>8s} "
        f"{'ratio':>6s} {'loop err':>9s}"
    )
    for r in rows:
        r["ratio_to_default"] = r["wall_seconds"] / base
        print(
            f"{r['solver']:22s} {r['jacobian']:12s} {r['result']:20s} {r['iterations']:5d} "
            f"{r['wall_seconds']:8.1f} {r['ratio_to_default']:6.2f} "
            f"{100 * r['loop_relative_rms_error']:8.2f}%"
        )
    d = rows[0]
    print(
        f"goal: loop error {100 * d['loop_relative_rms_error']:.2f}% of the loop's diameter "
        f"(goal 2%), fit {d['wall_seconds']:.1f} s (goal 30 s, ratio "
        f"{d['wall_seconds'] / 30.0:.2f})"
    )
    report = {"rows": rows, "goal_error": 0.02, "goal_seconds": 30.0}
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(report, f, indent=2)
    return report


if __name__ == "__main__":
    main()
