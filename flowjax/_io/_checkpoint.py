"""Fit checkpoints: plain arrays in an `.npz`, written atomically, never pickled."""

import json
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_write_bytes

# 2: the problem's fingerprint, the wall time so far and whether the fit had finished.
_VERSION = 2
_READABLE = (1, 2)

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
    """
    import io

    arrays = {f"params_{i}": a for i, a in enumerate(params)}
    arrays.update({f"state_{i}": a for i, a in enumerate(state)})
    arrays["history"] = np.asarray(history, dtype=float)
    meta = {
        "version": _VERSION,
        "solver": solver,
        "step": int(step),
        "n_params": len(params),
        "n_state": len(state),
        "fingerprint": None if fingerprint is None else {k: str(v) for k, v in fingerprint.items()},
        "elapsed": float(elapsed),
        "done": bool(done),
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint written by `save_checkpoint` (with `allow_pickle=False`).

    **Returns:** a dict with `solver`, `step`, `params`, `state`, `history`,
    `fingerprint` (`None` for a checkpoint of version 1, which had none), `elapsed`
    (seconds; 0 for version 1) and `done`.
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
            }
    except (OSError, KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"checkpoint {path} cannot be read: {e}") from e
