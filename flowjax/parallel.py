"""Particles and lattice nodes split across devices (and hosts) with `jax.shard_map`.

Each function is its one-device counterpart (`flowjax.advect`, `flowjax.advect_particles`,
`flowjax.sample`, `flowjax.bake`) with a `mesh` of devices: the field is replicated, each
device takes its own slice, and the results are those of one device.
"""

from ._parallel import (
    device_mesh as device_mesh,
    gather as gather,
    sharded_advect as sharded_advect,
    sharded_advect_particles as sharded_advect_particles,
    sharded_bake as sharded_bake,
    sharded_sample as sharded_sample,
)
