"""The flow-field figures of Gates (1994), chapter 4, redrawn with flowjax.

Figures 4.1-4.3 (point source, point sink, line vortex) and 4.6-4.8 (one spline flow
primitive from two views, and two spline flow primitives superposed), as PNG slices of
the speed with streamlines and vector arrows (section 5.1.2). The drawing itself lives in
the package (`flowjax._viz._figures.make_thesis_figures`, also run by `flowjax figures`),
so this script is only a command line around it.

    python experiments/thesis_figures.py --out out/thesis_figures
"""

import argparse
import pathlib
import time

from flowjax._viz._figures import make_thesis_figures


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path("out/thesis_figures"),
        help="output directory (default: out/thesis_figures)",
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    paths = make_thesis_figures(args.out)
    print(f"wrote {len(paths)} figures to {args.out} in {time.perf_counter() - start:.1f} s:")
    for p in paths:
        print(f"  {p}")


if __name__ == "__main__":
    main()
