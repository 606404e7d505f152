"""Writing output files: atomically (never a partial file), with errors that name the path."""

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from ._atomic import atomic_write_bytes


def write_text(path: str | Path, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, data: Any) -> None:
    """Write `data` as indented JSON to `path` atomically (NaN and inf written as strings)."""
    text = json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n"
    write_text(path, text)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and (x != x or x in (float("inf"), float("-inf"))):
        return str(x)
    if hasattr(x, "item") and callable(x.item):  # NumPy and JAX scalars
        return _jsonable(x.item())
    return x


def ensure_writable_dir(path: str | Path) -> Path:
    """Create the folder `path` if needed and check that files can be written in it.

    Raises a `ValueError` naming the folder otherwise. Nothing is left behind by the check.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".flowjax-write-test-", dir=path)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise ValueError(f"cannot write to the output directory {path}: {e.strerror or e}") from e
    return path
