"""Hand-written batched kernels and the machinery they need.

Where a field's formula needs a faster arrangement for many points than `jax.vmap` of a
per-point form gives, the arrangement lives here, with its reasoning, its chunking chosen
per backend (`_chunks`), and a reference test against a formula that shares no code with
it: the smooth directed sum (`_directed`), culled turbulence (`_cull`) and the lattice
reads (`_lattice`). So do the fusion barriers (`_fusion`) and the per-backend compiler
options (`_backend`). The models (`_field`, `_spline`, `_grid`, `_turbulence`,
`_simulate`) call them; the kernels know nothing of the models.
"""
