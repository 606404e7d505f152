"""`flowjax.fit`: find the flow that takes particles where the animator says (inverse design).

The fit is a Python loop around one jit-compiled solver step, so it can report progress,
keep the loss history, stop on NaN with the last good parameters, checkpoint, and be
interrupted and resumed, while compiling once.
"""

import hashlib
import inspect
import math
import re
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P, SingleDeviceSharding
from jaxtyping import Array, PyTree

from .._compilation import (
    StoredJit,
    compile_for_storage,
    forget_program,
    load_program,
    memory_key,
    remember,
    save_program,
    structure_key,
)
from .._field._base import AbstractField
from .._misc import checks_as_nan, filter_jit
from .._parallel import AXIS as _AXIS, gather
from ._targets import AbstractRegularizer, AbstractTarget

Solver = Literal[
    "levenberg-marquardt",
    "gauss-newton",
    "dogleg",
    "bfgs",
    "adam",
    "lbfgs",
    "lbfgsb",
    "projected-gradient",
]
LEAST_SQUARES = ("levenberg-marquardt", "gauss-newton", "dogleg")
OPTIMISTIX_MINIMISERS = ("bfgs", "adam")
JAXOPT = ("lbfgs", "lbfgsb", "projected-gradient")
SOLVERS = LEAST_SQUARES + OPTIMISTIX_MINIMISERS + JAXOPT
BOUNDED_NATIVELY = ("lbfgsb", "projected-gradient")

RESULTS = {
    "success": "every target reached within the tolerance",
    "targets_not_reached": "the solver stopped but some target's relative error exceeds the "
    "tolerance",
    "max_steps": "the step limit was reached before every target was reached",
    "nan": "a step produced NaN or inf; the fit stopped with the last good parameters",
    "cancelled": "interrupted; the best parameters so far are kept (and checkpointed)",
    "unresolved": "some particles reached a point where a frame step cannot resolve the flow "
    "(the singular core of a source, sink, dipole or vortex with core_radius 0, or a field "
    "too steep for dt) and were stopped there, so their errors mean nothing; give the "
    "primitive a core radius, or a smaller dt",
    "diverged": "some particles ended further from their target than `runaway_bound` times "
    "its size",
}

Bound = tuple[Callable[[Any], Any], float | None, float | None]


class TargetReport(eqx.Module):
    """The errors of one target after a fit, in scene units.

    - `name`, `rms_error`, `max_error`, `target_size`, `relative_rms_error`.
    - `flagged`: the indices (into the target's `seeds`) of the particles whose advection
      was stopped at a step that could not resolve the flow
      ([`flowjax.ParticleStatus`][] `UNRESOLVED`: a singular core); their distances are
      those of where they were stopped.
    - `runaway`: the indices of the particles whose largest distance exceeds
      `runaway_bound` times `target_size`.
    """

    name: str
    rms_error: float
    max_error: float
    target_size: float
    relative_rms_error: float
    flagged: tuple[int, ...] = ()
    runaway: tuple[int, ...] = ()


class FitStep(eqx.Module):
    """What the `callback` of [`flowjax.fit`][] receives after every solver step.

    - `step`: steps done (those of the runs before a `resume` included); `max_steps`.
    - `loss`: the loss after this step; `best_loss`: the lowest loss so far.
    - `field`: the field at the current parameters; `best_field`: at the best ones (with
      `restarts`, or a solver whose loss goes up and down, they differ).
    - `seconds`: wall time since this call of `fit` started, compilation included.

    Raising `KeyboardInterrupt` from the callback stops the fit as Ctrl-C does (result
    `cancelled`, the progress saved to any `checkpoint`).
    """

    step: int
    max_steps: int
    loss: float
    best_loss: float
    field: AbstractField
    best_field: AbstractField
    seconds: float


def _step_callback(callback: Any) -> Callable[[FitStep], None] | None:
    # `callback(step, loss)`, the form before `FitStep`, still works for one release.
    if callback is None:
        return None
    if not callable(callback):
        raise ValueError(f"fit: `callback` must be callable, got {type(callback).__name__}.")
    try:
        signature = inspect.signature(callback)
    except (TypeError, ValueError):  # a builtin: assume the current form
        return callback
    try:
        signature.bind(None)
        return callback
    except TypeError:
        pass
    try:
        signature.bind(None, None)
    except TypeError:
        raise ValueError("fit: `callback` must take one argument, a flowjax.FitStep.") from None
    warnings.warn(
        "fit: a `callback(step, loss)` of two arguments is deprecated and will not be "
        "called so after the next release: it now receives one flowjax.FitStep "
        "(`s.step`, `s.loss`, `s.field`, ...).",
        DeprecationWarning,
        stacklevel=3,
    )
    return lambda s: callback(s.step, s.loss)


class FitSolution(eqx.Module):
    """What [`flowjax.fit`][] returns.

    - `field`: the fitted field (the whole scene, fixed parts included).
    - `loss_history`: the loss after each accepted step (the first entry is the start).
    - `targets`: a [`flowjax.TargetReport`][] per target.
    - `rms_error`, `max_error`: over all targets' distances (scene units).
    - `target_size`: the size used to make errors relative (the largest target's).
    - `relative_rms_error`: the largest per-target `rms_error / target_size`.
    - `iterations`: solver steps, those of the runs before a `resume` included.
    - `wall_seconds`: the wall time of this call; `total_wall_seconds`: with the runs
      this one resumed from (as stored in the checkpoint).
    - `solver`; `jacobian`: how a least-squares solver formed its Jacobian (`fwd`, `bwd`
      or `matrix-free`: what `jacobian="auto"` chose), else `None`.
    - `num_parameters`, `num_residuals`: the fitted values, and the residuals of a
      least-squares fit (`None` for the other solvers).
    - `result`: one of `success`, `targets_not_reached`, `max_steps`, `nan`,
      `cancelled`, `unresolved` (some target's particles were stopped at a singular
      core: see each target's `flagged`), `diverged` (some particles ended more than
      `runaway_bound` target sizes away: see `runaway`). `message` says what it means,
      naming the targets and particles. Only `success` means the targets were reached.
    - `n_flagged`, `n_runaway` (properties): how many particles, over all targets, are
      in the targets' `flagged` and `runaway`.
    """

    field: AbstractField
    loss_history: np.ndarray
    targets: tuple[TargetReport, ...]
    rms_error: float
    max_error: float
    target_size: float
    relative_rms_error: float
    iterations: int
    wall_seconds: float
    total_wall_seconds: float
    solver: str
    result: str
    message: str
    jacobian: str | None = None
    num_parameters: int = 0
    num_residuals: int | None = None

    @property
    def success(self) -> bool:
        return self.result == "success"

    @property
    def n_flagged(self) -> int:
        """The number of particles, over all targets, stopped at an unresolved step."""
        return sum(len(t.flagged) for t in self.targets)

    @property
    def n_runaway(self) -> int:
        """The number of particles, over all targets, beyond `runaway_bound`."""
        return sum(len(t.runaway) for t in self.targets)

    def report(self) -> dict[str, Any]:
        """A JSON-ready summary (what `flowjax fit` writes as `report.json`)."""
        return {
            "result": self.result,
            "message": self.message,
            "solver": self.solver,
            "jacobian": self.jacobian,
            "num_parameters": self.num_parameters,
            "num_residuals": self.num_residuals,
            "iterations": self.iterations,
            "wall_seconds": self.wall_seconds,
            "total_wall_seconds": self.total_wall_seconds,
            "rms_error": self.rms_error,
            "max_error": self.max_error,
            "target_size": self.target_size,
            "relative_rms_error": self.relative_rms_error,
            "final_loss": float(self.loss_history[-1]),
            "loss_history": [float(x) for x in self.loss_history],
            "n_flagged": self.n_flagged,
            "n_runaway": self.n_runaway,
            "targets": [
                {
                    "name": t.name,
                    "rms_error": t.rms_error,
                    "max_error": t.max_error,
                    "target_size": t.target_size,
                    "relative_rms_error": t.relative_rms_error,
                    "flagged_particles": list(t.flagged),
                    "runaway_particles": list(t.runaway),
                }
                for t in self.targets
            ],
        }


# -- parameter selection and bounds --------------------------------------------------------


def parameter_spec(field: AbstractField, params: Any = None) -> PyTree[bool]:
    """The equinox filter spec of the parameters to fit.

    **Arguments:**

    - `field`: the scene.
    - `params`: `None` (every inexact array), a filter spec (a pytree of bools
      matching `field`, or a prefix of it), or a function `where(field)` returning the
      leaves or sub-trees to fit (a tuple for several), as for `eqx.tree_at`.

    **Returns:** a pytree of bools matching `field`, `True` at the fitted arrays.
    """
    if params is None:
        return jax.tree.map(eqx.is_inexact_array, field)
    if callable(params) and not isinstance(params, eqx.Module):
        base = jax.tree.map(lambda _: False, field)
        try:
            picked = params(base)
        except Exception as e:
            raise ValueError(f"fit: `params` could not select from the scene: {e}") from e
        replace = tuple(True for _ in picked) if isinstance(picked, tuple | list) else True
        spec = eqx.tree_at(params, base, replace=replace)
    else:
        spec = params
    try:
        full = jax.tree.map(
            lambda s, sub: jax.tree.map(lambda x: bool(s) and eqx.is_inexact_array(x), sub),
            spec,
            field,
            is_leaf=lambda x: isinstance(x, bool),
        )
    except ValueError as e:
        raise ValueError(f"fit: `params` does not match the structure of the scene: {e}") from e
    if not any(jax.tree.leaves(full)):
        raise ValueError("fit: `params` selects no inexact array: there is nothing to fit.")
    return full


def _bound_trees(params: PyTree, bounds: Sequence[Bound]) -> tuple[PyTree, PyTree]:
    # Filled on the host: an eager `jnp.full_like` compiles a program per shape (a few
    # tens of milliseconds each before the first step).
    def full(x, value):
        return jnp.asarray(np.full(np.shape(x), value, jnp.dtype(x.dtype)))

    lower = jax.tree.map(lambda x: full(x, -np.inf), params)
    upper = jax.tree.map(lambda x: full(x, np.inf), params)
    for i, b in enumerate(bounds):
        if not (isinstance(b, tuple | list) and len(b) == 3 and callable(b[0])):
            raise ValueError(f"fit: `bounds[{i}]` must be (where, lower, upper), got {b!r}.")
        where, lo, hi = b
        try:
            leaf = where(params)
        except Exception as e:
            raise ValueError(f"fit: `bounds[{i}]` could not select from the scene: {e}") from e
        if leaf is None or not eqx.is_inexact_array(leaf):
            raise ValueError(f"fit: `bounds[{i}]` selects something that is not being fitted.")
        lo = -np.inf if lo is None else float(lo)
        hi = np.inf if hi is None else float(hi)
        if not lo < hi:
            raise ValueError(f"fit: `bounds[{i}]` needs lower < upper, got {lo} and {hi}.")
        if np.any(np.asarray(leaf) < lo) or np.any(np.asarray(leaf) > hi):
            raise ValueError(
                f"fit: the initial value selected by `bounds[{i}]` lies outside [{lo}, {hi}]."
            )
        lower = eqx.tree_at(where, lower, full(leaf, lo))
        upper = eqx.tree_at(where, upper, full(leaf, hi))
    return lower, upper


