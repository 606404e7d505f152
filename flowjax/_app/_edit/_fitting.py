"""Fitting from the editor: [`flowjax.fit`][] in a background thread, with progress, the
preview following the fit, and a cancel that keeps the best parameters found so far."""

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from ..._design._fit import FitStep, fit
from ..._field._base import AbstractField
from .._scene._scene import Scene


@dataclasses.dataclass(frozen=True)
class FitProgress:
    """One report from a running fit.

    - `step`: solver steps done; `max_steps`: the most it will take.
    - `loss`: the loss after `step` steps; `best_loss`: the lowest loss whose parameters
      are known so far (`field`).
    - `field`: the best field so far (`None` until the first step is saved).
    - `seconds`: wall time since the fit started (compilation included).
    """

    step: int
    max_steps: int
    loss: float
    best_loss: float
    field: AbstractField | None
    seconds: float


@dataclasses.dataclass(frozen=True)
class FitOutcome:
    """How a fit from the editor ended.

    - `field`: the field with the lowest loss seen (the starting one if no step helped).
    - `loss`: its loss; `history`: the loss after each step (`history[0]` at the start).
    - `result`, `message`: as [`flowjax.FitSolution`][] (`"cancelled"` when cancelled),
      or `"error"` and the error's message.
    - `steps`: solver steps taken; `seconds`: wall time.
    """

    field: AbstractField
    loss: float
    history: tuple[float, ...]
    result: str
    message: str
    steps: int
    seconds: float


class _Cancelled(KeyboardInterrupt):
    # `fit` ends cleanly on KeyboardInterrupt (result "cancelled"), saving its progress.
    pass


class FitWorker:
    """Run [`flowjax.fit`][] on a scene's targets in a background thread.

    **Arguments:**

    - `scene`: the [`flowjax.Scene`][] to fit (its `fit` lists say what is fitted).
    - `on_progress`: called as `on_progress(FitProgress)` after every step, from the
      worker thread.
    - `on_done`: called as `on_done(FitOutcome)` when the fit ends, from the worker.
    - `overrides`: keyword arguments of `flowjax.fit` that replace the scene's
      (`max_steps=20`, `solver="adam"`, ...).

    After each step `fit`'s callback hands over the current and the best field
    ([`flowjax.FitStep`][]), so the preview can follow the fit and
    [`FitWorker.cancel`][] can keep the best parameters seen, which for solvers whose
    loss goes up and down (`adam`) need not be the last ones.
    """

    def __init__(
        self,
        scene: Scene,
        *,
        on_progress: Callable[[FitProgress], None] | None = None,
        on_done: Callable[[FitOutcome], None] | None = None,
        **overrides: Any,
    ):
        if not scene.fit.parameters:
            raise ValueError(
                "fit: nothing to fit: no primitive has a `fit` list (for example "
                '`fit = ["control_points", "strength"]`)'
            )
        if not scene.targets:
            raise ValueError("fit: nothing to fit to: the scene has no [[targets]]")
        self.scene = scene
        self.on_progress = on_progress
        self.on_done = on_done
        self.kwargs = scene.fit_arguments(**overrides)
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self.outcome: FitOutcome | None = None
        self._best: tuple[float, AbstractField] | None = None

    def start(self) -> "FitWorker":
        """Start the fit in a daemon thread; returns `self`."""
        self._thread = threading.Thread(target=self._run, name="flowjax-fit", daemon=True)
        self._thread.start()
        return self

    def cancel(self) -> None:
        """Ask the fit to stop after the step in progress (the best so far is kept)."""
        self._cancel.set()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout: float | None = None) -> FitOutcome | None:
        """Wait for the fit to end; returns its outcome (`None` on timeout)."""
        if self._thread is not None:
            self._thread.join(timeout)
        return self.outcome

    def run(self) -> FitOutcome:
        """Run the fit in this thread and return its outcome."""
        self._run()
        assert self.outcome is not None
        return self.outcome

    def _offer(self, loss: float, field: AbstractField) -> None:
        if math.isfinite(loss) and (self._best is None or loss < self._best[0]):
            self._best = (loss, field)

    def _run(self) -> None:
        start = time.perf_counter()
        max_steps = int(self.kwargs["max_steps"])

        def callback(s: FitStep) -> None:
            self._offer(s.best_loss, s.best_field)
            if self.on_progress is not None:
                best = self._best
                self.on_progress(
                    FitProgress(
                        s.step,
                        max_steps,
                        float(s.loss),
                        best[0] if best else math.inf,
                        best[1] if best else None,
                        time.perf_counter() - start,
                    )
                )
            if self._cancel.is_set():
                raise _Cancelled

        try:
            if self._cancel.is_set():
                raise _Cancelled
            sol = fit(self.scene.field, self.scene.targets, callback=callback, **self.kwargs)
        except KeyboardInterrupt:  # cancelled before the first step finished
            self.outcome = FitOutcome(
                self.scene.field,
                math.nan,
                (),
                "cancelled",
                "cancelled before the first step",
                0,
                time.perf_counter() - start,
            )
        except (ValueError, RuntimeError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            best = self._best
            self.outcome = FitOutcome(
                best[1] if best else self.scene.field,
                best[0] if best else math.nan,
                (),
                "error",
                first,
                0,
                time.perf_counter() - start,
            )
        else:
            history = tuple(float(x) for x in sol.loss_history)
            self._offer(history[0], self.scene.field)
            if sol.result != "nan":
                self._offer(history[-1], sol.field)
            loss, field = self._best if self._best else (history[-1], sol.field)
            self.outcome = FitOutcome(
                field,
                loss,
                history,
                sol.result,
                sol.message,
                sol.iterations,
                time.perf_counter() - start,
            )
        if self.on_done is not None:
            self.on_done(self.outcome)
