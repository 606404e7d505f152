"""Checked reading of scene-file values: every problem is collected, none is raised early.

Each reader takes the raw TOML value and its key path, and returns the normalized value
(a float, a NumPy array, a keyframe table, ...) or [`BAD`][] after recording what was
expected and what was found. Nothing here evaluates or imports anything named in a file.
"""

import difflib
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._limits import FLOAT32_MAX, INT64_MAX, SEED_MAX


class _Bad:
    """The marker returned for a value that failed to read (its problem is recorded)."""

    _instance = None

    def __new__(cls):
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "BAD"

    def __bool__(self) -> bool:
        return False


BAD: Any = _Bad()


def is_bad(*values: Any) -> bool:
    """Whether any of `values` is `BAD` (by identity: arrays are never compared)."""
    return any(v is BAD for v in values)


class SceneError(ValueError):
    """A scene file that cannot be used: every problem found, one per line.

    Each problem reads `file:key.path: what was expected, what was found`, for example
    `hose.toml:primitives[2].strength: expected a number or a keyframe table, got "fast"`.

    **Attributes:**

    - `problems`: the list of problem lines.
    - `path`: the scene file (or `None`).
    """

    def __init__(self, problems: Sequence[str], path: Any = None):
        self.problems = list(problems)
        self.path = path
        n = len(self.problems)
        head = f"{n} problem{'s' if n != 1 else ''} in scene"
        if path is not None:
            head += f" {path}"
        super().__init__(head + ":\n" + "\n".join(f"  {p}" for p in self.problems))