def _to_bounded(z, lo, hi):
    both = jnp.isfinite(lo) & jnp.isfinite(hi)
    lo_only = jnp.isfinite(lo) & ~jnp.isfinite(hi)
    hi_only = ~jnp.isfinite(lo) & jnp.isfinite(hi)
    safe_lo = jnp.where(jnp.isfinite(lo), lo, 0.0)
    safe_hi = jnp.where(jnp.isfinite(hi), hi, 0.0)
    return jnp.where(
        both,
        safe_lo + (safe_hi - safe_lo) * jax.nn.sigmoid(z),
        jnp.where(
            lo_only,
            safe_lo + jax.nn.softplus(z),
            jnp.where(hi_only, safe_hi - jax.nn.softplus(-z), z),
        ),
    )


def _from_bounded(y, lo, hi):
    y, lo, hi = np.asarray(y, float), np.asarray(lo, float), np.asarray(hi, float)
    width = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    eps = 1e-6 * np.maximum(width, 1.0)
    yc = np.clip(y, lo + eps, hi - eps)
    with np.errstate(all="ignore"):
        frac = (yc - lo) / width
        logit = np.log(frac) - np.log1p(-frac)
        sp_inv_lo = np.log(np.expm1(np.maximum(yc - lo, 1e-12)))
        sp_inv_hi = -np.log(np.expm1(np.maximum(hi - yc, 1e-12)))
    out = np.where(
        np.isfinite(lo) & np.isfinite(hi),
        logit,
        np.where(np.isfinite(lo), sp_inv_lo, np.where(np.isfinite(hi), sp_inv_hi, y)),
    )
    # Put on the device as it is (an eager `jnp.asarray` converts in a program per shape).
    return jax.device_put(out.astype(jax.dtypes.canonicalize_dtype(out.dtype)))


# -- the problem -----------------------------------------------------------------------------


class _Problem(eqx.Module):
    static: PyTree
    targets: tuple[AbstractTarget, ...]
    regularizers: tuple[AbstractRegularizer, ...]
    lower: PyTree
    upper: PyTree
    t0: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    n_steps: int = eqx.field(static=True)
    reparameterize: bool = eqx.field(static=True)
    # Forward-mode Jacobians cannot pass a checkpointed scan; reverse mode wants one when
    # the stored intermediates would be large (`_checkpoint_pays`).
    checkpoint: bool = eqx.field(static=True)
    # Every target's seeds, each distinct set once (targets often share their seeds: a
    # path and a bucket for the same water), advected as one batch; `blocks[i]` is the
    # slice of target `i`.
    seeds: Array | None = None
    blocks: tuple[tuple[int, ...], ...] | None = eqx.field(static=True, default=None)
    # With a mesh (a data-parallel fit, `_sharded_seed_plan`), `seeds` is split over its
    # devices, each target's padded to a multiple of their count; `blocks[i]` is then
    # `(column, per_device, n)`: target `i`'s `per_device` particles start at `column` of
    # each device's share, and its first `n` (of `per_device` times the devices) are real.
    mesh: Mesh | None = eqx.field(static=True, default=None)
    # The residual-indexed leaves of a solver's state (leading dimension `rows`, the
    # padded residual count) are split over the devices at the programs' boundaries, the
    # rest replicated (`None`: all replicated; see `_rows_to_split`).
    rows: int | None = eqx.field(static=True, default=None)

    def params(self, z: PyTree) -> PyTree:
        if not self.reparameterize:
            return z
        return jax.tree.map(_to_bounded, z, self.lower, self.upper)

    def field(self, z: PyTree) -> AbstractField:
        return eqx.combine(self.params(z), self.static)

    def frame_times(self, dtype) -> Array:
        return self.t0 + self.dt * jnp.arange(self.n_steps + 1, dtype=dtype)

    def offsets(self, field: AbstractField) -> list[tuple[Array, Array]]:
        """Each target's offsets and the `ParticleStatus` of its particles."""
        from .._advect._advect import advect_with_status

        # Particles whose step cannot resolve the flow (a singular core) are stopped
        # there, with derivatives that stay finite, and reported after the fit.
        if self.seeds is not None:
            traj_all, status_all = advect_with_status(
                field, self.seeds, self.t0, self.dt, self.n_steps, checkpoint=self.checkpoint
            )
            parts = [(traj_all[:, a:b], status_all[a:b]) for a, b in self.blocks]
        else:
            parts = [
                advect_with_status(
                    field, tgt.seeds, self.t0, self.dt, self.n_steps, checkpoint=self.checkpoint
                )
                for tgt in self.targets
            ]
        out = []
        for tgt, (traj, status) in zip(self.targets, parts):
            out.append((tgt.offsets(traj, self.frame_times(traj.dtype)), status))
        return out

    def residuals(self, z: PyTree) -> Array:
        return self.residuals_and_summary(z)[0]

    def loss(self, z: PyTree) -> Array:
        r = self.residuals(z)
        return jnp.sum(r * r)

    def summary(self, z: PyTree) -> tuple:
        """`(loss, rms, max, status, particle_max)`: the loss, each target's rms and
        largest distance, and per target the `ParticleStatus` and the largest distance
        of each of its particles."""
        return self.residuals_and_summary(z)[1]

    def residuals_and_summary(self, z: PyTree) -> tuple[Array, tuple]:
        """The residuals and the summary from one advection of the particles."""
        # Jitted: a fit traces it once, and its Jacobian and the solver's step transform
        # that trace instead of running this Python again (0.3-0.4 s a trace, cold).
        return _residuals_and_summary(self, z)

    def _residuals_and_summary(self, z: PyTree) -> tuple[Array, tuple]:
        if self.mesh is not None:
            return self._split_residuals_and_summary(z)
        field = self.field(z)
        offsets = self.offsets(field)
        parts = []
        loss = jnp.zeros((), jax.tree.leaves(z)[0].dtype)
        rms, big, statuses, per_particle = [], [], [], []
        for tgt, (off, status) in zip(self.targets, offsets):
            # weight * mean over distances of distance^2 = sum of these squared.
            parts.append(math.sqrt(tgt.weight / off.shape[0]) * off.reshape(-1))
            d2 = jnp.sum(off * off, axis=-1)
            loss = loss + tgt.weight * jnp.mean(d2)
            rms.append(jnp.sqrt(jnp.mean(d2)))
            big.append(jnp.sqrt(jnp.max(d2)))
            n = tgt.seeds.shape[0]
            rows = jnp.asarray(tgt.particle_of_rows(d2.shape[0]), jnp.int32)
            worst = jax.ops.segment_max(d2, rows, num_segments=n)
            per_particle.append(jnp.sqrt(jnp.maximum(worst, 0.0)))
            statuses.append(status)
        for reg in self.regularizers:
            r = reg.residuals(field)
            parts.append(math.sqrt(reg.weight / max(r.size, 1)) * r)
            loss = loss + reg.weight * jnp.sum(r * r) / max(r.size, 1)
        summary = (loss, jnp.stack(rms), jnp.stack(big), tuple(statuses), tuple(per_particle))
        return jnp.concatenate(parts), summary

    def _split_residuals_and_summary(self, z: PyTree) -> tuple[Array, tuple]:
        """`_residuals_and_summary` with the particles split over the devices of `mesh`.

        The residuals are laid out device by device: each device's particles' rows, of
        every target, then its share of the regularizers' (zero-padded) residuals, so the
        vector splits evenly along the mesh and each device computes its own part, and
        the sums over particles (the loss, `J^T r`, `J^T J`, Jacobian-vector products)
        become reductions across devices. A padded particle's rows are zero. The loss,
        the summary and the solver's steps are the unsplit ones, in another order of
        summation.
        """
        from .._advect._advect import advect_with_status

        mesh, parts = self.mesh, _AXIS
        d = mesh.shape[parts]
        field = self.field(z)
        width = self.seeds.shape[0] // d
        # Each device advects its own particles in a `shard_map`, as `flowjax.parallel`
        # does. Left to XLA's partitioner (the rest of this function is), the advection
        # of 4000 particles over 30 frames ran 27-31 times slower on two CPU processes
        # than in a `shard_map`, and the fit's Jacobian 6 times (measured, gloo).
        dyn, fixed = eqx.partition(field, eqx.is_array)

        def advect_own(dyn, x):
            f = eqx.combine(dyn, fixed)
            return advect_with_status(
                f, x, self.t0, self.dt, self.n_steps, checkpoint=self.checkpoint
            )

        traj, status = jax.shard_map(
            advect_own,
            mesh=mesh,
            in_specs=(P(), P(parts)),
            out_specs=(P(None, parts), P(parts)),
            check_vma=False,
        )(dyn, self.seeds)
        frames = traj.shape[0]
        times = self.frame_times(traj.dtype)
        traj = _split(traj.reshape(frames, d, width, 3), mesh, P(None, parts))
        status = _split(status.reshape(d, width), mesh, P(parts))
        seeds = _split(self.seeds.reshape(d, width, 3), mesh, P(parts))
        pieces = []
        loss = jnp.zeros((), jax.tree.leaves(z)[0].dtype)
        rms, big, statuses, per_particle = [], [], [], []
        for tgt, (column, k, n) in zip(self.targets, self.blocks):
            n_pad = d * k
            own = slice(column, column + k)
            # The target with its padded seeds (`particle_of_rows` counts them).
            padded = eqx.tree_at(lambda t: t.seeds, tgt, seeds[:, own].reshape(n_pad, 3))
            off = padded.offsets(traj[:, :, own].reshape(frames, n_pad, 3), times)
            owners = np.asarray(padded.particle_of_rows(off.shape[0]))
            per = off.shape[0] // n_pad
            counts = np.bincount(owners, minlength=n_pad)
            if per * n_pad != off.shape[0] or counts.shape != (n_pad,) or np.any(counts != per):
                raise ValueError(
                    f"fit: with `mesh`, every particle of target {tgt.name!r} must own as "
                    "many rows of its offsets as the others (`particle_of_rows`)."
                )
            if np.array_equal(owners, np.arange(owners.size) % n_pad):  # particles fastest
                by_particle = jnp.swapaxes(off.reshape(per, n_pad, -1), 0, 1)
            else:
                by_particle = off[np.argsort(owners, kind="stable")].reshape(n_pad, per, -1)
            real = np.arange(n_pad) < n
            by_particle = _split(jnp.where(real[:, None, None], by_particle, 0.0), mesh, P(parts))
            d2 = jnp.sum(by_particle * by_particle, axis=-1)  # (n_pad, per)
            count = per * n  # the real rows, as unsplit
            total = jnp.sum(d2)
            loss = loss + tgt.weight * total / count
            rms.append(jnp.sqrt(total / count))
            big.append(jnp.sqrt(jnp.max(d2)))
            per_particle.append(jnp.sqrt(jnp.maximum(jnp.max(d2, axis=1), 0.0))[:n])
            statuses.append(status[:, own].reshape(n_pad)[:n])
            pieces.append((math.sqrt(tgt.weight / count) * by_particle).reshape(d, -1))
        for reg in self.regularizers:
            r = reg.residuals(field).reshape(-1)
            size = max(r.size, 1)
            loss = loss + reg.weight * jnp.sum(r * r) / size
            r = math.sqrt(reg.weight / size) * r
            r = jnp.concatenate([r, jnp.zeros((-r.size) % d, r.dtype)]).reshape(d, -1)
            pieces.append(_split(r, mesh, P(parts)))
        residuals = _split(jnp.concatenate(pieces, axis=1).reshape(-1), mesh, P(parts))
        summary = (loss, jnp.stack(rms), jnp.stack(big), tuple(statuses), tuple(per_particle))
        return residuals, self.layout.replicated(summary)

    @property
    def layout(self) -> "_Layout":
        return _Layout(self.mesh, self.rows)


