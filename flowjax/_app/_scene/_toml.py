"""A small, exact TOML writer for scene files (reading is Python's own `tomllib`).

Exact means that every float read back with `tomllib` and converted to the array's dtype
is the value that was written: float32 values are written with the shortest decimal that
rounds back to the same float32 (NumPy's `str`), float64 values with Python's `repr`.

Layout: a `dict` value becomes a `[table]`, a list of dicts an `[[array of tables]]`,
unless wrapped in [`Inline`][], which is written `{ key = value, ... }` on one line.
Lists of lists (points, control points) are written one row per line.
"""

import json
import math
import re
from typing import Any

import numpy as np

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_WIDTH = 96


class Inline(dict):
    """A table written inline: `{ key = value, ... }` (keyframes, bounds, regions, seeds)."""


def format_float(x: float, dtype: Any = float) -> str:
    """The shortest TOML float that reads back (in `dtype`) as exactly `x`."""
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if np.dtype(dtype) == np.float32:
        text = str(np.float32(x))
    elif np.dtype(dtype) == np.float16:
        text = str(np.float16(x))
    else:
        text = repr(x)
    if not any(c in text for c in ".en"):
        text += ".0"
    return text


def _string(s: str) -> str:
    # JSON's escapes are TOML's, except that TOML also forbids a raw DEL.
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _key(k: str) -> str:
    if not isinstance(k, str):
        raise TypeError(f"TOML keys must be strings, got {k!r}")
    return k if _BARE_KEY.match(k) else _string(k)


def _scalar(v: Any) -> str:
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, np.floating):
        return format_float(float(v), v.dtype)
    if isinstance(v, float):
        return format_float(v)
    if isinstance(v, str):
        return _string(v)
    raise TypeError(f"cannot write {type(v).__name__} to TOML: {v!r}")


def _is_table(v: Any) -> bool:
    return isinstance(v, dict) and not isinstance(v, Inline)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and len(v) > 0 and all(_is_table(x) for x in v)


def _value(v: Any, indent: str = "") -> str:
    if isinstance(v, np.ndarray):
        if v.ndim == 0:
            return _scalar(v[()])
        return _array([v[i] for i in range(v.shape[0])], indent)
    if isinstance(v, dict):  # inside a value, every table is inline
        inner = ", ".join(f"{_key(k)} = {_value(x, indent)}" for k, x in v.items() if x is not None)
        return "{ " + inner + " }" if inner else "{}"
    if isinstance(v, list | tuple):
        return _array(list(v), indent)
    return _scalar(v)


def _array(items: list, indent: str) -> str:
    if not items:
        return "[]"
    nested = any(isinstance(x, list | tuple | np.ndarray | dict) for x in items)
    parts = [_value(x, indent + "  ") for x in items]
    one_line = "[" + ", ".join(parts) + "]"
    if not nested and len(one_line) + len(indent) <= _WIDTH:
        return one_line
    if nested and len(items) == 1 and len(one_line) + len(indent) <= _WIDTH:
        return one_line
    inner = indent + "  "
    if nested:
        return "[\n" + "".join(f"{inner}{p},\n" for p in parts) + f"{indent}]"
    # A long flat list of numbers: wrapped at the line width.
    lines, line = [], ""
    for p in parts:
        piece = p + ","
        if line and len(inner) + len(line) + 1 + len(piece) > _WIDTH:
            lines.append(line)
            line = piece
        else:
            line = f"{line} {piece}" if line else piece
    lines.append(line)
    return "[\n" + "".join(f"{inner}{ln}\n" for ln in lines) + f"{indent}]"


def _emit(table: dict, prefix: tuple[str, ...], out: list[str], header: str | None) -> None:
    simple = [(k, v) for k, v in table.items() if not (_is_table(v) or _is_table_array(v))]
    nested = [(k, v) for k, v in table.items() if _is_table(v) or _is_table_array(v)]
    if header is not None:
        if out:
            out.append("")
        out.append(header)
    for k, v in simple:
        if v is None:
            continue
        out.append(f"{_key(k)} = {_value(v)}")
    for k, v in nested:
        path = (*prefix, k)
        dotted = ".".join(_key(p) for p in path)
        if _is_table(v):
            _emit(v, path, out, f"[{dotted}]")
        else:
            for item in v:
                _emit(item, path, out, f"[[{dotted}]]")


def dumps(document: dict) -> str:
    """Write `document` (nested dicts, lists, strings, numbers, NumPy arrays) as TOML.

    `None` values are left out (TOML has no null).
    """
    out: list[str] = []
    _emit(document, (), out, None)
    return "\n".join(out) + "\n"
