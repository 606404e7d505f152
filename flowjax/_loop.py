"""The time loop that every integrator of flowjax runs: a scan over step indices, with or
without checkpointing for reverse mode."""

import equinox as eqx
import jax
import jax.numpy as jnp

# `True`: checkpoint with equinox's default number of stored carries; an `int`: that many;
# `False`: a plain `lax.scan` (forward runs, or short ones whose intermediates fit).
Checkpoint = bool | int


def scan_steps(body, carry, n_steps: int, checkpoint: Checkpoint):
    """`lax.scan` over step indices `0..n_steps-1`, optionally with checkpointing.

    With checkpointing (`equinox.internal.scan(kind="checkpointed")`, the online
    treeverse algorithm that diffrax uses), reverse-mode differentiation stores only a
    few carries and recomputes the rest, and the per-frame outputs are written into
    buffers that are not themselves checkpointed: memory is the output plus
    `O(checkpoints)` carries, instead of every intermediate of every field evaluation.
    """
    ks = jnp.arange(n_steps)
    if checkpoint is False:
        return jax.lax.scan(body, carry, ks)
    checkpoints = None if checkpoint is True else min(int(checkpoint), n_steps)
    return eqx.internal.scan(body, carry, ks, kind="checkpointed", checkpoints=checkpoints)
