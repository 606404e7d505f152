"""Gradient of a trajectory loss with respect to every spline parameter.

10,000 particles advected 60 frames (RK4, `dt = 1/30`) through 8 spline flows; the loss is
the mean squared distance of the last frame to a target. The figures are the time of the
gradient over the time of the loss alone (the baseline, measured in the same run), and
the compiled program's memory (XLA's own estimate of its temporaries and arguments).

The goal row uses `advect(checkpoint=False)`: the plain scan stores every frame's
particle state (60 x 10,000 x 3 floats, a few MB; XLA's estimate for the whole gradient
is under 50 MB), so the treeverse recomputation of the default `checkpoint=True`, which
bounds memory for long horizons, buys nothing here. Inside each step the spline sum is
still rematerialized chunk by chunk. A second row gives the default for comparison, and
a third the gradient with respect to the starting points instead of the parameters (what
the reverse pass costs without its sums over points into the node parameters).
"""

from ._common import best_time, block, row

SUITE = "gradient"


def run(*, quick: bool = False) -> list[dict]:
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import flowjax

    from ._spline import scene

    n = 2_000 if quick else 10_000
    frames = 20 if quick else 60
    field = scene()
    params, static = eqx.partition(field, eqx.is_inexact_array)
    x0 = jnp.asarray(np.random.default_rng(4).uniform(-1.0, 1.0, (n, 3)).astype(np.float32))
    target = jnp.asarray([0.5, 0.2, -0.1], jnp.float32)

    def make_loss(checkpoint):
        def loss(p):
            xs = flowjax.advect(
                eqx.combine(p, static), x0, 0.0, 1.0 / 30.0, frames, checkpoint=checkpoint
            )
            return jnp.mean(jnp.sum((xs[-1] - target) ** 2, axis=-1))

        return loss

    def loss_x0(x):
        xs = flowjax.advect(field, x, 0.0, 1.0 / 30.0, frames, checkpoint=False)
        return jnp.mean(jnp.sum((xs[-1] - target) ** 2, axis=-1))

    fwd = jax.jit(make_loss(False))
    grad = jax.jit(jax.value_and_grad(make_loss(False)))
    grad_ck = jax.jit(jax.value_and_grad(make_loss(True)))
    grad_x0 = jax.jit(jax.value_and_grad(loss_x0))
    block(fwd(params))
    block(grad(params))
    block(grad_ck(params))
    block(grad_x0(x0))
    t_f = best_time(lambda: block(fwd(params)), 2)
    t_g = best_time(lambda: block(grad(params)), 2)
    t_ck = best_time(lambda: block(grad_ck(params)), 2)
    t_x0 = best_time(lambda: block(grad_x0(x0)), 2)
    g = grad(params)[1]
    finite = all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(g))

    def memory(fn):
        mem = fn.lower(params).compile().memory_analysis()
        if mem is None:
            return None
        return (
            mem.temp_size_in_bytes
            + mem.argument_size_in_bytes
            + mem.output_size_in_bytes
            - mem.alias_size_in_bytes
        )

    nbytes = memory(grad)
    nbytes_ck = memory(grad_ck)
    n_params = sum(leaf.size for leaf in jax.tree.leaves(params))
    rows = [
        row(
            SUITE,
            f"gradient / forward, {n} particles x {frames} frames",
            t_g / t_f,
            "x",
            baseline="forward pass (loss only)",
            baseline_value=t_f,
            goal="<= 3",
            met=t_g / t_f <= 3.0,
            notes=f"advect(checkpoint=False); {n_params} parameters; gradient {t_g:.2f} s, "
            f"forward {t_f:.2f} s; finite: {finite}",
        ),
        row(
            SUITE,
            "gradient / forward, checkpoint=True (default)",
            t_ck / t_f,
            "x",
            baseline="forward pass (loss only)",
            baseline_value=t_f,
            notes=f"treeverse checkpoints; gradient {t_ck:.2f} s"
            + ("" if nbytes_ck is None else f", {nbytes_ck / 2**20:.0f} MiB (XLA estimate)"),
        ),
        row(
            SUITE,
            "gradient / forward, initial positions only",
            t_x0 / t_f,
            "x",
            baseline="forward pass (loss only)",
            baseline_value=t_f,
            notes=f"the same loss differentiated with respect to the {n} starting points, "
            f"not the parameters (no sums over points in the reverse pass); {t_x0:.2f} s",
        ),
    ]
    if nbytes is not None:
        rows.append(
            row(
                SUITE,
                "gradient memory (XLA estimate)",
                nbytes / 2**30,
                "GiB",
                goal="<= 2 GB",
                met=nbytes <= 2e9,
                notes="temporaries + arguments + outputs of the compiled gradient "
                "(checkpoint=False)",
            )
        )
    return rows
