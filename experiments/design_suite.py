"""Write flowjax's design suite: the inverse-design scenes that ship with flowjax.

Each scene is what an animator would draw (a path, a region to reach or avoid) and a
naive start (a spline drawn `from_target`, or a straight spline), never a hand-tuned one.
`flowjax demo --list` lists them, `flowjax demo NAME` fits one, and
`flowjax bench --suite design` fits them all and prints the table.

    python experiments/design_suite.py          # rewrite flowjax/_app/_scene/examples/*.toml
    python experiments/design_suite.py --check  # exit 1 if a shipped file differs

The paths are computed here (NumPy) and stored in the files as polylines, rounded to
1e-4, so the files read on their own.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

EXAMPLES = Path(__file__).resolve().parent.parent / "flowjax" / "_app" / "_scene" / "examples"
FPS = 30.0
FRAMES = 100
DURATION = FRAMES / FPS


def _points(p: np.ndarray) -> list:
    return [[round(float(v), 4) + 0.0 for v in row] for row in np.asarray(p)]


def _disc_seeds(center, normal, radius=0.05, count=8, seed=1994) -> dict:
    return {
        "kind": "disc",
        "center": [float(v) for v in center],
        "normal": [round(float(v), 4) for v in normal],
        "radius": radius,
        "count": count,
        "seed": seed,
    }


def _header(name: str, title: str, lines: list[str]) -> str:
    body = "\n".join(f"# {line}" if line else "#" for line in lines)
    return (
        f"# {title}\n#\n{body}\n#\n"
        f"# Part of flowjax's design suite (written by experiments/design_suite.py): run it with\n"
        f"# `flowjax demo {name}`, or `flowjax fit <this file> --out out/{name}`.\n\n"
    )


def _base(name: str, description: str, max_steps: int = 100) -> dict:
    return {
        "schema_version": 1,
        "name": name,
        "description": description,
        "time": {"t0": 0.0, "fps": FPS, "n_steps": FRAMES},
        "solver": {"name": "levenberg-marquardt", "max_steps": max_steps, "tolerance": 0.02},
        "output": {"render": ["trajectories"], "view": "3d"},
    }


def _drawn_flow(name: str, target: str, fit=("control_points", "strength"), **extra) -> dict:
    return {
        "name": name,
        "kind": "spline_flow",
        **extra,
        "fit": list(fit),
        "spline": {"from_target": target},
    }


def _path_target(name: str, path: np.ndarray, seeds: dict, **extra) -> dict:
    return {"kind": "path", "name": name, **extra, "path": _points(path), "seeds": seeds}


def _direction(path: np.ndarray) -> np.ndarray:
    d = path[1] - path[0]
    return d / np.linalg.norm(d)


def _lead_in(start, direction, length, n) -> np.ndarray:
    s = np.linspace(0.0, length, n)[:, None]
    return np.asarray(start, float) + s * np.asarray(direction, float)


def _join(*parts: np.ndarray) -> np.ndarray:
    out = [parts[0]]
    for p in parts[1:]:
        out.append(p[1:] if np.allclose(p[0], out[-1][-1]) else p)
    return np.concatenate(out)


# -- the scenes ------------------------------------------------------------------------------


def loop_path(climb: float = 0.5, radius: float = 0.8) -> np.ndarray:
    """The hose's drawn path: lead-in, a loop that climbs `climb` along y, a tail down."""
    lead = _lead_in([0, 0, 0], [1, 0, 0], 2.0, 11)
    s = np.linspace(0.0, 1.0, 60)
    a = -np.pi / 2 + 2 * np.pi * s
    loop = np.stack([2 + radius * np.cos(a), climb * s, radius + radius * np.sin(a)], axis=1)
    tail = _lead_in([2, climb, 0], np.array([1.6, 0, -0.8]) / np.hypot(1.6, 0.8), 1.7889, 9)
    return _join(lead, loop, tail)


def scene_loop() -> tuple[str, dict]:
    path = loop_path()
    doc = _base("loop", "The hose's loop, drawn and nothing else: the spline starts on the path.")
    doc["primitives"] = [_drawn_flow("hose", "loop")]
    doc["targets"] = [_path_target("loop", path, _disc_seeds([0, 0, 0], [1, 0, 0]), size=1.6)]
    return _header(
        "loop",
        "A loop.",
        [
            "The hose's loop (see hose.toml) with no hand-placed spline: the spline flow is",
            'drawn `from_target = "loop"`, so flowjax fits the control points to the path and',
            "chooses strength and radius from its length and the seeds.",
        ],
    ), doc