class _Layout(eqx.Module):
    """How a fit's programs lay out what crosses their boundaries over `mesh` (nothing
    to do without one): see `_Problem.mesh` and `_Problem.rows`."""

    mesh: Mesh | None = eqx.field(static=True, default=None)
    rows: int | None = eqx.field(static=True, default=None)

    def replicated(self, tree: PyTree) -> PyTree:
        """`tree`'s arrays replicated over the mesh (as they leave a program)."""
        if self.mesh is None:
            return tree
        return jax.tree.map(lambda x: _split(x, self.mesh, P()), tree)

    def by_rows(self, tree: PyTree) -> PyTree:
        """`tree`'s arrays split along their leading dimension (residuals, Jacobians)."""
        if self.mesh is None:
            return tree
        return jax.tree.map(lambda x: _split(x, self.mesh, P(_AXIS)), tree)

    def state_spec(self, x) -> P:
        """How a solver state's leaf `x` is laid out between programs: split if it is
        indexed by residual (its leading dimension is `rows`), else replicated."""
        if self.rows is not None and x.ndim >= 1 and x.shape[0] == self.rows:
            return P(_AXIS)
        return P()

    def state(self, leaves: list) -> list:
        """A solver state's leaves laid out as `state_spec` says (as they leave a program)."""
        if self.mesh is None:
            return leaves
        return [_split(x, self.mesh, self.state_spec(x)) for x in leaves]

    def structs(self, tree: PyTree, spec: Callable[[Any], P]) -> PyTree:
        """Shapes to lower a program for, with the layout `spec(leaf)` on the mesh."""
        if self.mesh is None:
            return tree
        return jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(
                x.shape, x.dtype, weak_type=x.weak_type, sharding=NamedSharding(self.mesh, spec(x))
            ),
            tree,
        )


def _split(x, mesh: Mesh, spec: P):
    # Inside a trace: the layout XLA's partitioner keeps for `x` (a hint that fixes the
    # layout where it leaves the program).
    if not eqx.is_array(x):
        return x
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


@filter_jit
def _residuals_and_summary(problem: _Problem, z: PyTree) -> tuple[Array, tuple]:
    return problem._residuals_and_summary(z)


# One reverse-mode row of a fit's Jacobian costs about two forward-mode columns: measured
# by `flowjax bench --suite design` (its "jacobian" rows) on the keyframed scene with 6,
# 40 and 64 control points (24, 160 and 256 parameters against 120 residuals), forward
# mode ran at 11-20x, 1.45-2.7x and 0.92-1.01x the speed of reverse mode (three runs).
REVERSE_ROW_COST = 2.0
# A dense Jacobian beyond this (and the solver's factorization of it, as large again) is
# not formed: matrix-free steps need only Jacobian-vector products.
DENSE_JACOBIAN_BYTES = 2**30


def choose_jacobian(n_par: int, n_res: int, itemsize: int = 4) -> str:
    """What `jacobian="auto"` picks for a least-squares fit of `n_par` parameters and
    `n_res` residuals: `fwd` (one forward-mode column per parameter) unless the `n_res`
    reverse-mode rows cost less at `REVERSE_ROW_COST` columns each (`bwd`), and
    `matrix-free` only when the dense Jacobian would pass `DENSE_JACOBIAN_BYTES`
    (matrix-free steps were slower, or made no progress, in every measured case: see
    docs/performance.md)."""
    if n_par * n_res * itemsize > DENSE_JACOBIAN_BYTES:
        return "matrix-free"
    return "fwd" if n_par <= REVERSE_ROW_COST * n_res else "bwd"


def _optimistix_solver(name: str, rtol: float, atol: float, learning_rate: float, matrix_free):
    import lineax as lx
    import optimistix as optx

    if name == "levenberg-marquardt":
        if matrix_free:
            return optx.LevenbergMarquardt(rtol, atol, linear_solver=lx.Normal(lx.CG(rtol, atol)))
        return optx.LevenbergMarquardt(rtol, atol)
    if name == "gauss-newton":
        ls = lx.LSMR(rtol, atol) if matrix_free else lx.AutoLinearSolver(well_posed=None)
        return optx.GaussNewton(rtol, atol, linear_solver=ls)
    if name == "dogleg":
        return optx.Dogleg(rtol, atol)
    if name == "bfgs":
        return optx.BFGS(rtol, atol)
    if name == "adam":
        import optax

        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol, atol)
    raise AssertionError(name)


class _SolverChoice(NamedTuple):
    # `name`: what the report and checkpoints call it (the string given, or the class's
    # name); `kind`: "least_squares", "minimiser" or "jaxopt"; `make`: builds the
    # optimistix solver (`None` for jaxopt's, built around the loss); `key`: what the
    # stored programs are keyed by.
    name: str
    kind: str
    make: Callable[[], Any] | None
    key: Any


def _as_solver(solver: Any, rtol: float, atol: float, learning_rate: float, jacobian: str):
    """`fit`'s `solver`: a name, an optimistix solver object or an optax optimizer."""
    if isinstance(solver, str):
        if solver not in SOLVERS:
            raise ValueError(
                f"fit: unknown `solver` {solver!r}; choose one of {', '.join(SOLVERS)}, or "
                "pass an optimistix solver or an optax optimizer."
            )
        kind = (
            "least_squares"
            if solver in LEAST_SQUARES
            else "minimiser"
            if solver in OPTIMISTIX_MINIMISERS
            else "jaxopt"
        )
        if kind == "jaxopt":
            return _SolverChoice(solver, kind, None, solver)
        config = (solver, float(rtol), float(atol), float(learning_rate), jacobian == "matrix-free")
        return _SolverChoice(solver, kind, lambda: _optimistix_solver(*config), config)
    import optax
    import optimistix as optx

    if isinstance(solver, optax.GradientTransformation):
        # An optax optimizer is run as optimistix runs one, to `rtol`/`atol`.
        solver = optx.OptaxMinimiser(solver, rtol, atol)
    if isinstance(solver, optx.AbstractLeastSquaresSolver):
        kind = "least_squares"
    elif isinstance(solver, optx.AbstractMinimiser):
        kind = "minimiser"
    else:
        raise ValueError(
            f"fit: `solver` must be one of {', '.join(SOLVERS)}, an optimistix least-squares "
            f"solver or minimiser, or an optax optimizer; got {type(solver).__name__}."
        )
    # The stored programs are keyed by the solver's structure and every value it holds
    # (an array in it, a learning rate say, is a constant of the programs).
    values = jax.tree.map(lambda a: np.asarray(a).tolist() if eqx.is_array(a) else a, solver)
    key = ("object", values, jacobian == "matrix-free")
    return _SolverChoice(type(solver).__name__, kind, lambda: solver, key)


def _import_jaxopt():
    with warnings.catch_warnings():
        # jaxopt announces at import that it is no longer developed; it still works.
        warnings.simplefilter("ignore", DeprecationWarning)
        import jaxopt
        import jaxopt.projection
    return jaxopt


def _residual_fn(z, problem: "_Problem"):
    # The summary rides along as the solver's auxiliary output: a least-squares solver's
    # state holds the one of its accepted parameters, with no second advection.
    return problem.residuals_and_summary(z)


def _fixed_residuals(r, jac_leaves, summary):
    """A residual function for the solver's step whose value is `(r, summary)` and whose
    derivative is the product with `jac_leaves` (one per parameter array, each of shape
    `r.shape + leaf.shape`): the residuals and the Jacobian at the trial parameters,
    which the Jacobian program computed (see `_StoredGaussNewton`)."""

    @jax.custom_jvp
    def residuals(z):
        return r, summary

    @residuals.defjvp
    def jvp(primals, tangents):
        (dz,) = tangents
        dr = sum(jnp.tensordot(j, d, axes=d.ndim) for j, d in zip(jac_leaves, jax.tree.leaves(dz)))
        return (r, summary), (dr, jax.tree.map(_zero_tangent, summary))

    return lambda z, args: residuals(z)


_LEAST_SQUARES_FNS = (_residual_fn,)


def _zero_tangent(x):
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, jax.dtypes.float0)


def _loss_fn(z, problem: "_Problem"):
    return problem.loss(z), None


_TAGS = frozenset()


# The errors at given parameters, traced with flowjax's value checks as NaN
# (`checks_as_nan`), which the fit handles as a failed step: without host callbacks, JAX's
# persistent compilation cache keeps the program.
@eqx.filter_jit
def _summary(problem, z):
    with checks_as_nan():
        return problem.summary(z)


@eqx.filter_jit
def _checked_summary(problem, z):
    # With the checks raising: run only to name what made a loss non-finite.
    return problem.summary(z)


_PROGRAMS: dict[Any, dict[str, Any]] = {}
_STATE_PARTS: dict[Any, dict[str, tuple]] = {}


