"""What every command shares: exit codes, errors on stderr, the progress bar, loading a scene."""

import argparse
import math
import sys
import threading
import time
from pathlib import Path
from typing import TextIO

from ..._interrupt import Interrupts
from .._scene._limits import LIMITS

EXIT_OK, EXIT_INVALID, EXIT_USAGE, EXIT_NOT_REACHED = 0, 1, 2, 3


_interrupts: Interrupts | None = None


class Progress:
    """A one-line progress bar with elapsed time and ETA, on stderr.

    [`Progress.wait`][] shows what is being waited for (the compiler, before the first
    step) with the elapsed time, redrawn from a background thread until the first update.
    """

    def __init__(self, total: int, label: str, stream: TextIO | None = None, width: int = 24):
        self.total = max(int(total), 1)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.start = time.perf_counter()
        self.first: float | None = None
        self.count = 0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_print = -math.inf
        self._shown = False
        self._lock = threading.Lock()
        self._stop = threading.Event()

    def wait(self, what: str, every: float | None = None) -> None:
        """Until the first `update`, show `label: what` and the elapsed time (every 0.5 s
        on a terminal, every 5 s in a log)."""
        every = (0.5 if self._tty else 5.0) if every is None else every

        def line() -> str:
            return f"{self.label}: {what} {time.perf_counter() - self.start:.1f}s"

        def tick() -> None:
            while not self._stop.wait(every):
                with self._lock:
                    if self.first is not None or self._stop.is_set():
                        return
                    self._write(line(), force=True)

        with self._lock:
            self._write(line(), force=True)
        threading.Thread(target=tick, name="flowjax-progress", daemon=True).start()

    def _write(self, line: str, force: bool = False) -> None:
        now = time.perf_counter()
        # On a terminal, redraw in place; in a log, one line every few seconds at most.
        if self._tty:
            self.stream.write("\r" + line + "\033[K")
            self._shown = True
        elif force or now - self._last_print >= 5.0:
            self.stream.write(line + "\n")
            self._last_print = now
        self.stream.flush()

    def update(self, count: int, info: str = "") -> None:
        with self._lock:
            now = time.perf_counter()
            if self.first is None:
                # The first step includes compilation: leave it out of the ETA.
                self.first = now
                self._first_count = count
            self.count = count
            done = min(count / self.total, 1.0)
            bar = "#" * int(round(done * self.width))
            elapsed = now - self.start
            eta = ""
            if count > self._first_count and count < self.total:
                rate = (now - self.first) / (count - self._first_count)
                eta = f" eta {_seconds(rate * (self.total - count))}"
            line = (
                f"{self.label} [{bar:<{self.width}}] {count}/{self.total} "
                f"{elapsed:.1f}s{eta}{'  ' + info if info else ''}"
            )
            # The first step is always shown (it ends the wait), and the last.
            self._write(line, force=count >= self.total or count == self._first_count)

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            if self._shown:
                self.stream.write("\n")
                self.stream.flush()
                self._shown = False


def _seconds(s: float) -> str:
    return f"{s:.0f}s" if s < 120 else f"{s / 60:.1f}min"


def _error(message: str) -> None:
    print(f"flowjax: error: {message}", file=sys.stderr)


def _load(path: str, *, build: bool = True):
    from .._scene import load_scene

    scene = load_scene(path)
    if build:
        scene.field  # noqa: B018  # turbulence is simulated here: its problems are the file's
    return scene


def _scene_or_exit(path: str):
    from .._scene import SceneError

    try:
        return _load(path), None
    except SceneError as e:
        print(str(e), file=sys.stderr)
        return None, EXIT_INVALID


def _unfinished_checkpoint(checkpoint: Path, max_steps: int) -> int | None:
    """The step of an unfinished fit's checkpoint (interrupted, or stopped by a failure);
    `None` when there is none or when its fit finished (converged, reached its targets or
    took its `max_steps`), so that starting over loses nothing."""
    from ..._files._checkpoint import load_checkpoint

    if not checkpoint.exists():
        return None
    try:
        ck = load_checkpoint(checkpoint)
    except ValueError:  # unreadable: keep it, the user decides
        return 0
    if ck["done"] or ck["step"] >= max_steps:
        return None
    return int(ck["step"])


def _saved_progress(checkpoint: Path, resume_command: str) -> str:
    """What a fit interrupted now leaves behind, as printed on exit."""
    from ..._files._checkpoint import load_checkpoint

    try:
        step = int(load_checkpoint(checkpoint)["step"])
    except ValueError:  # no checkpoint (or an unreadable one) yet
        return "flowjax: interrupted before the first solver step; nothing to resume\n"
    return (
        f"flowjax: interrupted; progress saved in {checkpoint} (step {step})\n"
        f"  resume with: {resume_command}\n"
    )


def _failure_message(e: BaseException) -> str:
    """The message of a runtime check that failed inside compiled code, without the stack
    that JAX and Equinox print around it."""
    import re

    text = str(e).strip()
    m = re.search(r"EquinoxRuntimeError: (.+)", text)
    if m:
        return m.group(1).strip()
    noise = ("Above is the stack", "Below is the stack", "---", "An error occurred", "Traceback")
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith(noise) and not line.startswith("File "):
            return line
    return type(e).__name__


def _prepare_out(out: str) -> Path | None:
    from ..._files._write import ensure_writable_dir

    try:
        return ensure_writable_dir(out)
    except ValueError as e:
        _error(str(e))
        return None


def _bad_max_steps(args: argparse.Namespace) -> bool:
    n, limit = args.max_steps, LIMITS["solver.max_steps"]
    if n is not None and not 0 <= n <= limit:
        _error(f"--max-steps must be in [0, {limit:,}], got {n}")
        return True
    return False


def _on_forced_exit(farewell) -> None:
    """What to print if Ctrl-C has to end the process before the command returns."""
    if _interrupts is not None:
        _interrupts.farewell = farewell