def scene_figure_eight() -> tuple[str, dict]:
    t = np.linspace(0.0, 2 * np.pi, 90)
    r = 1.2
    path = np.stack([r * np.sin(t), r * np.sin(t) * np.cos(t), 0.6 * t / (2 * np.pi)], axis=1)
    doc = _base("figure-eight", "A figure-eight that climbs so it never crosses itself.")
    doc["primitives"] = [_drawn_flow("stream", "eight")]
    seeds = _disc_seeds([0, 0, 0], _direction(path))
    doc["targets"] = [_path_target("eight", path, seeds)]
    return _header(
        "figure-eight",
        "A figure-eight.",
        [
            "Two lobes of a lemniscate (x = 1.2 sin t, y = 1.2 sin t cos t), rising 0.6 in z",
            "over one circuit, so the path never meets itself.",
        ],
    ), doc


def scene_s_curve() -> tuple[str, dict]:
    s = np.linspace(0.0, 1.0, 60)
    path = np.stack([4.0 * s, 0.8 * np.sin(2 * np.pi * s), 0.0 * s], axis=1)
    doc = _base("s-curve", "An S-curve in the ground plane.")
    doc["primitives"] = [_drawn_flow("stream", "s")]
    doc["targets"] = [_path_target("s", path, _disc_seeds([0, 0, 0], _direction(path)))]
    return _header("s-curve", "An S-curve.", ["y = 0.8 sin(2 pi x / 4) for x from 0 to 4."]), doc


def scene_helix() -> tuple[str, dict]:
    t = np.linspace(0.0, 4 * np.pi, 100)
    path = np.stack([0.7 * np.sin(t), 0.7 - 0.7 * np.cos(t), 0.8 * t / (2 * np.pi)], axis=1)
    doc = _base("helix", "Two turns of a helix, climbing.")
    doc["primitives"] = [_drawn_flow("stream", "helix")]
    doc["targets"] = [_path_target("helix", path, _disc_seeds([0, 0, 0], _direction(path)))]
    return _header(
        "helix",
        "A helix.",
        [
            "Two turns of radius 0.7 about the axis x = 0, y = 0.7, rising 0.8 per turn.",
        ],
    ), doc


def scene_detour() -> tuple[str, dict]:
    doc = _base("detour", "Around a sphere and into a box (reach and avoid), from a straight hose.")
    cp = _points(_lead_in([0, 0, 0], [1, 0, 0], 3.0, 6))
    doc["primitives"] = [
        {
            "name": "hose",
            "kind": "spline_flow",
            "strength": 1.0,
            "radius": 0.3,
            "fit": ["control_points", "strength"],
            "spline": {"control_points": cp, "clamped": True},
        }
    ]
    seeds = _disc_seeds([0, 0, 0], [1, 0, 0])
    doc["targets"] = [
        {
            "kind": "reach",
            "name": "box",
            "region": {"kind": "box", "lower": [2.7, -0.3, -0.3], "upper": [3.3, 0.3, 0.3]},
            "seeds": seeds,
        },
        {
            "kind": "avoid",
            "name": "sphere",
            "region": {"kind": "sphere", "center": [1.5, 0.0, 0.0], "radius": 0.4},
            "margin": 0.05,
            "seeds": seeds,
        },
    ]
    return _header(
        "detour",
        "A detour.",
        [
            "A straight hose along +x runs through a sphere (centre (1.5, 0, 0), radius 0.4);",
            "the particles must go around it and end in the box at x = 3.",
        ],
    ), doc


def scene_two_hoses() -> tuple[str, dict]:
    s = np.linspace(0.0, 1.0, 40)[:, None]
    meet = np.array([2.5, 0.0, 0.4])
    a = np.array([0.0, -1.0, 0.0])
    b = np.array([0.0, 1.0, 0.0])
    bend = np.array([1.2, 0.0, 0.0])

    def arc(start):
        c = start + bend + np.array([0.0, 0.0, 0.6])
        return (1 - s) ** 2 * start + 2 * s * (1 - s) * c + s**2 * meet

    pa, pb = arc(a), arc(b)
    doc = _base("two-hoses", "Two hoses whose streams meet at one point.")
    doc["primitives"] = [_drawn_flow("left", "left"), _drawn_flow("right", "right")]
    doc["targets"] = [
        _path_target("left", pa, _disc_seeds(a, _direction(pa), seed=1)),
        _path_target("right", pb, _disc_seeds(b, _direction(pb), seed=2)),
    ]
    return _header(
        "two-hoses",
        "Two hoses that meet.",
        [
            "Two arcs from (0, -1, 0) and (0, 1, 0) meet at (2.5, 0, 0.4); each hose's flow",
            "also reaches the other's particles where they meet, and the fit must allow for it.",
        ],
    ), doc


