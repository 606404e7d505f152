"""Fusion barriers: where XLA's CPU fusion would recompute a kernel's inputs inside every
gather that reads them, the inputs are computed into memory first."""

import jax


def materialize(tree):
    """`tree`, computed into memory here: an identity that XLA cannot fuse across.

    XLA on CPU drops `jax.lax.optimization_barrier` before fusion, and then copies
    elementwise producers into every consumer that reads them: the back-traced points
    of the grid solver would be recomputed inside each of the `2^dim` corner gathers
    that read at them, and one Runge-Kutta stage's lattice lookup inside every gather of
    the next. A conditional is a boundary that fusion does not cross; its predicate
    (false only for a NaN, where the other branch returns the same values) is only
    known at run time. On other platforms (a GPU, where a conditional may cost a round
    trip to the host) this is the identity.
    """
    leaves = jax.tree.leaves(tree)
    if not leaves or leaves[0].size == 0:
        return tree

    def on_cpu(t):
        first = jax.tree.leaves(t)[0].reshape(-1)[0]
        return jax.lax.cond(
            first == first, lambda u: u, lambda u: jax.tree.map(lambda a: a + 0, u), t
        )

    return jax.lax.platform_dependent(tree, cpu=on_cpu, default=lambda t: t)