def _signature(leaves) -> str:
    # The shapes and dtypes of a solver state's array leaves (arrays or tracers).
    text = ";".join(f"{jnp.dtype(x.dtype).str}{tuple(x.shape)}" for x in leaves)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class _StoredPrograms:
    """What the stored solvers share: the problem as flat array leaves, the key of its
    structure (`flowjax._compilation`), this process's programs for problems of that
    structure (a second fit of the scene, with other values, reuses them), and the
    solver states' structures by the shapes of their array leaves (a state may change its
    structure after the first step: the Jacobian's closed-over values), learned when a
    program is traced."""

    def __init__(self, make_solver, problem, z0, parts: tuple, layout: "_Layout | None"):
        # The solver is built inside each trace: arrays it holds (a learning rate) are then
        # part of the program, not values it closes over (which a stored program cannot
        # keep), and a stored program needs none (building one runs a few small eager
        # computations, 0.2 s in a new process).
        self._make_solver = make_solver
        self.problem = problem
        # With a mesh, the programs' inputs and outputs are laid out over it.
        self.layout = _Layout() if layout is None else layout
        p_dyn, self.p_static = eqx.partition(problem, eqx.is_array)
        self.p_leaves, self.p_def = jax.tree.flatten(p_dyn)
        z_leaves, self.z_def = jax.tree.flatten(z0)
        parts = (*parts, problem, self.z_def, z_leaves)
        # A data-parallel fit's programs are this process's only: they are compiled for
        # its mesh, and every process of a multi-process run holds its own.
        self.key = None if self.layout.mesh is not None else structure_key(*parts)
        self.programs_key = memory_key(*parts)
        self.programs = _PROGRAMS.setdefault(self.programs_key, {})
        self.state_parts: dict[str, tuple] = _STATE_PARTS.setdefault(self.programs_key, {})

    @property
    def solver(self):
        return self._make_solver()

    def _problem_and_z(self, p_leaves, z_leaves):
        problem = eqx.combine(jax.tree.unflatten(self.p_def, p_leaves), self.p_static)
        return problem, jax.tree.unflatten(self.z_def, z_leaves)

    def _flat_state(self, state):
        s_dyn, s_static = eqx.partition(state, eqx.is_array)
        s_leaves, s_def = jax.tree.flatten(s_dyn)
        self.state_parts[_signature(s_leaves)] = (s_def, s_static)
        return s_leaves


class _StoredOptx(_StoredPrograms):
    """An optimistix solver's `init` and `step` as two programs of flat array leaves,
    loaded from the stored programs (`flowjax._compilation`) when a problem of the same
    structure was compiled before: a second fit of a scene starts without tracing.
    Used for the minimisers and the matrix-free least-squares solvers.

    The solver state is held as its array leaves; its structure lives in the programs.
    """

    def __init__(self, config, make_solver, fn, problem, z0, options, layout=None):
        self.fn, self.options = fn, options
        parts = ("fit-optimistix", config, fn.__name__, options)
        super().__init__(make_solver, problem, z0, parts, layout)

    def _init_flat(self, p_leaves, z_leaves):
        problem, z = self._problem_and_z(p_leaves, z_leaves)
        with checks_as_nan():
            f_struct, aux_struct = jax.eval_shape(lambda z: self.fn(z, problem), z)
            state = self.solver.init(self.fn, z, problem, self.options, f_struct, aux_struct, _TAGS)
            # A Gauss-Newton solver's first step evaluates the starting parameters (and
            # returns them): the summary comes from it, and this program advects nothing.
            summary = None if self.fn in _LEAST_SQUARES_FNS else problem.summary(z)
        return self.layout.state(self._flat_state(state)), summary

    def _step_flat(self, p_leaves, z_leaves, s_leaves):
        problem, z = self._problem_and_z(p_leaves, z_leaves)
        s_def, s_static = self.state_parts[_signature(s_leaves)]
        state = eqx.combine(jax.tree.unflatten(s_def, s_leaves), s_static)
        fn, options = self.fn, self.options
        with checks_as_nan():
            solver = self.solver
            z, state, _ = solver.step(fn, z, problem, options, state, _TAGS)
            done, _ = solver.terminate(fn, z, problem, options, state, _TAGS)
            # A Gauss-Newton state keeps the residual function's output at its accepted
            # parameters (`_residual_fn`: with the summary); a minimiser's does not.
            aux = getattr(state, "aux", None)
            summary = aux if fn in _LEAST_SQUARES_FNS and aux is not None else problem.summary(z)
        z_leaves, s_leaves = jax.tree.leaves(z), self._flat_state(state)
        return (
            self.layout.replicated(z_leaves),
            self.layout.state(s_leaves),
            self.layout.replicated(done),
            self.layout.replicated(summary),
        )

    def _learn_state(self, p_leaves, z_leaves, signature: str) -> None:
        # The structure of a state whose programs were loaded, not traced: trace (without
        # compiling) init, then steps, until a state of this signature comes out.
        s_leaves = jax.eval_shape(self._init_flat, p_leaves, z_leaves)[0]
        for _ in range(3):
            if signature in self.state_parts:
                return
            s_leaves = jax.eval_shape(self._step_flat, p_leaves, z_leaves, s_leaves)[1]
        raise AssertionError("fit: the solver state's structure keeps changing.")

    def _run(self, which: str, *args):
        if which == "step":  # one program per structure of the state
            which = f"step-{_signature(args[2])}"
        program = self.programs.get(which)
        if program is not None:
            return program(*args)
        key = None if self.key is None else f"{self.key}-{which}"
        found = load_program(key)
        if found is not None:
            try:
                out = found[0](*args)
            except Exception:  # stored by another build of XLA, say: compile anew
                forget_program(key)
            else:
                self.programs[which] = found[0]
                return out
        if which != "init" and which[5:] not in self.state_parts:
            self._learn_state(args[0], args[1], which[5:])
        flat = self._init_flat if which == "init" else self._step_flat
        program = compile_for_storage(jax.jit(flat).lower(*args))
        save_program(key, program)
        self.programs[which] = program
        return program(*args)

    def init(self, z):
        z_leaves = jax.tree.leaves(z)
        s_leaves, summary = self._run("init", self.p_leaves, z_leaves)
        if summary is None:  # a Gauss-Newton solver: its first step is the evaluation
            z_first, s_leaves, _, summary = self._run("step", self.p_leaves, z_leaves, s_leaves)
            if not all(np.array_equal(a, b) for a, b in zip(z_first, z_leaves)):
                raise AssertionError("fit: the solver's first step moved the parameters.")
        return s_leaves, summary

    def summary(self, z):
        """The summary at `z` as the steps compute it (for a Gauss-Newton solver, from the
        same program: a resumed fit reports what an uninterrupted one does, bit for bit)."""
        if self.fn in _LEAST_SQUARES_FNS:
            return self.init(z)[1]
        return _summary(self.problem, z)

    def step(self, z, s_leaves):
        out = self._run("step", self.p_leaves, jax.tree.leaves(z), s_leaves)
        z_leaves, s_leaves, done, summary = out
        return jax.tree.unflatten(self.z_def, z_leaves), s_leaves, done, summary


