"""Fit checkpoints: plain arrays in an `.npz`, written atomically, never pickled."""

import json
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_write_bytes

_VERSION = 1

__all__ = ["atomic_write_bytes", "load_checkpoint", "save_checkpoint"]


def save_checkpoint(path: str | Path, *, solver: str, step: int, params, state, history) -> None:
    """Save a fit's progress (parameter and solver-state leaves, loss history)."""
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
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint written by `save_checkpoint` (with `allow_pickle=False`)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta.get("version") != _VERSION:
                raise ValueError(f"checkpoint {path}: unsupported version {meta.get('version')}.")
            return {
                "solver": meta["solver"],
                "step": meta["step"],
                "params": [z[f"params_{i}"] for i in range(meta["n_params"])],
                "state": [z[f"state_{i}"] for i in range(meta["n_state"])],
                "history": z["history"],
            }
    except (OSError, KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"checkpoint {path} cannot be read: {e}") from e
