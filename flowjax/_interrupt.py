"""Ctrl-C for the `flowjax` command: one line and exit code 130, within two seconds,
wherever the process is.

Python runs a signal handler only in the main thread and only between bytecodes, so a
Ctrl-C that arrives while XLA compiles (seconds to minutes inside one C++ call) waits for
the call to return, and an interpreter that then shuts down under XLA's compiler threads
can crash. Two pieces close that gap:

- while the libraries load, [`quiet_while_loading`][] makes Ctrl-C print one line and
  leave at once (no `KeyboardInterrupt` traceback from inside an import);
- while a command runs, [`Interrupts`][] keeps Python's own `KeyboardInterrupt` (so a fit
  saves its progress, as it does in a notebook) and adds a watcher thread woken by the
  signal itself (`signal.set_wakeup_fd`): if the main thread has not finished within
  `grace` seconds, the watcher prints what was saved and ends the process.

A handler's `KeyboardInterrupt` that lands in code whose exceptions Python swallows (a
garbage-collector callback such as JAX's, a `__del__`, a weakref callback) would print
"Exception ignored in ..." with a traceback and be lost; [`Interrupts`][] catches it in
`sys.unraisablehook` and raises it again in the main thread's own code.

Only the command line uses this; importing flowjax in a notebook or a script changes no
signal handling.
"""

import _thread
import os
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

EXIT_INTERRUPTED = 130
_REDELIVER_AFTER = 0.005  # seconds


def _write_stderr(text: str) -> None:
    try:
        sys.stderr.flush()
    except Exception:
        pass
    try:
        os.write(2, text.encode())
    except OSError:
        pass


def exit_now(code: int = EXIT_INTERRUPTED) -> None:
    """Flush the standard streams and end the process without the interpreter's shutdown
    (which can crash while XLA's compiler threads are still running)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:
            pass
    os._exit(code)


def is_command_line() -> bool:
    """Whether this process is the `flowjax` command (`flowjax ...` or `python -m flowjax`)."""
    argv = list(getattr(sys, "orig_argv", ()))[1:]
    while argv and argv[0].startswith("-") and argv[0] != "-m":
        argv.pop(0)  # interpreter options such as -X or -u
    if len(argv) >= 2 and argv[0] == "-m":
        return argv[1] == "flowjax"
    return bool(argv) and Path(argv[0]).name == "flowjax"


def _exit_quietly(signum, frame) -> None:
    _write_stderr("flowjax: interrupted\n")
    exit_now()


def quiet_while_loading() -> None:
    """In the `flowjax` command only: until [`Interrupts`][] takes over, Ctrl-C prints one
    line and exits with 130."""
    if (
        is_command_line()
        and threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    ):
        signal.signal(signal.SIGINT, _exit_quietly)


class Interrupts:
    """Context for one command: Ctrl-C raises `KeyboardInterrupt` in the main thread as
    usual, and if the command has not returned `grace` seconds later (the main thread is
    inside a long C++ call), the process ends with exit code 130 after printing
    `farewell()`. A second Ctrl-C ends it at once.

    Outside the main thread, or where the wakeup descriptor is taken, it only restores
    Python's default handler.
    """

    def __init__(self, grace: float = 1.0):
        self.grace = grace
        self.farewell: Callable[[], str] = lambda: "flowjax: interrupted\n"
        self.interrupted = False
        self._done = threading.Event()
        self._pipe: tuple[int, int] | None = None
        self._old_fd = -1
        self._old_handler = None
        self._old_unraisable = None
        self._raised: KeyboardInterrupt | None = None

    def __enter__(self) -> "Interrupts":
        if threading.current_thread() is not threading.main_thread():
            return self
        self._old_handler = signal.signal(signal.SIGINT, self._on_signal)
        self._old_unraisable = sys.unraisablehook
        sys.unraisablehook = self._on_unraisable
        r, w = os.pipe()
        os.set_blocking(w, False)
        try:
            self._old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        except ValueError:
            os.close(r)
            os.close(w)
            return self
        self._pipe = (r, w)
        threading.Thread(target=self._watch, name="flowjax-interrupts", daemon=True).start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        if self._pipe is not None:
            signal.set_wakeup_fd(self._old_fd)
            w = self._pipe[1]
            self._pipe = None
            os.close(w)  # wakes the watcher, which closes `r`
        if self._old_handler is not None:
            signal.signal(signal.SIGINT, self._old_handler)
        if self._old_unraisable is not None:
            sys.unraisablehook = self._old_unraisable
            self._old_unraisable = None

    def _on_signal(self, signum, frame) -> None:
        if self.interrupted:
            _write_stderr("flowjax: interrupted again; stopping now\n")
            exit_now()
        self.interrupted = True
        self._raised = KeyboardInterrupt()
        raise self._raised

    def _on_unraisable(self, unraisable) -> None:
        # Our `KeyboardInterrupt`, swallowed where Python cannot propagate it: deliver the
        # same Ctrl-C once more from another thread, a few milliseconds later, when the
        # main thread is back in its own code (a delivery that lands in swallowing code
        # again comes back here). From this thread it would land in this very hook.
        if self._raised is None or unraisable.exc_value is not self._raised:
            (self._old_unraisable or sys.__unraisablehook__)(unraisable)
            return
        while True:
            try:
                self._raised = None
                self.interrupted = False
                threading.Timer(_REDELIVER_AFTER, _thread.interrupt_main, (signal.SIGINT,)).start()
                return
            except KeyboardInterrupt:  # an earlier delivery landed here: schedule it again
                continue

    def _watch(self) -> None:
        assert self._pipe is not None
        r = self._pipe[0]
        try:
            while True:
                try:
                    data = os.read(r, 64)
                except InterruptedError:
                    continue
                if not data:  # the command finished
                    return
                if signal.SIGINT in data:
                    break
            if self._done.wait(self.grace):
                return
            try:
                text = self.farewell()
            except Exception:
                text = "flowjax: interrupted\n"
            _write_stderr(text)
            exit_now()
        finally:
            os.close(r)


# Imported first by `flowjax/__init__.py`, so this runs before JAX loads.
quiet_while_loading()
