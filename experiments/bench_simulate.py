"""Print the `simulate` benchmark suite: flowjax's grid solver against jax-cfd 0.2.1.

The decaying Taylor-Green vortex on a periodic 128^2 and 256^2 grid: the time per step
of each code at its own default step (different accuracy), and the goal's comparison,
the wall time to t = 1 at matched error (jax-cfd at its stable step, flowjax at the
fewest steps whose error is at most jax-cfd's). Then one step of the 3D buoyant smoke
plume at 64^3 against the goal of 100 ms (MacCormack, and semi-Lagrangian for
comparison). jax-cfd is installed on first run into a cache folder (`pip install
--no-deps --target ...`), never into the environment. See `flowjax/_app/_bench/_simulate.py`.

    python experiments/bench_simulate.py            # full sizes
    python experiments/bench_simulate.py --quick    # 64^2, 128^2 and 32^3
"""

import argparse

from flowjax._app._bench import _simulate


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    rows = _simulate.run(quick=args.quick)
    for r in rows:
        base = ""
        if r["baseline_value"] is not None:
            ratio = "-" if r["ratio"] is None else f"{r['ratio']:.2f}"
            base = f"  {r['baseline']}: {r['baseline_value']:.3g} {r['unit']}, ratio {ratio}"
        goal = f"  goal {r['goal']}: {'met' if r['met'] else 'not met'}" if r["goal"] else ""
        print(f"{r['name']:18s} {r['value']:8.3g} {r['unit']}{base}{goal}")
        print(f"{'':18s} {r['notes']}")
    return rows


if __name__ == "__main__":
    main()