class _StoredGaussNewton(_StoredPrograms):
    """A Gauss-Newton-type solver (Levenberg-Marquardt, Gauss-Newton, dogleg) whose dense
    Jacobian is a program of its own.

    A step is two programs: `jac`, the residuals, their Jacobian (forward mode, one scan
    carrying the primal and every tangent; or reverse mode) and the summary at the trial
    parameters; and `step`, optimistix's update given them, through a residual function
    that returns those values and whose derivative is the product with that Jacobian
    (`_fixed_residuals`; optimistix evaluates the function once per step, at the trial
    parameters). The two compile at once on two threads, and the solver's `init`, which
    traces its residual function to learn the state's structure, traces no advection.
    Programs are kept as `_StoredOptx` keeps its own (`flowjax._compilation`).
    """

    def __init__(self, config, make_solver, problem, z0, mode: str, layout=None):
        self.mode = mode
        parts = ("fit-gauss-newton", config, mode)
        super().__init__(make_solver, problem, z0, parts, layout)
        # The Jacobian program depends on the problem and the mode, not on the solver:
        # Levenberg-Marquardt, Gauss-Newton and dogleg fits of one problem share it.
        parts = ("fit-jacobian", mode, problem, self.z_def, jax.tree.leaves(z0))
        self.jac_key = None if self.layout.mesh is not None else structure_key(*parts)
        self.jac_programs = _PROGRAMS.setdefault(memory_key(*parts), {})
        # Where the trial parameters sit among a state's leaves, per state signature.
        self.y_index: dict[str, list[int]] = {}

    def _jac_flat(self, p_leaves, y_leaves):
        problem, y = self._problem_and_z(p_leaves, y_leaves)

        def with_aux(y):
            r, summary = problem.residuals_and_summary(y)
            return r, (r, summary)

        transform = jax.jacfwd if self.mode == "fwd" else jax.jacrev
        with checks_as_nan():
            jac, (r, summary) = transform(with_aux, has_aux=True)(y)
        return self.layout.by_rows(r), self.layout.by_rows(jax.tree.leaves(jac)), summary

    def _init_flat(self, p_leaves, z_leaves, r, jac_leaves, summary):
        problem, z = self._problem_and_z(p_leaves, z_leaves)
        fn = _fixed_residuals(r, jac_leaves, summary)
        with checks_as_nan():
            f_struct, aux_struct = jax.eval_shape(lambda z: fn(z, problem), z)
            state = self.solver.init(fn, z, problem, {"jac": "fwd"}, f_struct, aux_struct, _TAGS)
        return self.layout.state(self._flat_state(state))

    def _step_flat(self, p_leaves, z_leaves, s_leaves, r, jac_leaves, summary):
        problem, z = self._problem_and_z(p_leaves, z_leaves)
        s_def, s_static = self.state_parts[_signature(s_leaves)]
        state = eqx.combine(jax.tree.unflatten(s_def, s_leaves), s_static)
        fn, options = _fixed_residuals(r, jac_leaves, summary), {"jac": "fwd"}
        with checks_as_nan():
            solver = self.solver
            z, state, _ = solver.step(fn, z, problem, options, state, _TAGS)
            done, _ = solver.terminate(fn, z, problem, options, state, _TAGS)
        # The state keeps the summary of the parameters it accepted.
        z_leaves, s_leaves = jax.tree.leaves(z), self._flat_state(state)
        return (
            self.layout.replicated(z_leaves),
            self.layout.state(s_leaves),
            self.layout.replicated(done),
            self.layout.replicated(state.aux),
        )

    def _jac_out(self):
        """The shapes of the Jacobian program's outputs (stored with the program)."""
        jac_out = self._store("jac-out")["jac-out"]
        r, jac, summary = jax.tree.unflatten(
            jac_out[0],
            [jax.ShapeDtypeStruct(s, d, weak_type=w) for s, d, w in jac_out[1]],
        )
        # With a mesh, laid out as `_jac_flat` leaves them.
        structs = self.layout.structs
        return (
            structs(r, lambda x: P(_AXIS)),
            structs(jac, lambda x: P(_AXIS)),
            structs(summary, lambda x: P()),
        )

    def _state_structs(self, s_leaves):
        return self.layout.structs(s_leaves, self.layout.state_spec)

    def _store(self, which: str) -> dict:
        return self.jac_programs if which in ("jac", "jac-out") else self.programs

    def _key(self, which: str) -> str | None:
        base = self.jac_key if which == "jac" else self.key
        return None if base is None else f"{base}-{which}"

    def _load(self, which: str):
        found = load_program(self._key(which))
        if found is None:
            return None
        if which == "jac":
            self.jac_programs["jac-out"] = found[1]
        return found[0]

    def _compile(self, which: str, lowered, meta=None):
        program = compile_for_storage(lowered)
        save_program(self._key(which), program, meta)
        self._store(which)[which] = program
        return program

    def _call(self, which: str, *args):
        # This process's program, else a stored one (compiled anew if it fails to run).
        program = self._store(which).get(which)
        if program is None:
            program = self._load(which)
            if program is not None:
                try:
                    out = program(*args)
                except Exception:  # stored by another build of XLA, say
                    forget_program(self._key(which))
                else:
                    self._store(which)[which] = program
                    return out
            self._prepare(which, args)
            program = self._store(which)[which]
        return program(*args)

    def _prepare(self, which: str, args) -> None:
        # Compile `which` (and, for the first call, the others with it: the Jacobian on
        # a second thread while this one traces and compiles the init and step).
        p_leaves, z_leaves = args[0], args[1]
        worker = None
        if "jac-out" not in self.jac_programs:
            traced = jax.jit(self._jac_flat).trace(p_leaves, z_leaves)
            out = traced.out_info
            leaves, treedef = jax.tree.flatten(out)
            meta = (
                treedef,
                [(tuple(x.shape), jnp.dtype(x.dtype).str, bool(x.weak_type)) for x in leaves],
            )
            self.jac_programs["jac-out"] = meta
            lowered = traced.lower()
            # A daemon: an interrupted fit does not wait for it (its program is kept).
            worker = threading.Thread(
                target=self._compile, args=("jac", lowered, meta), daemon=True
            )
            worker.start()
        jac_out = self._jac_out()
        try:
            if which == "init" or which == "jac":
                if "init" not in self.programs and self._load_into("init") is None:
                    lowered = jax.jit(self._init_flat).lower(p_leaves, z_leaves, *jac_out)
                    self._compile("init", lowered)
                s_struct = jax.eval_shape(self._init_flat, p_leaves, z_leaves, *jac_out)
                s_struct = self._state_structs(s_struct)
                which_step = f"step-{_signature(s_struct)}"
                if which_step not in self.programs and self._load_into(which_step) is None:
                    lowered = jax.jit(self._step_flat).lower(p_leaves, z_leaves, s_struct, *jac_out)
                    self._compile(which_step, lowered)
            else:  # a step of a state structure not met before
                if which[5:] not in self.state_parts:
                    self._learn_state(p_leaves, z_leaves, which[5:])
                self._compile(which, jax.jit(self._step_flat).lower(*args))
        except BaseException as e:
            # Ctrl-C ends a command within two seconds (the compile goes on in its daemon
            # thread); any other error waits for it, so no compile outlives the process.
            if worker is not None and not isinstance(e, KeyboardInterrupt):
                worker.join()
            raise
        if worker is not None:
            worker.join()
        if which == "jac" and "jac" not in self.jac_programs:
            if self._load_into("jac") is None:
                self._compile("jac", jax.jit(self._jac_flat).lower(p_leaves, z_leaves))

    def _load_into(self, which: str):
        program = self._load(which)
        if program is not None:
            self._store(which)[which] = program
        return program

    def _learn_state(self, p_leaves, z_leaves, signature: str) -> None:
        jac_out = self._jac_out()
        s_leaves = jax.eval_shape(self._init_flat, p_leaves, z_leaves, *jac_out)
        for _ in range(3):
            if signature in self.state_parts:
                return
            s_leaves = jax.eval_shape(self._step_flat, p_leaves, z_leaves, s_leaves, *jac_out)[1]
        raise AssertionError("fit: the solver state's structure keeps changing.")

    def _trial(self, z_leaves, s_leaves):
        # The state's trial parameters (where the solver evaluates next), as leaves.
        sig = _signature(s_leaves)
        if sig not in self.y_index:
            if sig not in self.state_parts:
                self._learn_state(self.p_leaves, z_leaves, sig)
            s_def, s_static = self.state_parts[sig]
            state = eqx.combine(jax.tree.unflatten(s_def, list(range(len(s_leaves)))), s_static)
            self.y_index[sig] = list(jax.tree.leaves(state.y_eval))
        return [s_leaves[i] for i in self.y_index[sig]]

    def _jacobian(self, y_leaves):
        return self._call("jac", self.p_leaves, y_leaves)

    def init(self, z):
        z_leaves = jax.tree.leaves(z)
        r, jac_leaves, summary = self._jacobian(z_leaves)
        s_leaves = self._call("init", self.p_leaves, z_leaves, r, jac_leaves, summary)
        # The first step is the evaluation of the start: the state's trial point is `z`.
        out = self._step(z_leaves, s_leaves, (r, jac_leaves, summary))
        z_first, s_leaves, _, summary = out
        if not all(np.array_equal(a, b) for a, b in zip(z_first, z_leaves)):
            raise AssertionError("fit: the solver's first step moved the parameters.")
        return s_leaves, summary

    def _step(self, z_leaves, s_leaves, evaluated=None):
        if evaluated is None:
            evaluated = self._jacobian(self._trial(z_leaves, s_leaves))
        r, jac_leaves, summary = evaluated
        which = f"step-{_signature(s_leaves)}"
        return self._call(which, self.p_leaves, z_leaves, s_leaves, r, jac_leaves, summary)

    def summary(self, z):
        """The summary at `z` as the steps compute it (a resumed fit reports what an
        uninterrupted one does, bit for bit)."""
        return self.init(z)[1]

    def step(self, z, s_leaves):
        z_leaves, s_leaves, done, summary = self._step(jax.tree.leaves(z), s_leaves)
        return jax.tree.unflatten(self.z_def, z_leaves), s_leaves, done, summary


def _jaxopt_solver(config, problem):
    """A jaxopt solver for `problem.loss` (built inside the trace) and its keywords."""
    name, max_steps, atol, learning_rate = config
    jaxopt = _import_jaxopt()
    if name == "lbfgs":
        return jaxopt.LBFGS(fun=problem.loss, maxiter=max_steps, tol=atol), {}
    if name == "lbfgsb":
        solver = jaxopt.LBFGSB(fun=problem.loss, maxiter=max_steps, tol=atol)
        return solver, {"bounds": (problem.lower, problem.upper)}
    solver = jaxopt.ProjectedGradient(
        fun=problem.loss,
        projection=jaxopt.projection.projection_box,
        maxiter=max_steps,
        tol=atol,
        stepsize=-learning_rate if learning_rate > 0 else 0.0,
    )
    return solver, {"hyperparams_proj": (problem.lower, problem.upper)}


def _jaxopt_init_impl(config, problem, z):
    solver, kw = _jaxopt_solver(config, problem)
    return solver.init_state(z, **kw), problem.summary(z)


def _jaxopt_step_impl(config, problem, z, state):
    solver, kw = _jaxopt_solver(config, problem)
    z, state = solver.update(z, state, **kw)
    return z, state, state.error <= config[2], problem.summary(z)


# Traced with the checks as NaN (a failed step), as the optimistix programs are.
_jaxopt_init = StoredJit(_jaxopt_init_impl, "fit-jaxopt-init")
_jaxopt_step = StoredJit(_jaxopt_step_impl, "fit-jaxopt-step")


class _Stepper:
    """One solver behind a uniform `init / step / done` interface (not a pytree)."""

    def __init__(self, choice, problem, z0, *, atol, learning_rate, jacobian, max_steps):
        name = choice.name
        self.name = name
        # The errors at given parameters (after restoring a checkpoint).
        self.summary = lambda z: _summary(problem, z)
        if choice.kind != "jaxopt":
            matrix_free = jacobian == "matrix-free"
            if choice.kind == "least_squares" and not matrix_free:
                # The dense Jacobian as a program of its own (forward or reverse mode).
                stored = _StoredGaussNewton(
                    choice.key, choice.make, problem, z0, jacobian, problem.layout
                )
            else:
                least_squares = choice.kind == "least_squares"
                fn, options = (_residual_fn, {"jac": "fwd"}) if least_squares else (_loss_fn, {})
                stored = _StoredOptx(
                    choice.key, choice.make, fn, problem, z0, options, problem.layout
                )
            self._init, self._step, self.summary = stored.init, stored.step, stored.summary
        else:
            # Module-level programs keyed by the problem's structure and the solver's
            # settings: a second fit of a problem of the same structure (a restart, the
            # next shot of a scene) reuses them, and another process finds them stored.
            config = (name, int(max_steps), float(atol), float(learning_rate))
            self._init = lambda z: _jaxopt_init(config, problem, z)
            self._step = lambda z, state: _jaxopt_step(config, problem, z, state)

    def init(self, z):
        return self._init(z)

    def step(self, z, state):
        return self._step(z, state)


# Reverse mode through a plain scan stores every step's intermediates; a checkpointed scan
# stores a few states and recomputes the rest, at the price of a program ~1.5-2x as large to
# compile (an L-BFGS-B fit of 2 particles over 10 steps: 13.3 s against 8.5 s). Below this
# many particle-steps the stored intermediates are small (a spline flow's are some 64 KiB
# per particle and step: 128 MiB at the limit), so the plain scan is used.
PLAIN_SCAN_PARTICLE_STEPS = 2048


def _checkpoint_pays(targets: Sequence[AbstractTarget], n_steps: int) -> bool:
    particles = sum(int(np.prod(t.seeds.shape[:-1])) for t in targets)
    return particles * int(n_steps) > PLAIN_SCAN_PARTICLE_STEPS


