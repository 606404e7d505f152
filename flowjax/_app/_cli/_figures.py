"""`flowjax figures`: write the thesis figures."""

import argparse
import time

from ._common import EXIT_INVALID, EXIT_OK, _error, _prepare_out


def _cmd_figures(args: argparse.Namespace) -> int:
    try:
        from ..._viz._figures import make_thesis_figures
    except ImportError as e:
        _error(f"the thesis figures are not available in this installation: {e}")
        return EXIT_INVALID
    out = _prepare_out(args.out)
    if out is None:
        return EXIT_INVALID
    start = time.perf_counter()
    paths = make_thesis_figures(out)
    seconds = time.perf_counter() - start
    print(f"flowjax figures: wrote {len(paths)} figures to {out} in {seconds:.1f} s")
    for p in paths:
        print(f"  {p}")
    return EXIT_OK
