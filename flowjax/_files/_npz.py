"""Reading `.npz` archives that users hand to flowjax (imported lattices, simulation
records) without trusting them: never unpickling, and saying what is wrong with a file
and which array, rather than raising from inside NumPy."""

from collections.abc import Collection
from pathlib import Path

import numpy as np


def read_npz(
    path: Path, keys: Collection[str], expected: str
) -> tuple[dict[str, np.ndarray] | None, list[str]]:
    """The arrays of the archive at `path` whose names are in `keys`, read with
    `allow_pickle=False`. Returns `(arrays or None, problems)`: `None` when the file
    cannot be read as an archive at all; every problem a sentence that names the file
    (and the array: `name.npz:key: ...`). An array not in `keys` is a problem (`expected`
    says what the layout holds); an object array (pickled data) is refused."""
    problems: list[str] = []
    if not path.is_file():
        return None, [f"{path}: expected an existing .npz file, but it does not exist"]
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except OSError as e:
        return None, [f"{path}: cannot be read: {e.strerror or e}"]
    # NumPy takes any file that is neither a zip nor a .npy for a pickle; say what it is.
    if magic == b"\x93NUMPY":
        return None, [f"{path}: expected a .npz archive, but it holds a single array"]
    if not magic.startswith(b"PK"):
        return None, [f"{path}: not a .npz file (expected a zip archive of arrays)"]
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(path, allow_pickle=False) as z:
            for key in z.files:
                if key not in keys:
                    problems.append(
                        f"{path.name}:{key}: unknown array {key!r} (expected {expected})"
                    )
                    continue
                try:
                    arrays[key] = z[key]
                except ValueError as e:
                    if "pickle" in str(e).lower():
                        problems.append(
                            f"{path.name}:{key}: an object array (pickled data), which is "
                            "refused: store plain numeric arrays and strings"
                        )
                    else:
                        problems.append(f"{path.name}:{key}: cannot be read: {e}")
    except ValueError as e:
        if "pickle" in str(e).lower():
            return None, [f"{path}: holds pickled data, which is refused"]
        return None, [f"{path}: not a readable .npz file: {e}"]
    except (OSError, EOFError) as e:
        return None, [f"{path}: not a readable .npz file: {e}"]
    return arrays, problems
