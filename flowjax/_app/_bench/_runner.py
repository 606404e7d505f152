"""The `flowjax bench` runner: suites imported lazily, a table, and a JSON report."""

import importlib
import json
import time
import traceback
from collections.abc import Sequence
from typing import Any

from ..._files._atomic import atomic_write_bytes
from ._common import ROW_KEYS, machine, peak_flops, row

# Suite name -> module in this package (each has `run(*, quick=False) -> list[dict]`).
SUITES: dict[str, str] = {
    "spline": "_spline",
    "paths": "_paths",
    "preview": "_preview",
    "turbulence": "_turbulence",
    "gradient": "_gradient",
    "compile": "_compile",
    "design": "_design",
    "simulate": "_simulate",
    "render": "_render",
    "edit": "_edit",
    "startup": "_startup",
}


def _run_one(name: str, quick: bool) -> list[dict[str, Any]]:
    try:
        module = importlib.import_module(f"flowjax._app._bench.{SUITES[name]}")
    except ModuleNotFoundError as e:
        if e.name == f"flowjax._app._bench.{SUITES[name]}":
            return [row(name, "(suite)", float("nan"), "", notes="suite not available")]
        return [row(name, "(suite)", float("nan"), "", notes=f"cannot import: {e}")]
    try:
        rows = list(module.run(quick=quick))
    except Exception as e:  # a failing suite is a row, never the end of the whole run
        last = traceback.format_exception_only(type(e), e)[-1].strip()
        return [row(name, "(suite)", float("nan"), "", notes=f"failed: {last}")]
    out = []
    for r in rows:
        missing = [k for k in ROW_KEYS if k not in r]
        if missing:
            r = {**{k: None for k in ROW_KEYS}, "notes": "", **r}
            r["notes"] = (r["notes"] + f" (row lacked {missing})").strip()
        out.append(r)
    return out


def run_suites(
    suites: Sequence[str] | None = None, *, quick: bool = False, echo=None
) -> dict[str, Any]:
    """Run benchmark suites; returns `{"machine", "peak_flops", "quick", "rows", ...}`.

    **Arguments:**

    - `suites`: names from `SUITES` (default: all).
    - `quick`: smaller problems (for a smoke test; the goals refer to the full sizes).
    - `echo`: optional function called with each suite's rows as they finish.
    """
    names = list(SUITES) if not suites else list(suites)
    for n in names:
        if n not in SUITES:
            raise ValueError(f"flowjax bench: unknown suite {n!r}; choose from {list(SUITES)}.")
    start = time.time()
    peak = peak_flops()
    rows: list[dict[str, Any]] = []
    for n in names:
        suite_rows = _run_one(n, quick)
        if echo is not None:
            echo(suite_rows)
        rows.extend(suite_rows)
    return dict(
        machine=machine(),
        peak_flops=peak,
        quick=quick,
        started=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(start)),
        seconds=time.time() - start,
        rows=rows,
    )


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "NO"
    if isinstance(x, float):
        if x != x:
            return "nan"
        if x == 0:
            return "0"
        if abs(x) >= 1e4 or abs(x) < 1e-2:
            return f"{x:.{digits - 1}e}"
        return f"{x:.{digits}g}"
    return str(x)


def format_table(rows: Sequence[dict[str, Any]], header: bool = True) -> str:
    """The rows as a fixed-width text table."""
    cols = [
        ("suite", "suite"),
        ("name", "benchmark"),
        ("value", "value"),
        ("unit", "unit"),
        ("ratio", "x baseline"),
        ("baseline", "baseline"),
        ("peak_fraction", "of peak"),
        ("goal", "goal"),
        ("met", "met"),
        ("notes", "notes"),
    ]
    cells = [[_fmt(r.get(k)) for k, _ in cols] for r in rows]
    titles = [t for _, t in cols]
    widths = [max([len(t)] + [len(c[i]) for c in cells]) for i, t in enumerate(titles)]
    widths[-1] = len(titles[-1])  # notes run on
    lines = []
    if header:
        lines.append("  ".join(t.ljust(w) for t, w in zip(titles, widths)))
        lines.append("  ".join("-" * w for w in widths))
    for c in cells:
        lines.append("  ".join(v.ljust(w) for v, w in zip(c, widths)).rstrip())
    return "\n".join(lines)


def format_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a Markdown table (the form `docs/performance.md` shows), notes last.

    A `|` inside a cell is escaped, so a note cannot break the table.
    """
    cols = ("suite", "name", "value", "unit", "ratio", "baseline", "peak_fraction", "goal", "met")
    titles = ("suite", "benchmark", "value", "unit", "x baseline", "baseline", "of peak")
    titles += ("goal", "met")

    def cell(x: Any) -> str:
        return _fmt(x).replace("|", "\\|")

    lines = ["| " + " | ".join(titles) + " | notes |", "|" + "---|" * (len(titles) + 1)]
    for r in rows:
        values = [cell(r.get(k)) for k in cols] + [cell(r.get("notes") or "")]
        lines.append("| " + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"


def write_json(path: str, report: dict[str, Any]) -> None:
    """Write the report atomically (no partial file on failure)."""

    def clean(x):
        if isinstance(x, float) and x != x:
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [clean(v) for v in x]
        return x

    atomic_write_bytes(path, (json.dumps(clean(report), indent=2) + "\n").encode())