def _seed_plan(targets: Sequence[AbstractTarget]) -> tuple[Array | None, tuple | None]:
    """The distinct seed sets of `targets`, concatenated, and each target's slice of them
    (`(None, None)` when the seeds are not concrete or their dtypes differ)."""
    from .._misc import is_concrete

    seeds = [t.seeds for t in targets]
    if not all(is_concrete(x) for x in seeds) or len({x.dtype for x in seeds}) != 1:
        return None, None
    distinct: list[np.ndarray] = []
    starts: list[int] = []
    blocks = []
    total = 0
    for x in seeds:
        xn = np.asarray(x)
        for arr, a in zip(distinct, starts):
            if arr.shape == xn.shape and np.array_equal(arr, xn):
                blocks.append((a, a + xn.shape[0]))
                break
        else:
            distinct.append(xn)
            starts.append(total)
            blocks.append((total, total + xn.shape[0]))
            total += xn.shape[0]
    stacked = np.concatenate(distinct).astype(jax.dtypes.canonicalize_dtype(seeds[0].dtype))
    return jax.device_put(stacked), tuple(blocks)


# One program (eagerly, each leaf's operations would compile one each, per shape).
@filter_jit
def _perturb(z: PyTree, key, scale: float) -> PyTree:
    """`z` plus Gaussian noise of `scale` times each array's rms value (a restart)."""
    leaves, treedef = jax.tree.flatten(z)
    keys = jax.random.split(key, len(leaves))
    out = []
    for k, x in zip(keys, leaves):
        x = jnp.asarray(x)
        rms = jnp.sqrt(jnp.mean(x * x)) if x.size else jnp.zeros((), x.dtype)
        rms = jnp.where(rms > 0, rms, 1.0)
        out.append(x + scale * rms * jax.random.normal(k, x.shape, x.dtype))
    return jax.tree.unflatten(treedef, out)


# -- data-parallel fits: the particles split over a mesh's devices ------------------------


def _check_mesh(mesh: Any) -> Mesh:
    if not isinstance(mesh, Mesh) or _AXIS not in mesh.axis_names:
        raise ValueError(
            f"fit: `mesh` must be a jax.sharding.Mesh with an axis named {_AXIS!r} (see "
            f"flowjax.parallel.device_mesh), got {type(mesh).__name__}."
        )
    return mesh