def scene_cross_wind() -> tuple[str, dict]:
    path = loop_path(climb=0.5, radius=0.6)
    doc = _base("cross-wind", "A loop under a fixed cross wind of 0.3 along +y.")
    doc["primitives"] = [
        {"name": "wind", "kind": "uniform", "velocity": [0.0, 0.3, 0.0]},
        _drawn_flow("hose", "loop", fit=("control_points", "strength", "radius")),
    ]
    doc["targets"] = [_path_target("loop", path, _disc_seeds([0, 0, 0], [1, 0, 0]))]
    return _header(
        "cross-wind",
        "A loop in the wind.",
        [
            "A loop of radius 0.6 under a uniform wind of 0.3 along +y that is part of the scene",
            "and not fitted: the hose must be bent against it.",
        ],
    ), doc


def scene_keyframed() -> tuple[str, dict]:
    times = np.array([0.0, 0.8, 1.6, 2.4, 3.2])
    keys = np.array(
        [[0.0, 0.0, 0.0], [1.0, 0.3, 0.4], [2.0, 0.0, 0.9], [3.0, -0.4, 0.6], [3.8, -0.4, 0.0]]
    )
    doc = _base("keyframed", "Be at each of five points at its time.")
    doc["primitives"] = [_drawn_flow("stream", "keys", control_points=None)]
    doc["primitives"][0]["spline"]["control_points"] = 6
    doc["targets"] = [
        _path_target(
            "keys", keys, _disc_seeds([0, 0, 0], _direction(keys), radius=0.03), times=times
        )
    ]
    return _header(
        "keyframed",
        "Keyframed targets.",
        [
            "Five keys (points with times): the particles must be at each point at its time,",
            "not merely somewhere on the path.",
        ],
    ), doc


def scene_bucket_stream() -> tuple[str, dict]:
    s = np.linspace(0.0, 1.0, 50)
    path = np.stack([3.0 * s, 0.0 * s, 1.2 * np.sin(np.pi * s) * (1 - 0.3 * s) - 1.0 * s], axis=1)
    doc = _base("bucket-stream", "A stream from an emitter arcs over into a bucket.")
    doc["output"] = {"render": ["trajectories", "frames"], "view": "3d"}
    doc["primitives"] = [_drawn_flow("hose", "arc")]
    seeds = _disc_seeds([0, 0, 0], _direction(path))
    doc["targets"] = [
        _path_target("arc", path, seeds),
        {
            "kind": "reach",
            "name": "bucket",
            "region": {"kind": "box", "lower": [2.7, -0.3, -1.4], "upper": [3.3, 0.3, -0.8]},
            "seeds": seeds,
        },
    ]
    doc["emitters"] = [
        {
            "kind": "disc",
            "name": "nozzle",
            "center": [0.0, 0.0, 0.0],
            "normal": [round(float(v), 4) for v in _direction(path)],
            "radius": 0.05,
            "rate": 120.0,
            "lifetime": 3.0,
        }
    ]
    return _header(
        "bucket-stream",
        "An emitter stream into a bucket.",
        [
            "An arc over a wall into a bucket below the nozzle; a disc emitter makes the",
            "stream that `flowjax render` draws, and the fit's seeds come from the same disc.",
        ],
    ), doc


PLUME_RUN = "plume.npz"


