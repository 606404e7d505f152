"""Fit checkpoints: plain arrays in an `.npz`, written atomically, never pickled."""

import json
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_write_bytes

# 2: the problem's fingerprint, the wall time so far and whether the fit had finished.
# 3: restarts: the best parameters so far, their loss, and the restarts taken.
_VERSION = 3
_READABLE = (1, 2, 3)

__all__ = ["atomic_write_bytes", "load_checkpoint", "save_checkpoint"]


def save_checkpoint(
    path: str | Path,
    *,
    solver: str,
    step: int,
    params,
    state,
    history,
    fingerprint: dict[str, str] | None = None,
    elapsed: float = 0.0,
    done: bool = False,
    best=None,
    best_loss: float | None = None,
    restarts: int = 0,
    run_start: int = 0,
) -> None:
    """Save a fit's progress (parameter and solver-state leaves, loss history).

    **Arguments:**

    - `solver`, `step`, `params`, `state`, `history`: the solver's name, the steps
      taken, the leaves of its variables and state, the loss after each step.
    - `fingerprint`: a digest per part of the problem (the scene, the fitted
      parameters' selection and starting values, the targets, the simulated
      interval), which a resumed fit compares with its own.
    - `elapsed`: the wall time of the fit so far, in seconds, earlier runs included.
    - `done`: whether the fit had finished (the solver converged or the targets were
      reached), so that resuming it takes no more steps.
    - `best`, `best_loss`, `restarts`, `run_start`: for fits that restart when they
      stall: the leaves of the best parameters so far and their loss, the restarts
      taken, and the step the current run started at.
    """
    import io

    arrays = {f"params_{i}": a for i, a in enumerate(params)}
    arrays.update({f"state_{i}": a for i, a in enumerate(state)})
    arrays["history"] = np.asarray(history, dtype=float)
    best = [] if best is None else list(best)
    arrays.update({f"best_{i}": a for i, a in enumerate(best)})
    meta = {
        "version": _VERSION,
        "solver": solver,
        "step": int(step),
        "n_params": len(params),
        "n_state": len(state),
        "fingerprint": None if fingerprint is None else {k: str(v) for k, v in fingerprint.items()},
        "elapsed": float(elapsed),
        "done": bool(done),
        "n_best": len(best),
        "best_loss": None if best_loss is None else float(best_loss),
        "restarts": int(restarts),
        "run_start": int(run_start),
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint written by `save_checkpoint` (with `allow_pickle=False`).

    **Returns:** a dict with `solver`, `step`, `params`, `state`, `history`,
    `fingerprint` (`None` for a checkpoint of version 1, which had none), `elapsed`
    (seconds; 0 for version 1), `done`, and (version 3; `None`/0 before) `best`,
    `best_loss`, `restarts` and `run_start`.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta.get("version") not in _READABLE:
                raise ValueError(f"checkpoint {path}: unsupported version {meta.get('version')}.")
            return {
                "solver": meta["solver"],
                "step": meta["step"],
                "params": [z[f"params_{i}"] for i in range(meta["n_params"])],
                "state": [z[f"state_{i}"] for i in range(meta["n_state"])],
                "history": z["history"],
                "fingerprint": meta.get("fingerprint"),
                "elapsed": float(meta.get("elapsed", 0.0)),
                "done": bool(meta.get("done", False)),
                "best": [z[f"best_{i}"] for i in range(meta.get("n_best", 0))] or None,
                "best_loss": meta.get("best_loss"),
                "restarts": int(meta.get("restarts", 0)),
                "run_start": int(meta.get("run_start", 0)),
            }
    except (OSError, KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"checkpoint {path} cannot be read: {e}") from e
