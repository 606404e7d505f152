"""`flowjax edit`: open a scene in the interactive browser editor."""

import argparse
import sys

from ._common import EXIT_INVALID, EXIT_OK, EXIT_USAGE, _error, _scene_or_exit


def _cmd_edit(args: argparse.Namespace) -> int:
    scene, code = _scene_or_exit(args.scene)
    if scene is None:
        return code
    if args.port < 0 or args.port > 65535:
        _error(f"--port must be in 0..65535, got {args.port}")
        return EXIT_USAGE
    if args.capacity < 1:
        _error(f"--capacity must be >= 1, got {args.capacity}")
        return EXIT_USAGE
    if args.no_token and args.host not in ("127.0.0.1", "localhost", "::1"):
        print(
            f"flowjax edit: warning: --no-token with --host {args.host}: anyone who can reach "
            "this machine's port can edit and save the scene",
            file=sys.stderr,
        )
    try:
        from .._edit import Editor
    except ImportError as e:
        _error(f"the editor needs viser: pip install 'flowjax-design[edit]' ({e})")
        return EXIT_INVALID
    try:
        editor = Editor(
            args.scene,
            host=args.host,
            port=args.port,
            save_to=args.save_to,
            capacity=args.capacity,
            token=not args.no_token,
        )
    except OSError as e:
        _error(f"cannot serve the editor on {args.host}:{args.port}: {e}")
        return EXIT_INVALID
    try:
        print(f"flowjax edit: {args.scene} at {editor.url}", flush=True)
        print("  press Ctrl-C to stop (Save writes the scene file)", flush=True)
        editor.wait()
    except KeyboardInterrupt:  # Ctrl-C is how the editor is meant to stop
        pass
    finally:
        editor.stop()
    if editor.model.dirty:
        print(f"flowjax edit: stopped with unsaved edits ({args.scene} is unchanged)")
    return EXIT_OK
