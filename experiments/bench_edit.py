"""Benchmark: how fast the editor answers a drag (`flowjax edit`, docs/editor.md).

Drags a control point of the hose example's spline flow in a running editor (a viser
server on 127.0.0.1, no browser attached) with 10,000 live particles in the preview, and
prints the time from a drag event to the updated traces, arrow grid, target paths and
particles, against re-simulating the preview from scratch. The goal is 100 ms on a
2-core CPU.

Run: `python experiments/bench_edit.py [--quick]` (also `flowjax bench edit` where the
bench command is available). Not a test; takes about a minute (compilation included).
"""

import argparse

from flowjax._app._bench import _edit


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2,000 particles, fewer drags")
    args = parser.parse_args(argv)
    rows = _edit.run(quick=args.quick)
    for r in rows:
        ratio = f", {r['ratio']:.1f}x faster than {r['baseline']}" if r["ratio"] else ""
        base = f" (baseline {r['baseline_value']:.0f} {r['unit']})" if r["baseline_value"] else ""
        met = {True: "met", False: "NOT met", None: ""}[r["met"]]
        print(f"{r['name']}: {r['value']:.1f} {r['unit']}{base}{ratio}")
        print(f"  goal {r['goal']}: {met}; {r['notes']}")
    return rows


if __name__ == "__main__":
    main()
