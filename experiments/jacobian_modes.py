"""Benchmark: a least-squares fit's step with each Jacobian mode, on problems of three shapes.

`flowjax.fit(..., jacobian=...)` forms the Jacobian by forward mode (`fwd`, a column per
parameter), reverse mode (`bwd`, a row per residual) or not at all (`matrix-free`:
conjugate gradients on the normal equations, Jacobian-vector products only);
`jacobian="auto"` chooses with `flowjax.choose_jacobian`. Each problem is `splines` loops
side by side, each a spline flow drawn `from_path` with `control_points`, followed by
`particles` particles (a time-free path target) or one particle at six keyframes (a
timed target), so that parameters outnumber residuals. Per problem and mode: the first
fit of one step (compilation included), the median time of a step after it, and the loss
after three steps against the start; and the mode `auto` picks.

    python experiments/jacobian_modes.py [--json out/jacobian_modes.json] [--quick]
"""

import argparse
import json
import os
import time

import numpy as np

import flowjax

PROBLEMS = [
    # (name, splines, particles, control points, keyframes, modes)
    ("demo-like", 1, 8, 14, False, ("fwd", "bwd", "matrix-free")),
    ("three loops, 16 particles each", 3, 16, 14, False, ("fwd", "matrix-free")),
    ("four loops, keyframed", 4, 1, 24, True, ("fwd", "bwd", "matrix-free")),
]
QUICK = [("quick", 1, 2, 6, True, ("fwd", "bwd"))]


def problem(splines: int, particles: int, control_points: int, keyframes: bool):
    rng = np.random.default_rng(0)
    flows, targets = [], []
    for j in range(splines):
        s = np.linspace(0, 1, 60)
        a = -np.pi / 2 + 2 * np.pi * s
        loop = np.stack([2 + 0.8 * np.cos(a), 3.0 * j + 0.5 * s, 0.8 + 0.8 * np.sin(a)], 1)
        lead = np.stack([np.linspace(0, 2, 11)[:-1], np.full(10, 3.0 * j), np.zeros(10)], 1)
        path = np.concatenate([lead, loop])
        seeds = path[0] + 0.05 * np.c_[np.zeros(particles), rng.normal(size=(particles, 2))]
        flows.append(
            flowjax.SplineFlow.from_path(
                path, duration=3.0, seeds=seeds, control_points=control_points
            )
        )
        if keyframes:
            keys = np.linspace(5, len(path) - 1, 6).astype(int)
            times = np.linspace(0.5, 3.0, 6)
            targets.append(flowjax.PathTarget(path[keys], seeds, times=times, name=f"p{j}"))
        else:
            targets.append(flowjax.PathTarget(path, seeds, name=f"p{j}"))
    return flowjax.Superposition(flows), targets


def measure(field, targets, jacobian: str, steps: int) -> dict:
    kw = dict(
        params=lambda f: tuple(x for g in f.fields for x in (g.spline.control_points, g.strength)),
        dt=1 / 30,
        n_steps=90,
        jacobian=jacobian,
        stop_when_reached=False,
    )
    start = time.perf_counter()
    flowjax.fit(field, targets, max_steps=1, **kw)
    first = time.perf_counter() - start
    ticks: list[float] = []
    sol = flowjax.fit(
        field,
        targets,
        max_steps=steps,
        callback=lambda s: ticks.append(time.perf_counter()),
        **kw,
    )
    return {
        "jacobian": sol.jacobian,
        "first_seconds": first,
        "step_seconds": float(np.median(np.diff(ticks))) if len(ticks) > 1 else None,
        "loss_ratio": float(sol.loss_history[-1] / sol.loss_history[0]),
        "steps": sol.iterations,
        "num_parameters": sol.num_parameters,
        "num_residuals": sol.num_residuals,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None)
    ap.add_argument("--quick", action="store_true", help="one small problem (a smoke test)")
    args = ap.parse_args()
    rows = []
    for name, splines, particles, cps, keyframes, modes in QUICK if args.quick else PROBLEMS:
        field, targets = problem(splines, particles, cps, keyframes)
        for mode in modes:
            r = {"problem": name, **measure(field, targets, mode, 3)}
            r["auto"] = flowjax.choose_jacobian(r["num_parameters"], r["num_residuals"])
            rows.append(r)
            step = "-" if r["step_seconds"] is None else f"{r['step_seconds']:.3g} s"
            print(
                f"{name}: {r['num_parameters']} parameters, {r['num_residuals']} residuals, "
                f"{mode}: first {r['first_seconds']:.1f} s, step {step}, loss x "
                f"{r['loss_ratio']:.3g} after {r['steps']} steps (auto: {r['auto']})",
                flush=True,
            )
    print(f"load average {os.getloadavg()}")
    if args.json:
        from flowjax._files._atomic import atomic_write_bytes

        atomic_write_bytes(args.json, json.dumps(rows, indent=2).encode())


if __name__ == "__main__":
    main()
