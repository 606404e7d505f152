"""Benchmark: the preview renderer (particle splats and mesh rasterization) in frames/s.

Splatting 100k particles into a 640x360 image with depth and alpha, weighted
(order-independent) and depth-tested compositing, against a NumPy implementation of the
same algorithm run in the same process (the two are checked to agree); and a
5120-face sphere rasterized with a z-buffer. Prints one line per row of the `render`
bench suite (`flowjax/_app/_bench/_render.py`).

Run: `python experiments/bench_render.py [--quick]`. Not a test; about a minute on a laptop.
"""

import argparse

from flowjax._app._bench._render import run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="20k particles, fewer repeats")
    args = parser.parse_args()
    for row in run(quick=args.quick):
        ratio = (
            ""
            if row["ratio"] is None
            else f"  ({row['ratio']:.1f}x {row['baseline']}: "
            f"{row['baseline_value']:.2f} {row['unit']})"
        )
        met = (
            ""
            if row["met"] is None
            else f"  goal {row['goal']}: {'met' if row['met'] else 'NOT met'}"
        )
        print(f"{row['name']}: {row['value']:.2f} {row['unit']}{ratio}{met}  [{row['notes']}]")


if __name__ == "__main__":
    main()
