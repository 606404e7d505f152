"""Hand-written batched kernels: where a field's formula needs a faster arrangement for
many points than `jax.vmap` of its per-point form gives, the arrangement lives here, with
its reasoning, its chunking chosen per backend (`_chunks`), and a reference test against
the per-point formula. The models (`_field`, `_spline`, `_turbulence`) call them; the
kernels know nothing of the models."""