def _put(x: Any, mesh: Mesh, spec: P = P()) -> Any:
    """The array `x` as a global array laid out by `spec` over `mesh`: each process
    places its devices' shares from its own copy (every process holds the same values,
    as every process calls `fit` with the same arguments)."""
    if not eqx.is_array(x):
        return x
    sharding = NamedSharding(mesh, spec)
    if isinstance(x, jax.Array) and x.sharding.is_equivalent_to(sharding, x.ndim):
        return x
    host = gather(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def _local(tree: Any) -> Any:
    """`tree`'s arrays as this process's own (on its default device), for the fields a
    data-parallel fit hands to its caller: usable with any other array of the process."""
    return jax.tree.map(lambda x: jax.device_put(gather(x)) if eqx.is_array(x) else x, tree)


def _sharded_seed_plan(targets: Sequence[AbstractTarget], mesh: Mesh) -> tuple[Array, tuple]:
    """The distinct seed sets of `targets` split over the devices of `mesh`, and each
    target's place in them (see `_Problem.blocks`).

    Each set is padded, with copies of its first seed (finite), to a multiple of the
    device count and cut into one contiguous share per device: device `j`'s part of the
    array holds share `j` of every set, side by side, so that slicing a target out of
    the trajectories needs no communication. A padded particle's rows are masked out.
    """
    from .._misc import is_concrete

    seeds = [t.seeds for t in targets]
    if not all(is_concrete(x) for x in seeds) or len({x.dtype for x in seeds}) != 1:
        raise ValueError(
            "fit: with `mesh`, every target's `seeds` must be concrete arrays of one dtype."
        )
    d = mesh.shape[_AXIS]
    placed: list[tuple[np.ndarray, int, int]] = []
    blocks = []
    width = 0
    for x in seeds:
        xn = np.asarray(x)
        n = xn.shape[0]
        for arr, column, k in placed:
            if arr.shape == xn.shape and np.array_equal(arr, xn):
                blocks.append((column, k, n))
                break
        else:
            k = -(-n // d)
            placed.append((xn, width, k))
            blocks.append((width, k, n))
            width += k
    host = np.empty((d, width, 3), jax.dtypes.canonicalize_dtype(seeds[0].dtype))
    for xn, column, k in placed:
        padded = np.concatenate([xn, np.broadcast_to(xn[:1], (d * k - xn.shape[0], 3))])
        host[:, column : column + k] = padded.reshape(d, k, 3)
    return _put(host.reshape(d * width, 3), mesh, P(_AXIS)), tuple(blocks)


def _rows_to_split(problem: _Problem, z: PyTree) -> int | None:
    """The length of a data-parallel problem's residual vector (padded, see
    `_Problem._split_residuals_and_summary`), without tracing the advection; `None`
    where a fitted array's leading dimension has that length too (a solver state's
    leaves could not be told apart by shape: all are then replicated)."""
    d = problem.mesh.shape[_AXIS]
    rows = 0
    for tgt, (_, k, _) in zip(problem.targets, problem.blocks):
        dtype = tgt.seeds.dtype
        traj = jax.ShapeDtypeStruct((problem.n_steps + 1, d * k, 3), dtype)
        times = jax.ShapeDtypeStruct((problem.n_steps + 1,), dtype)
        padded = eqx.tree_at(lambda t: t.seeds, tgt, jax.ShapeDtypeStruct((d * k, 3), dtype))
        rows += int(np.prod(jax.eval_shape(padded.offsets, traj, times).shape))
    for reg in problem.regularizers:
        shape = jax.eval_shape(lambda z, reg=reg: reg.residuals(problem.field(z)), z).shape
        rows += -(-int(np.prod(shape)) // d) * d
    if any(x.ndim >= 1 and x.shape[0] == rows for x in jax.tree.leaves(z)):
        return None
    return rows


def _num_distances(target: AbstractTarget, problem: _Problem) -> int:
    dtype = target.seeds.dtype
    traj = jax.ShapeDtypeStruct((problem.n_steps + 1, target.seeds.shape[0], 3), dtype)
    times = jax.ShapeDtypeStruct((problem.n_steps + 1,), dtype)
    return jax.eval_shape(target.offsets, traj, times).shape[0]


def _num_residuals(problem: _Problem, z: PyTree) -> int:
    # `problem.residuals(z).size` without tracing the advection.
    n = 0
    for tgt in problem.targets:
        dtype = tgt.seeds.dtype
        traj = jax.ShapeDtypeStruct((problem.n_steps + 1, tgt.seeds.shape[0], 3), dtype)
        times = jax.ShapeDtypeStruct((problem.n_steps + 1,), dtype)
        n += int(np.prod(jax.eval_shape(tgt.offsets, traj, times).shape))
    for reg in problem.regularizers:
        n += int(
            np.prod(jax.eval_shape(lambda z, reg=reg: reg.residuals(problem.field(z)), z).shape)
        )
    return n


def _leaves(tree) -> list[np.ndarray]:
    # Whole on this process, wherever the shards of a data-parallel fit's arrays are
    # (a collective there: every process calls it).
    return [gather(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


# -- the fingerprint of a problem, stored in its checkpoints ------------------------------

_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")

# What each part of a fingerprint covers, as a refusal to resume names it.
FINGERPRINT_PARTS = {
    "scene": "a different scene/field (other primitives or settings, or other values of "
    "the parameters that are not fitted)",
    "selection": "a different choice of fitted parameters or bounds",
    "start": "different starting values of the fitted parameters",
    "targets": "different targets (or regularizers)",
    "time": "a different simulated interval (t0, dt or n_steps)",
}


def _feed(h, tree, values: Any = True, structure: bool = True) -> None:
    # The tree's structure (if `structure`) and leaves into the hash `h`: arrays by
    # dtype, shape and (where `values`) bytes; anything else by its repr, without memory
    # addresses (a function of time is named by its name, the same in every process).
    leaves, treedef = jax.tree.flatten(tree)
    if structure:
        h.update(_ADDRESS.sub("", str(treedef)).encode())
    flags = jax.tree.leaves(values) if not isinstance(values, bool) else [values] * len(leaves)
    if len(flags) != len(leaves):
        flags = [True] * len(leaves)
    for leaf, with_value in zip(leaves, flags):
        if eqx.is_array(leaf) or isinstance(leaf, np.ndarray | np.generic):
            a = np.asarray(leaf)
            h.update(f"|{a.dtype.str}{a.shape}".encode())
            if with_value:
                h.update(np.ascontiguousarray(a).tobytes())
        else:
            h.update(f"|{_ADDRESS.sub('', repr(leaf))}".encode())


def problem_fingerprint(
    field, spec, dyn, targets, regularizers, lower, upper, reparameterize, t0, dt, n_steps
) -> dict[str, str]:
    """A digest per part of a fit's problem (see `FINGERPRINT_PARTS`)."""

    def digest(*parts, structure=True) -> str:
        h = hashlib.sha256()
        for tree, values in parts:
            _feed(h, tree, values, structure)
        return h.hexdigest()

    # The selection and the starting values by their leaves alone, so that a scene of
    # other primitives with the same parameters reads as a different scene only.
    fixed = jax.tree.map(lambda s: not s, spec)
    selection = ((spec, True), (lower, True), (upper, True), (reparameterize, True))
    return {
        "scene": digest((field, fixed)),
        "selection": digest(*selection, structure=False),
        "start": digest((dyn, True), structure=False),
        "targets": digest((tuple(targets), True), (tuple(regularizers), True)),
        "time": digest(((float(t0), float(dt), int(n_steps)), True)),
    }


def _check_fingerprint(path, stored: dict | None, ours: dict[str, str]) -> None:
    if stored is None:
        raise ValueError(
            f"fit: checkpoint {path} was written by an older flowjax and holds no "
            "fingerprint of its problem, so it cannot be checked against this one; start "
            "over without `resume` (or delete it)."
        )
    differs = [k for k in FINGERPRINT_PARTS if stored.get(k) != ours[k]]
    if "selection" in differs:
        # Another selection fixes other values and starts from other ones: that it is
        # another selection is what to say.
        differs = [k for k in differs if k not in ("scene", "start")]
    differs = [FINGERPRINT_PARTS[k] for k in differs]
    if differs:
        raise ValueError(
            f"fit: checkpoint {path} was written for {'; '.join(differs)}: it is another "
            "problem's progress and cannot be resumed here. Start over without `resume`, "
            "or give another `checkpoint`."
        )


def _indices(ix: tuple[int, ...], limit: int = 8) -> str:
    shown = ", ".join(str(i) for i in ix[:limit])
    return shown + (f" and {len(ix) - limit} more" if len(ix) > limit else "")


def _restore(tree, leaves: list[np.ndarray], what: str):
    dyn, static = eqx.partition(tree, eqx.is_array)
    old = jax.tree.leaves(dyn)
    if len(old) != len(leaves) or any(a.shape != b.shape for a, b in zip(old, leaves)):
        raise ValueError(f"fit: the checkpoint's {what} does not match this problem.")
    treedef = jax.tree.structure(dyn)

    def one(a, b):
        b = np.asarray(b, a.dtype)
        if isinstance(a, jax.Array) and not isinstance(a.sharding, SingleDeviceSharding):
            # A data-parallel fit's: laid out over the mesh as the programs expect it.
            return jax.make_array_from_callback(b.shape, a.sharding, lambda index: b[index])
        return jnp.asarray(b, a.dtype)

    new = jax.tree.unflatten(treedef, [one(a, b) for a, b in zip(old, leaves)])
    return eqx.combine(new, static)


def fit(
    field: AbstractField,
    targets: Sequence[AbstractTarget],
    *,
    n_steps: int | None = None,
    t0: float = 0.0,
    dt: float = 1.0 / 30.0,
    params: Any = None,
    bounds: Sequence[Bound] = (),
    regularizers: Sequence[AbstractRegularizer] = (),
    solver: Solver | Any = "levenberg-marquardt",
    max_steps: int = 100,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    learning_rate: float = 1e-2,
    jacobian: Literal["auto", "fwd", "bwd", "matrix-free"] = "auto",
    tolerance: float = 0.02,
    callback: Callable[[FitStep], None] | None = None,
    checkpoint: str | Path | None = None,
    checkpoint_every: int = 5,
    resume: bool = False,
    stop_when_reached: bool = True,
    runaway_bound: float = 100.0,
    restarts: int = 0,
    stall_steps: int = 8,
    stall_decrease: float = 0.02,
    restart_scale: float = 0.05,
    seed: int = 0,
    mesh: Mesh | None = None,
) -> FitSolution:
    """Fit the chosen parameters of `field` so particles meet the animator's targets.

    Thesis section 4.1 names the problem this solves (water from a hose making a loop and
    landing in a bucket is hard to get with forces); here the animator draws the path and
    the fit finds control points, strengths, radii or weights of the flow primitives.
    Particles are advected with fixed-step RK4 from each target's seeds over
    `n_steps` frames of `dt`, and the loss is `sum_targets weight * mean(distance^2)`
    plus the regularizers.

    **Arguments:**

    - `field`: the scene. Parts not selected by `params` stay fixed (for example a wind
      from a simulation, or an imported field, blended in a [`flowjax.Superposition`][]).
    - `targets`: [`flowjax.PathTarget`][], [`flowjax.ReachTarget`][],
      [`flowjax.AvoidTarget`][] objects.
    - `n_steps`: frames to simulate; default: enough for the latest target time.
    - `t0`, `dt`: start time and frame step (seconds).
    - `params`: what to fit (see [`flowjax.parameter_spec`][]); default every array.
    - `bounds`: `(where, lower, upper)` triples (either bound may be `None`): by
      reparameterization for the optimistix solvers and `lbfgs`, natively for
      `lbfgsb` and `projected-gradient`.
    - `regularizers`: [`flowjax.Smoothness`][], [`flowjax.Magnitude`][],
      [`flowjax.KineticEnergy`][].
    - `solver`: optimistix least squares (`levenberg-marquardt`, `gauss-newton`,
      `dogleg`), optimistix minimisers (`bfgs`, `adam` through
      `optimistix.OptaxMinimiser`), or jaxopt (`lbfgs`, `lbfgsb`,
      `projected-gradient`); or a solver object of your own: any optimistix
      least-squares solver (`optimistix.LevenbergMarquardt(rtol, atol,
      linear_solver=...)`, `optimistix.IndirectLevenbergMarquardt(...)`), any optimistix
      minimiser, or an optax optimizer (run through `optimistix.OptaxMinimiser` with
      `rtol`, `atol`). An object's own tolerances and settings are used; `jacobian` still
      says how a least-squares solver's Jacobian is formed. The report and checkpoints
      name it by its class.
    - `max_steps`, `rtol`, `atol`: solver limits and tolerances.
    - `learning_rate`: for `adam` and `projected-gradient`.
    - `jacobian`: for the least-squares solvers. `fwd` builds the Jacobian with one
      forward-mode pass per parameter (best when parameters are fewer than residuals,
      the usual case); `bwd` with one reverse pass per residual; `matrix-free` never
      forms it and solves each step with conjugate gradients on the normal equations
      (Levenberg-Marquardt) or LSMR (Gauss-Newton), using only Jacobian-vector
      products, for Jacobians too large to store. `auto` picks by measured cost
      (`flowjax.choose_jacobian`): `fwd` unless the parameters outnumber twice the
      residuals (a reverse-mode row costs about two forward-mode columns), and
      `matrix-free` only when the dense Jacobian would pass 1 GiB.
    - `tolerance`: the relative rms error (rms distance / target size) below which every
      target counts as reached; `result` is `success` only then.
    - `stop_when_reached`: stop as soon as every target is reached (the animator asked
      for `tolerance`, not for more), rather than when the solver converges.
    - `callback`: called as `callback(s)` after every step with a [`flowjax.FitStep`][]
      `s`: the step, the loss, the current and best fields and the time (a progress
      bar, a preview that follows the fit, a cancel button that raises
      `KeyboardInterrupt`).
    - `checkpoint`: a file to save progress to every `checkpoint_every` steps and on
      interruption; with `resume=True` the fit continues from it, and reaches the same
      result (and report) as an uninterrupted run. The checkpoint holds a fingerprint
      of the problem (the scene's structure and fixed values, the fitted parameters'
      selection, bounds and starting values, the targets, `t0`, `dt` and `n_steps`), and
      resuming from another problem's checkpoint raises a `ValueError` naming what
      differs. Resuming a fit that had finished (the solver converged, or the targets
      were reached) takes no more steps; one stopped by `max_steps` goes on if
      `max_steps` was raised. The wall time of the earlier runs is kept too.
    - `runaway_bound`: a particle whose distance from its target exceeds this many
      target sizes makes the result `diverged`, naming the target and the particles.
      Where a trial step of the solver makes a trajectory (or a checked parameter)
      non-finite, the trust-region and line-search solvers reject it and try a
      shorter one, as for any step that does not lower the loss; a solver that takes
      it anyway (`adam`, `projected-gradient`) stops the fit with result `nan` and
      the last good parameters.
    - `restarts`: how many times a stalled solve may start again from a perturbed copy
      of the best parameters so far (a local solver's way out of a poor local minimum,
      such as particles curling into small loops of their own beside the drawn path).
      A solve is stalled when the solver has converged without reaching the targets,
      or when its loss fell by less than `stall_decrease` (relative) over the last
      `stall_steps` steps. Each perturbation adds Gaussian noise of `restart_scale`
      times each fitted array's rms value, from `jax.random.key(seed)` and the restart's
      number, so a run is reproducible and resumes bit for bit. The fit returns the best
      parameters found.
    - `mesh`: a `jax.sharding.Mesh` with a `"particles"` axis
      ([`flowjax.parallel.device_mesh`][]) for a data-parallel fit: the targets'
      particles are split over its devices (each target's padded, with particles whose
      residuals are zero, to a multiple of the device count, so any count works), the
      parameters are replicated, and the solver runs as one program over the mesh: each
      device advects its particles and forms their residuals and their rows of the
      Jacobian (or its products with vectors), and the sums over particles (the loss,
      `J^T r`, the normal equations, the line searches' and trust regions' norms) are
      reductions across the devices. The result equals the fit on one device to
      round-off (the sums are taken in another order): the same steps, parameters,
      loss history and per-target errors. Across processes, call
      `jax.distributed.initialize()` first and have every process call `fit` with the
      same arguments; the returned solution is whole on each process (its field's
      arrays are the process's own), and only process 0 writes the `checkpoint` (to
      `resume`, every process reads it: put it on a shared file system). A
      `callback` runs on every process, and an interrupt must stop all of them (one
      process stopped alone leaves the others waiting in a collective). The
      optimistix solvers run this way (`levenberg-marquardt`, `gauss-newton`,
      `dogleg`, `bfgs`, `adam`, or a solver object); jaxopt's (`lbfgs`, `lbfgsb`,
      `projected-gradient`) raise a `ValueError`. A data-parallel fit's programs are
      not kept on disk (see [`flowjax.enable_compilation_cache`][]; JAX's own cache
      still applies).

    Particles whose step cannot resolve the flow (they reach the singular core of a
    source, sink, dipole or vortex with `core_radius = 0`) are stopped there (see
    [`flowjax.ParticleStatus`][] `UNRESOLVED`), with finite derivatives; if any is
    stopped at the final parameters the result is `unresolved`, and each target's
    `flagged` lists its particles.

    **Returns:** a [`flowjax.FitSolution`][].
    """
    from .._files._checkpoint import load_checkpoint, save_checkpoint

    start = time.perf_counter()
    if not isinstance(field, AbstractField):
        raise ValueError(f"fit: `field` must be a flowjax field, got {type(field).__name__}.")
    targets = tuple(targets)
    if not targets:
        raise ValueError("fit: give at least one target.")
    for i, tgt in enumerate(targets):
        if not isinstance(tgt, AbstractTarget):
            raise ValueError(f"fit: `targets[{i}]` is not a target: {type(tgt).__name__}.")
    for i, reg in enumerate(regularizers):
        if not isinstance(reg, AbstractRegularizer):
            raise ValueError(f"fit: `regularizers[{i}]` is not a regularizer.")
    if jacobian not in ("auto", "fwd", "bwd", "matrix-free"):
        raise ValueError(f"fit: unknown `jacobian` {jacobian!r}.")
    on_step = _step_callback(callback)
    choice = _as_solver(solver, rtol, atol, learning_rate, jacobian)
    least_squares = choice.kind == "least_squares"
    if mesh is not None:
        _check_mesh(mesh)
        if choice.kind == "jaxopt":
            raise ValueError(
                f"fit: `solver` {choice.name!r} (jaxopt) cannot run with `mesh`: a "
                "data-parallel fit runs the optimistix solvers (levenberg-marquardt, "
                "gauss-newton, dogleg, bfgs, adam, or an optimistix solver object)."
            )
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"fit: `dt` must be positive, got {dt}.")
    if max_steps < 0:
        raise ValueError(f"fit: `max_steps` must be >= 0, got {max_steps}.")
    if not (runaway_bound > 0):
        raise ValueError(f"fit: `runaway_bound` must be positive, got {runaway_bound}.")
    if not (isinstance(restarts, int) and restarts >= 0):
        raise ValueError(f"fit: `restarts` must be an integer >= 0, got {restarts!r}.")
    if not (isinstance(stall_steps, int) and stall_steps >= 1):
        raise ValueError(f"fit: `stall_steps` must be an integer >= 1, got {stall_steps!r}.")
    if not (0 <= stall_decrease < 1) or not (restart_scale > 0 and math.isfinite(restart_scale)):
        raise ValueError(
            "fit: `stall_decrease` must be in [0, 1) and `restart_scale` positive, got "
            f"{stall_decrease} and {restart_scale}."
        )
    if n_steps is None:
        last = [t.last_time() for t in targets if t.last_time() is not None]
        if not last:
            raise ValueError("fit: give `n_steps`: no target fixes how long to simulate.")
        n_steps = max(1, math.ceil((max(last) - t0) / dt - 1e-9))
    t_end = t0 + n_steps * dt
    for tgt in targets:
        lt = tgt.last_time()
        if lt is not None and lt > t_end + 1e-9:
            raise ValueError(
                f"fit: target {tgt.name!r} needs time {lt}, beyond the simulated {t_end}."
            )

    spec = parameter_spec(field, params)
    dyn, static = eqx.partition(field, spec)
    lower, upper = _bound_trees(dyn, bounds)
    reparameterize = bool(bounds) and choice.name not in BOUNDED_NATIVELY

    def make_problem(checkpoint: bool, rows: int | None = None) -> _Problem:
        if mesh is None:
            parts = (static, targets, tuple(regularizers), lower, upper)
            return _Problem(*parts, t0, dt, int(n_steps), reparameterize, checkpoint, *seed_plan)
        # Every array replicated over the mesh but the particles, which are split.
        parts = jax.tree.map(
            lambda x: _put(x, mesh), (static, targets, tuple(regularizers), lower, upper)
        )
        return _Problem(
            *parts, t0, dt, int(n_steps), reparameterize, checkpoint, *seed_plan, mesh, rows
        )

    seed_plan = _seed_plan(targets) if mesh is None else _sharded_seed_plan(targets, mesh)

    # A checkpoint to resume from is checked before anything is compiled.
    fingerprint = problem_fingerprint(
        field, spec, dyn, targets, regularizers, lower, upper, reparameterize, t0, dt, n_steps
    )
    ck = None
    if resume and checkpoint is not None and Path(checkpoint).exists():
        ck = load_checkpoint(checkpoint)
        if ck["solver"] != choice.name:
            raise ValueError(
                f"fit: checkpoint {checkpoint} was written by solver {ck['solver']!r}, not "
                f"{choice.name!r}."
            )
        _check_fingerprint(checkpoint, ck["fingerprint"], fingerprint)

    problem = make_problem(checkpoint=False)
    z = jax.tree.map(_from_bounded, dyn, lower, upper) if reparameterize else dyn
    rows = None
    if mesh is not None:
        z = jax.tree.map(lambda x: _put(x, mesh), z)
        rows = _rows_to_split(problem, z)

    n_par = sum(x.size for x in jax.tree.leaves(z))
    n_res = None
    if least_squares:
        n_res = remember(
            structure_key("fit-residual-count", problem, z),
            lambda: _num_residuals(problem, z),
        )
        if jacobian == "auto":
            itemsize = jnp.dtype(jax.tree.leaves(z)[0].dtype).itemsize
            jacobian = choose_jacobian(n_par, n_res, itemsize)
            choice = _as_solver(solver, rtol, atol, learning_rate, jacobian)
    forward = least_squares and jacobian in ("fwd", "matrix-free")
    problem = make_problem(not forward and _checkpoint_pays(targets, n_steps), rows)
    stepper = _Stepper(
        choice,
        problem,
        z,
        atol=atol,
        learning_rate=learning_rate,
        jacobian=jacobian,
        max_steps=max_steps,
    )
    sizes = np.asarray([t.size if t.size > 0 else 1.0 for t in targets])

    def reached(summary) -> bool:
        return bool(np.all(np.asarray(summary[1]) / sizes <= tolerance))

    state, summary = stepper.init(z)
    history = [float(summary[0])]
    if not math.isfinite(history[0]):
        _checked_summary(problem, z)  # raises the check that failed, naming it
        raise ValueError("fit: the loss is NaN or inf at the starting parameters.")
    step = 0
    earlier_seconds = 0.0  # the wall time of the runs this one resumes
    finished = False
    # The best parameters so far (with restarts, the current run may be worse).
    best_z, best_loss, best_summary = z, history[0], summary
    n_restarts, run_start = 0, 0
    if ck is not None:
        z = _restore(z, ck["params"], "parameters")
        state = _restore(state, ck["state"], "solver state")
        history, step = list(ck["history"]), int(ck["step"])
        earlier_seconds, finished = float(ck["elapsed"]), bool(ck["done"])
        # The errors are those of the restored parameters, not of the starting ones.
        summary = stepper.summary(z)
        best_z, best_loss, best_summary = z, float(summary[0]), summary
        if ck["best"] is not None:
            best_z = _restore(z, ck["best"], "best parameters")
            best_loss, best_summary = float(ck["best_loss"]), stepper.summary(best_z)
        n_restarts, run_start = ck["restarts"], ck["run_start"]

    def save():
        if checkpoint is None:
            return
        # Every process gathers the leaves (with a mesh over processes, a collective);
        # process 0 alone writes them, once for the whole run.
        params_, state_, best_ = _leaves(z), _leaves(state), _leaves(best_z)
        if jax.process_index() != 0:
            return
        save_checkpoint(
            checkpoint,
            solver=choice.name,
            step=step,
            params=params_,
            state=state_,
            history=np.asarray(history),
            fingerprint=fingerprint,
            elapsed=earlier_seconds + time.perf_counter() - start,
            done=bool(done),
            best=best_,
            best_loss=best_loss,
            restarts=n_restarts,
            run_start=run_start,
        )

    def user_field(z):
        # With a mesh, the field's arrays as this process's own (the fixed parts as
        # given), so the caller can use it with arrays of its own.
        if mesh is None:
            return problem.field(z)
        return eqx.combine(_local(problem.params(z)), static)

    def stalled(converged: bool) -> bool:
        run = history[run_start:]
        if converged:
            return True
        if len(run) <= stall_steps:
            return False
        return run[-1] > (1.0 - stall_decrease) * run[-1 - stall_steps]

    result = "max_steps"
    done = finished or (stop_when_reached and reached(summary))
    try:
        while step < max_steps and not done:
            try:
                z_new, state_new, done, summary_new = stepper.step(z, state)
                loss = float(summary_new[0])
            except eqx.EquinoxRuntimeError:  # a trajectory went non-finite inside the step
                loss = math.nan
            if not math.isfinite(loss):
                if n_restarts < restarts and (n_restarts > 0 or step > 0):
                    loss = math.inf  # a perturbed start went wrong: restart from the best
                else:
                    result = "nan"
                    break
            else:
                z, state, summary = z_new, state_new, summary_new
            if loss < best_loss:
                best_z, best_loss, best_summary = z, loss, summary
            reached_now = stop_when_reached and reached(summary)
            step += 1
            history.append(loss if math.isfinite(loss) else best_loss)
            step_loss = history[-1]
            done = bool(done) or reached_now
            if not reached_now and n_restarts < restarts and step < max_steps:
                if not math.isfinite(loss) or stalled(bool(done)):
                    n_restarts += 1
                    key = jax.random.fold_in(jax.random.key(seed), n_restarts)
                    if mesh is None:
                        z = _perturb(best_z, key, restart_scale)
                    else:  # the same noise on every process, from its own copy
                        z = _perturb(_local(best_z), key, restart_scale)
                        z = jax.tree.map(lambda x: _put(x, mesh), z)
                    state, summary = stepper.init(z)
                    run_start, done = len(history) - 1, False
                    history[-1] = float(summary[0])
                    if history[-1] < best_loss:
                        best_z, best_loss, best_summary = z, history[-1], summary
            # Called once the step (and any restart) is complete, so that an interrupt
            # raised here keeps a consistent state to resume from.
            if on_step is not None:
                on_step(
                    FitStep(
                        step,
                        max_steps,
                        step_loss,
                        best_loss,
                        user_field(z),
                        user_field(best_z),
                        time.perf_counter() - start,
                    )
                )
            if checkpoint is not None and step % checkpoint_every == 0:
                save()
    except KeyboardInterrupt:
        result = "cancelled"
        done = False
    save()
    if restarts and best_loss < float(summary[0]):
        z, summary = best_z, best_summary

    from .._advect import ParticleStatus

    final = user_field(z)
    rms_t, max_t = np.asarray(summary[1], float), np.asarray(summary[2], float)
    errors = []
    for t, r, m, size, status, far in zip(targets, rms_t, max_t, sizes, *summary[3:]):
        flagged = np.flatnonzero(np.asarray(status) != int(ParticleStatus.ALIVE))
        runaway = np.flatnonzero(~(np.asarray(far, float) <= runaway_bound * size))
        errors.append(
            TargetReport(
                t.name,
                float(r),
                float(m),
                float(size),
                float(r / size),
                tuple(int(i) for i in flagged),
                tuple(int(i) for i in runaway),
            )
        )
    counts = np.asarray([_num_distances(t, problem) for t in targets])
    worst = max(errors, key=lambda e: e.relative_rms_error)
    message = None
    if result not in ("nan", "cancelled"):
        if reached(summary):
            result = "success"
        elif done:
            result = "targets_not_reached"
        for kind, attr, what in (
            ("unresolved", "flagged", "stopped at an unresolved step"),
            ("diverged", "runaway", f"beyond {runaway_bound:g} target sizes"),
        ):
            bad = [e for e in errors if getattr(e, attr)]
            if bad:
                result = kind
                where = "; ".join(
                    f"target {e.name!r}: particles {_indices(getattr(e, attr))}" for e in bad
                )
                message = f"{RESULTS[kind]} ({what}: {where})"
                break
    wall = time.perf_counter() - start
    return FitSolution(
        field=final,
        loss_history=np.asarray(history),
        targets=tuple(errors),
        rms_error=float(np.sqrt(np.sum(counts * rms_t**2) / np.sum(counts))),
        max_error=float(np.max(max_t)),
        target_size=max(e.target_size for e in errors),
        relative_rms_error=worst.relative_rms_error,
        iterations=step,
        wall_seconds=wall,
        total_wall_seconds=earlier_seconds + wall,
        solver=choice.name,
        result=result,
        message=RESULTS[result] if message is None else message,
        jacobian=jacobian if least_squares else None,
        num_parameters=int(n_par),
        num_residuals=n_res,
    )
