"""Atomic writes for libraries that write files themselves (OpenEXR, USD) rather than bytes."""

import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path


def atomic_write_with(
    path: str | Path, write: Callable[[Path], None], owner: str | None = None
) -> Path:
    """Have `write(tmp)` write a temporary file beside `path`, then move it into place.

    The temporary file has `path`'s suffix (USD picks its encoding from it) and lives in
    the same folder (so the rename cannot cross file systems and is atomic). Missing
    folders are created. A `ValueError` naming `path` is raised if it cannot be
    written (prefixed by `owner`, when given), and no partial file is left behind, neither
    at `path` nor beside it.
    """
    path = Path(path)
    prefix = f"{owner}: " if owner else ""
    folder = path.parent if str(path.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=folder)
        os.close(fd)
    except OSError as e:
        raise ValueError(f"{prefix}cannot write {path}: {e.strerror or e}") from e
    try:
        umask = os.umask(0)
        os.umask(umask)
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~umask)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise ValueError(f"{prefix}cannot write {path}: {e.strerror or e}") from e
        raise
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` atomically: a temporary file in the same folder, then rename.

    Raises a `ValueError` naming the path if it cannot be written; no partial file is left.
    """
    atomic_write_with(path, lambda tmp: tmp.write_bytes(data))


def check_writable(paths: Sequence[str | Path], owner: str) -> None:
    """Check, before any work, that every folder of `paths` can be created and written."""
    seen = set()
    for p in paths:
        folder = Path(p).parent
        if folder in seen:
            continue
        seen.add(folder)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".flowjax-write-test-", dir=folder)
            os.close(fd)
            os.unlink(tmp)
        except OSError as e:
            raise ValueError(f"{owner}: cannot write {p}: {e.strerror or e}") from e
