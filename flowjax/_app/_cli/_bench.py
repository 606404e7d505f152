"""`flowjax bench`: run the benchmark suites and print their table."""

import argparse


def _cmd_bench(args: argparse.Namespace) -> int:
    from ..._files._atomic import atomic_write_bytes, check_writable
    from .._bench import SUITES, format_markdown, format_table, run_suites, write_json

    for name in args.suite or []:
        if name not in SUITES:
            raise ValueError(f"bench: unknown suite {name!r}; choose from {', '.join(SUITES)}.")
    # The output folders are checked before minutes of benchmarks, not after.
    check_writable([p for p in (args.json, args.markdown) if p], "flowjax bench")
    printed = [False]

    def echo(rows):
        print(format_table(rows, header=not printed[0]), flush=True)
        printed[0] = True

    report = run_suites(args.suite, quick=args.quick, echo=echo)
    m = report["machine"]
    print(
        f"\n{m['backend']} ({m['device']}, {m['devices']} device(s), {m['cores']} cores), "
        f"jax {m['jax']}; float32 peak {report['peak_flops']:.2e} FLOP/s (matrix product, "
        f"this run); load average {m['load_average']}"
    )
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    if args.markdown:
        atomic_write_bytes(args.markdown, format_markdown(report["rows"]).encode())
        print(f"wrote {args.markdown}")
    return 0
