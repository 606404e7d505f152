"""`flowjax demo`: fit the built-in hose/loop/bucket example and write its pictures."""

import argparse

from ._common import EXIT_INVALID, EXIT_OK, EXIT_USAGE, _bad_max_steps, _error, _load, _prepare_out
from ._fit import run_fit


def _cmd_demo(args: argparse.Namespace) -> int:
    from .._scene import example_description, example_names, example_scene

    if args.list:
        names = example_names()
        width = max(len(n) for n in names)
        for n in names:
            print(f"{n:<{width}}  {example_description(n)}")
        return EXIT_OK
    if args.name not in example_names():
        _error(f"no demo {args.name!r}; choose one of {', '.join(example_names())} (--list)")
        return EXIT_USAGE
    if _bad_max_steps(args):
        return EXIT_USAGE
    scene = _load(str(example_scene(args.name)))
    out = _prepare_out(args.out or ("out/demo" if args.name == "hose" else f"out/{args.name}"))
    if out is None:
        return EXIT_INVALID
    print(f"flowjax demo: fitting {scene.path.name}: {scene.description}")
    return run_fit(
        scene,
        out,
        resume=args.resume,
        max_steps=args.max_steps,
        solver=None,
        plots=True,
        demo=args.name,
        force=args.force,
    )