def write_plume_run(path, n: int = 16, spin_up: float = 7.0, every: int = 5) -> bool:
    """Run the plume scene's smoke (flowjax's grid solver) and store its flow at `path`.

    A hot, smoky sphere (radius 0.12) near the floor of a closed unit box (free-slip
    walls) on `n`^3 cells, the set-up of experiments/smoke_plume.py with a weaker
    Boussinesq lift (alpha 0.01, beta 0.03), so the column rises at about 0.35-0.4 at
    mid height, the order of the hose's 0.24. The run starts at rest and is stepped at
    1/30 s for `spin_up` seconds, until the column has reached the lid, then for the
    scene's 100 frames; every `every`-th of those is stored (21 frames at 1/6 s,
    interpolated cubically in time), their times shifted to start at 0, with
    `outside = "clamp"`. Written only if the stored arrays differ (the run is
    deterministic); returns whether it wrote.
    """
    import jax.numpy as jnp

    import flowjax

    grid = flowjax.MACGrid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], (n, n, n))
    sim = flowjax.Simulation(
        grid,
        flowjax.Boundary.closed(3, "free-slip"),
        sources=flowjax.SmokeSource(
            flowjax.Sphere(jnp.array([0.5, 0.5, 0.15]), 0.12), density=2.0, temperature=4.0
        ),
        buoyancy=flowjax.Buoyancy(alpha=0.01, beta=0.03, ambient=0.0),
        advection="maccormack",
        cfl="substep",
        max_substeps=4,
    )
    first = int(round(spin_up * FPS))
    record = flowjax.simulate(
        sim, sim.init(), n_steps=first + FRAMES, dt=1.0 / FPS, checkpoint=False
    )
    keep = np.arange(first, first + FRAMES + 1, every)
    faces = tuple(np.asarray(v)[keep] for v in record.velocity)
    times = ((keep - first) / FPS).astype(faces[0].dtype)
    field = flowjax.SimulatedField.from_staggered(
        grid.lower, grid.upper, times, faces, outside="clamp", time_interpolation="cubic"
    )
    path = Path(path)
    if path.exists():
        old = flowjax.load_simulation(path)
        same = old.cells == field.cells and old.time_interpolation == field.time_interpolation
        same = same and old.outside == field.outside and np.array_equal(old.times, times)
        if same and all(np.array_equal(a, b) for a, b in zip(old.components, faces)):
            return False
    flowjax.save_simulation(path, field)
    return True


def scene_plume() -> tuple[str, dict]:
    s = np.linspace(0.0, 1.0, 41)
    path = np.stack([0.1 + 0.8 * s, 0.5 + 0.0 * s, 0.5 + 0.0 * s], axis=1)
    doc = _base("plume", "A path through a simulated smoke plume's field.", max_steps=60)
    doc["primitives"] = [
        {"name": "smoke", "kind": "simulated", "file": PLUME_RUN},
        _drawn_flow("hose", "crossing", control_points=None),
    ]
    doc["primitives"][1]["spline"]["control_points"] = 6
    seeds = _disc_seeds(path[0], _direction(path), radius=0.025)
    doc["targets"] = [_path_target("crossing", path, seeds)]
    return _header(
        "plume",
        "Across a smoke plume.",
        [
            "A straight path across the unit box at mid height, through the rising column of a",
            "buoyant smoke plume simulated by flowjax's grid solver (plume.npz, 16^3 cells,",
            "written by experiments/design_suite.py) and kept fixed: the plume lifts the",
            "particles as they cross it, and the hose must be bent to carry them straight.",
        ],
    ), doc


SCENES = {
    "loop": scene_loop,
    "figure-eight": scene_figure_eight,
    "s-curve": scene_s_curve,
    "helix": scene_helix,
    "detour": scene_detour,
    "two-hoses": scene_two_hoses,
    "cross-wind": scene_cross_wind,
    "keyframed": scene_keyframed,
    "bucket-stream": scene_bucket_stream,
    "plume": scene_plume,
}


def render(name: str) -> str:
    from flowjax._app._scene._toml import dumps

    header, doc = SCENES[name]()
    for p in doc.get("primitives", []):
        for k in [k for k, v in p.items() if v is None]:
            del p[k]
    return header + dumps(doc)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    parser.add_argument("names", nargs="*", help="only these scenes")
    args = parser.parse_args(argv)
    stale = []
    names = args.names or list(SCENES)
    if "plume" in names:
        run = EXAMPLES / PLUME_RUN
        if args.check:
            # The run is checked for presence only: re-simulating it takes half a minute.
            if not run.exists():
                stale.append(run)
        elif write_plume_run(run):
            print(f"wrote {run}")
    for name in names:
        text = render(name)
        path = EXAMPLES / f"{name}.toml"
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(path)
        else:
            path.write_text(text)
            print(f"wrote {path}")
    for path in stale:
        print(f"stale: {path} (run python experiments/design_suite.py)", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
