"""`flowjax check`: validate a scene file and list every problem in it."""

import argparse

from ._common import EXIT_INVALID, EXIT_OK, _load


def _fit_problems(scene) -> list[str]:
    label = str(scene.path)
    out = []
    if not scene.fit.parameters:
        out.append(
            f"{label}:primitives: nothing to fit: no primitive has a `fit` list (for example "
            '`fit = ["control_points", "strength"]`)'
        )
    if not scene.targets:
        out.append(f"{label}:targets: nothing to fit to: the scene has no [[targets]]")
    return out


def _cmd_check(args: argparse.Namespace) -> int:
    from .._scene import SceneError

    try:
        scene = _load(args.scene, build=False)  # reads and checks; simulates nothing
    except SceneError as e:
        print(str(e))
        return EXIT_INVALID
    parts = ", ".join(f"{n} ({k})" for n, k in zip(scene.primitives, scene.kinds))
    fitted = ", ".join(f"{a}.{b}" for a, b in scene.fit.parameters) or "nothing"
    print(f"{args.scene}: OK")
    print(f"  primitives: {parts}")
    print(f"  targets: {', '.join(t.name for t in scene.targets) or 'none'}")
    print(f"  fits: {fitted}")
    print(f"  frames: {scene.n_steps} at dt = {scene.dt:g} s from t0 = {scene.t0:g} s")
    for line in scene.choices:
        print(f"  chose: {line}" if not line.startswith(" ") else f"  {line}")
    return EXIT_OK
