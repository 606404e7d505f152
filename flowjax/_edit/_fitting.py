"""Fitting from the editor: [`flowjax.fit`][] in a background thread, with progress, the
preview following the fit, and a cancel that keeps the best parameters found so far."""

import dataclasses
import math
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax

from .._design._fit import (
    BOUNDED_NATIVELY,
    _bound_trees,
    _from_bounded,
    _restore,
    _to_bounded,
    fit,
    parameter_spec,
)
from .._field._base import AbstractField
from .._io._checkpoint import load_checkpoint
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


def field_from_checkpoint(field: AbstractField, fit_kwargs: dict, path: str | Path):
    """The field and loss stored in a [`flowjax.fit`][] checkpoint, for a fit of `field`
    with the keyword arguments `fit_kwargs` (as `Scene.fit_arguments` gives them).

    The checkpoint holds the solver's own variables, which for bounded parameters are
    unconstrained; they are mapped back exactly as `fit` does.
    """
    ck = load_checkpoint(path)
    spec = parameter_spec(field, fit_kwargs.get("params"))
    dyn, static = eqx.partition(field, spec)
    bounds = list(fit_kwargs.get("bounds", ()))
    lower, upper = _bound_trees(dyn, bounds)
    reparameterize = bool(bounds) and fit_kwargs.get("solver") not in BOUNDED_NATIVELY
    z0 = jax.tree.map(_from_bounded, dyn, lower, upper) if reparameterize else dyn
    z = _restore(z0, ck["params"], "parameters")
    params = jax.tree.map(_to_bounded, z, lower, upper) if reparameterize else z
    return eqx.combine(params, static), float(ck["history"][-1]), int(ck["step"])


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

    The fit checkpoints every step into a temporary folder; after each step the
    parameters of the step before are read back from it, so the preview can follow the
    fit and [`FitWorker.cancel`][] can keep the best parameters seen, which for
    solvers whose loss goes up and down (`adam`) need not be the last ones.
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
        overrides.setdefault("checkpoint_every", 1)
        self.kwargs = scene.fit_arguments(**overrides)
        self.kwargs["checkpoint_every"] = 1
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
        with tempfile.TemporaryDirectory(prefix="flowjax-edit-fit-") as tmp:
            checkpoint = Path(tmp) / "checkpoint.npz"
            read = {"step": -1}

            def callback(step: int, loss: float) -> None:
                # The checkpoint now holds the parameters after step - 1.
                if checkpoint.exists():
                    try:
                        field, ck_loss, ck_step = field_from_checkpoint(
                            self.scene.field, self.kwargs, checkpoint
                        )
                    except (OSError, ValueError):
                        field = None
                    if field is not None and ck_step != read["step"]:
                        read["step"] = ck_step
                        self._offer(ck_loss, field)
                if self.on_progress is not None:
                    best = self._best
                    self.on_progress(
                        FitProgress(
                            step,
                            max_steps,
                            float(loss),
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
                sol = fit(
                    self.scene.field,
                    self.scene.targets,
                    callback=callback,
                    checkpoint=checkpoint,
                    **self.kwargs,
                )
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