def describe(value: Any) -> str:
    """How a found value is shown in a problem: TOML-like, short."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        # Readable letters kept; line breaks (U+0085 and U+2028 too) and other characters
        # that do not print are escaped, so one problem stays on one line.
        text = json.dumps(value, ensure_ascii=False)
        return "".join(c if c.isprintable() else json.dumps(c)[1:-1] for c in text)
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, dict):
        keys = ", ".join(list(value)[:6])
        return f"a table with keys {{{keys}}}" if value else "an empty table"
    if isinstance(value, list):
        text = json.dumps(value, default=str)
        if len(text) <= 48:
            return text
        shape = _shape(value)
        if shape is not None:
            return f"a list of shape {shape}"
        return f"a list of {len(value)} items"
    return f"a {type(value).__name__}"


def _shape(value: Any) -> tuple[int, ...] | None:
    if not isinstance(value, list):
        return ()
    if not value:
        return (0,)
    shapes = {_shape(v) for v in value}
    if len(shapes) != 1 or None in shapes:
        return None
    return (len(value), *shapes.pop())


def is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


@dataclass(frozen=True)
class KeyframeSpec:
    """A keyframe table as read: `{times = [...], values = [...], interpolation = "cubic"}`."""

    times: np.ndarray
    values: np.ndarray
    interpolation: str


INTERPOLATIONS = ("cubic", "linear", "step")


def join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


class Reader:
    """Collects the problems of one scene file."""

    def __init__(self, file: str):
        self.file = file
        self.problems: list[str] = []

    def problem(self, path: str, message: str) -> Any:
        where = f"{self.file}:{path}" if path else self.file
        self.problems.append(f"{where}: {message}")
        return BAD

    def expected(self, path: str, what: str, got: Any) -> Any:
        return self.problem(path, f"expected {what}, got {describe(got)}")

    # -- tables --------------------------------------------------------------------------

    def table(
        self,
        value: Any,
        path: str,
        allowed: Iterable[str],
        required: Iterable[str] = (),
        what: str = "a table",
    ) -> dict | Any:
        """Check that `value` is a table with only `allowed` keys and all `required` ones."""
        if not isinstance(value, dict):
            return self.expected(path, what, value)
        allowed = list(allowed)
        for key in value:
            if key not in allowed:
                self.unknown(join(path, key), key, allowed)
        for key in required:
            if key not in value:
                self.problem(join(path, key), "missing (required)")
        return value

    def unknown(self, path: str, key: str, allowed: Sequence[str]) -> None:
        close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
        hint = f'; did you mean "{close[0]}"?' if close else ""
        choices = ", ".join(sorted(allowed))
        self.problem(path, f"unknown key{hint} (expected one of: {choices})")

    def choice(self, value: Any, path: str, choices: Sequence[str]) -> str | Any:
        if not isinstance(value, str):
            return self.expected(path, f"one of {_quoted(choices)}", value)
        if value not in choices:
            close = difflib.get_close_matches(value, choices, n=1, cutoff=0.6)
            hint = f' (did you mean "{close[0]}"?)' if close else ""
            return self.problem(
                path, f"expected one of {_quoted(choices)}, got {describe(value)}{hint}"
            )
        return value

    # -- scalars -------------------------------------------------------------------------

    def number(
        self,
        value: Any,
        path: str,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        allow_inf: bool = False,
        maximum: float | None = None,
        what: str | None = None,
    ) -> float | Any:
        desc = what or ("a positive number" if positive else "a number")
        if nonnegative and what is None:
            desc = "a number >= 0"
        if not is_number(value):
            return self.expected(path, desc, value)
        try:
            x = float(value)
        except OverflowError:  # an integer past the range of floats
            return self.problem(path, f"expected {desc}, got {_big(value)}, which is too large")
        if math.isnan(x) or (math.isinf(x) and not allow_inf):
            return self.expected(path, f"a finite {desc.removeprefix('a ')}", value)
        if math.isfinite(x) and abs(x) > FLOAT32_MAX:
            return self.problem(
                path, f"expected {desc}, got {describe(value)}, which does not fit in float32"
            )
        if maximum is not None and x > maximum:
            return self.problem(
                path,
                f"expected {desc}, got {describe(value)}, past the limit of {maximum:g} "
                "(docs/scene-format.md, Limits)",
            )
        if positive and not x > 0:
            return self.expected(path, desc, value)
        if nonnegative and not x >= 0:
            return self.expected(path, desc, value)
        return x

    def integer(
        self,
        value: Any,
        path: str,
        *,
        minimum: int | None = None,
        maximum: int | None = None,
        what: str | None = None,
    ) -> int | Any:
        """An integer in `[minimum, maximum]` that fits in 64 bits. A `maximum` is the
        documented limit of that key (docs/scene-format.md, "Limits")."""
        if what is not None:
            desc = what
        elif maximum is not None:
            desc = f"an integer in [{0 if minimum is None else minimum}, {maximum:,}]"
        else:
            desc = "an integer" if minimum is None else f"an integer >= {minimum}"
        if isinstance(value, bool) or not isinstance(value, int):
            return self.expected(path, desc, value)
        if not -INT64_MAX - 1 <= value <= INT64_MAX:
            return self.problem(
                path, f"expected {desc}, got {_big(value)}, which does not fit in 64 bits"
            )
        if minimum is not None and value < minimum:
            return self.expected(path, desc, value)
        if maximum is not None and value > maximum:
            return self.problem(
                path,
                f"expected {desc}, got {_big(value)}, past the limit of {maximum:,} "
                "(docs/scene-format.md, Limits)",
            )
        return value

    def seed(self, value: Any, path: str) -> int | Any:
        """A random seed: an integer in [0, 2**32 - 1]."""
        return self.integer(
            value, path, minimum=0, maximum=SEED_MAX, what="a seed, an integer in [0, 2**32 - 1]"
        )

    def boolean(self, value: Any, path: str) -> bool | Any:
        if not isinstance(value, bool):
            return self.expected(path, "true or false", value)
        return value

    def string(self, value: Any, path: str, what: str = "a string") -> str | Any:
        if not isinstance(value, str) or not value:
            return self.expected(path, what, value)
        return value

    # -- arrays --------------------------------------------------------------------------

    def array(
        self,
        value: Any,
        path: str,
        shape: tuple[int | None, ...],
        *,
        min_rows: int = 1,
        what: str | None = None,
        allow_inf: bool = False,
    ) -> np.ndarray | Any:
        """A numeric array of `shape` (`None`: any length, at least `min_rows`)."""
        desc = what or _shape_words(shape, min_rows)
        if shape == ():
            x = self.number(value, path, what=desc, allow_inf=allow_inf)
            return x if x is BAD else np.asarray(x)
        if not isinstance(value, list):
            return self.expected(path, desc, value)
        found = _shape(value)
        ok = found is not None and len(found) == len(shape) and _all_numbers(value)
        if ok:
            for want, got in zip(shape, found):
                if want is not None and want != got:
                    ok = False
            if shape[0] is None and found[0] < min_rows:
                ok = False
        if not ok:
            if found is not None and len(found) == len(shape) and _all_numbers(value):
                return self.problem(path, f"expected {desc}, got shape {found}")
            return self.expected(path, desc, value)
        try:
            arr = np.asarray(value, dtype=float)
        except OverflowError:
            return self.expected(path, f"{desc} of numbers that fit in float32", value)
        bad = ~np.isfinite(arr) if not allow_inf else np.isnan(arr)
        if np.any(bad):
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            where = "".join(f"[{i}]" for i in idx)
            return self.problem(
                path + where, f"expected a finite number, got {format(arr[idx], 'g')}"
            )
        big = np.isfinite(arr) & (np.abs(arr) > FLOAT32_MAX)
        if np.any(big):
            idx = tuple(int(i) for i in np.argwhere(big)[0])
            where = "".join(f"[{i}]" for i in idx)
            return self.problem(
                path + where,
                f"expected a number that fits in float32, got {format(arr[idx], 'g')}",
            )
        return arr

    def param(
        self,
        value: Any,
        path: str,
        shape: tuple[int, ...],
        *,
        positive: bool = False,
        nonnegative: bool = False,
        nonzero: bool = False,
    ) -> np.ndarray | KeyframeSpec | Any:
        """A constant of `shape`, or a keyframe table of such values (`nonzero`: a vector
        that is not zero, each key's too)."""
        const_words = _shape_words(shape, 1)
        if isinstance(value, dict):
            return self.keyframes(
                value, path, shape, positive=positive, nonnegative=nonnegative, nonzero=nonzero
            )
        desc = f"{const_words} or a keyframe table"
        if shape == ():
            if not is_number(value):
                return self.expected(path, desc, value)
        elif not isinstance(value, list):
            return self.expected(path, desc, value)
        arr = self.array(value, path, shape)
        if arr is BAD:
            return BAD
        return self._sign(arr, path, positive, nonnegative, nonzero)

    def _sign(self, arr, path, positive, nonnegative, nonzero=False):
        if positive and not np.all(arr > 0):
            return self.problem(path, f"expected positive values, got {_show(arr)}")
        if nonnegative and not np.all(arr >= 0):
            return self.problem(path, f"expected values >= 0, got {_show(arr)}")
        if nonzero and np.any(_zero_vectors(arr)):
            return self.problem(path, f"expected a nonzero vector, got {_show(arr)}")
        return arr

    def keyframes(
        self,
        value: dict,
        path: str,
        shape: tuple[int, ...],
        *,
        positive: bool = False,
        nonnegative: bool = False,
        nonzero: bool = False,
    ) -> KeyframeSpec | Any:
        t = self.table(
            value,
            path,
            ("times", "values", "interpolation"),
            ("times", "values"),
            what="a keyframe table",
        )
        if t is BAD:
            return BAD
        n_before = len(self.problems)
        times = BAD
        if "times" in t:
            times = self.array(t["times"], join(path, "times"), (None,))
            if times is not BAD and np.any(np.diff(times) <= 0):
                i = int(np.argmax(np.diff(times) <= 0))
                times = self.problem(
                    join(path, "times"),
                    f"expected strictly increasing times, got times[{i + 1}] = "
                    f"{times[i + 1]:g} after times[{i}] = {times[i]:g}",
                )
            elif times is not BAD:
                # The times become the scene's float dtype: keys closer than its precision
                # would collapse onto each other there.
                stored = times.astype(_scene_float())
                if np.any(np.diff(stored) <= 0):
                    i = int(np.argmax(np.diff(stored) <= 0))
                    times = self.problem(
                        join(path, "times"),
                        f"times[{i}] = {times[i]:g} and times[{i + 1}] = {times[i + 1]:g} "
                        f"are the same number in {np.dtype(_scene_float()).name}; "
                        "keys must be further apart",
                    )
        values = BAD
        if "values" in t:
            k = None if times is BAD else len(times)
            values = self.array(
                t["values"],
                join(path, "values"),
                (k, *shape),
                what=f"one value per key: {_shape_words((k, *shape), 1)}",
            )
            if values is not BAD:
                values = self._sign(values, join(path, "values"), positive, nonnegative, nonzero)
        interp = "cubic"
        if "interpolation" in t:
            interp = self.choice(t["interpolation"], join(path, "interpolation"), INTERPOLATIONS)
        if len(self.problems) > n_before:
            return BAD
        return KeyframeSpec(times, values, interp)


def _scene_float() -> Any:
    """The float dtype a scene's numbers become (float32, or float64 with x64 enabled)."""
    import jax.numpy as jnp

    return jnp.result_type(float)


def _big(value: int) -> str:
    text = str(value) if abs(value) < 10**30 else f"an integer of {len(str(abs(value)))} digits"
    return text


def _all_numbers(value: Any) -> bool:
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return is_number(value)


def _zero_vectors(arr: np.ndarray) -> np.ndarray:
    # As the primitives judge a direction: zero in the scene's float dtype.
    from ..._misc import tiny

    dtype = np.dtype(_scene_float())
    a = np.asarray(arr, dtype)
    with np.errstate(under="ignore", over="ignore"):
        return np.sum(a * a, axis=-1) <= tiny(dtype)


def _show(arr: np.ndarray) -> str:
    return np.array2string(np.asarray(arr), precision=4, threshold=8, separator=", ")


def _quoted(choices: Sequence[str]) -> str:
    return ", ".join(f'"{c}"' for c in choices)


def _shape_words(shape: tuple[int | None, ...], min_rows: int) -> str:
    if shape == ():
        return "a number"
    if shape == (3,):
        return "a vector [x, y, z]"
    if len(shape) == 1:
        n = shape[0]
        if n is None:
            return "a list of numbers" + (f" (at least {min_rows})" if min_rows > 1 else "")
        return f"a list of {_plural(n, 'number')}"
    if len(shape) == 2 and shape[1] == 3:
        n = shape[0]
        if n is None:
            more = f" (at least {min_rows})" if min_rows > 1 else ""
            return f"a list of points [[x, y, z], ...]{more}"
        return f"a list of {_plural(n, 'point')} [[x, y, z], ...]"
    dims = ", ".join("n" if d is None else str(d) for d in shape)
    return f"an array of shape ({dims})"
