"""Triangle meshes: the geometry that flowjax carries with the flow (Gates 1994, sections
5.1 and 5.3, "Liquid Skull"), renders and writes, with their volume and area."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._misc import is_concrete


class Mesh(eqx.Module):
    """A triangle mesh: vertex positions and the faces that join them.

    The vertices are the (trainable, floating) leaves; the faces are an integer array,
    so `eqx.partition(mesh, eqx.is_inexact_array)` leaves them out. Faces are oriented
    counter-clockwise seen from outside for a positive [`flowjax.mesh_volume`][].

    The vertices may carry leading frame axes, shape `(..., V, 3)`: that is what
    [`flowjax.advect_mesh`][] returns, one mesh per frame sharing the faces.
    [`flowjax.mesh_volume`][] then gives one volume per frame, and `mesh.frame(k)` picks
    one.

    **Arguments:**

    - `vertices`: shape `(V, 3)` (or `(..., V, 3)`).
    - `faces`: shape `(F, 3)`, integer indices into the vertices.
    """

    vertices: Float[Array, "*frames V 3"]
    faces: Int[Array, "F 3"]

    def __init__(self, vertices: Float[ArrayLike, "*frames V 3"], faces: Int[ArrayLike, "F 3"]):
        v = jnp.asarray(vertices)
        if not jnp.issubdtype(v.dtype, jnp.floating):
            v = v.astype(jnp.result_type(float))
        if v.ndim < 2 or v.shape[-1] != 3:
            raise ValueError(f"Mesh: `vertices` must have shape (V, 3), got {v.shape}.")
        f = jnp.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"Mesh: `faces` must have shape (F, 3), got {f.shape}.")
        if not jnp.issubdtype(f.dtype, jnp.integer):
            if is_concrete(f) and np.all(np.asarray(f) == np.round(np.asarray(f))):
                f = f.astype(jnp.int32)
            else:
                raise ValueError(f"Mesh: `faces` must be integer indices, got dtype {f.dtype}.")
        if is_concrete(f) and f.size:
            fn = np.asarray(f)
            n = v.shape[-2]
            if fn.min() < 0 or fn.max() >= n:
                raise ValueError(
                    f"Mesh: `faces` index vertices 0..{n - 1}, but hold values from "
                    f"{fn.min()} to {fn.max()}."
                )
        self.vertices = v
        self.faces = f.astype(jnp.int32)

    @property
    def num_vertices(self) -> int:
        """`V`."""
        return self.vertices.shape[-2]

    @property
    def num_faces(self) -> int:
        """`F`."""
        return self.faces.shape[0]

    def frame(self, k: int) -> "Mesh":
        """The mesh of frame `k`, for vertices with a leading frame axis."""
        if self.vertices.ndim < 3:
            raise ValueError("Mesh.frame: this mesh has no frame axis (vertices are (V, 3)).")
        return Mesh(self.vertices[k], self.faces)

    def triangles(self) -> Float[Array, "*frames F 3 3"]:
        """The corner positions of every face, shape `(..., F, 3, 3)`."""
        return self.vertices[..., self.faces, :]


def _as_mesh(mesh, owner: str) -> Mesh:
    if not isinstance(mesh, Mesh):
        raise ValueError(f"{owner}: `mesh` must be a flowjax.Mesh, got {type(mesh).__name__}.")
    return mesh


def mesh_volume(mesh: Mesh) -> Float[Array, "*frames"]:
    """The signed volume enclosed by a closed triangle mesh, by the divergence theorem.

    `V = (1/3) oint x . n dA = (1/6) sum_f v0 . (v1 x v2)` over the faces. Positive for
    faces oriented counter-clockwise seen from outside, negative for the reverse. The
    vertices are first centred on their mean (the sum does not depend on the origin for
    a closed mesh), which keeps float32 round-off small for meshes far from the origin.

    For a mesh moved by an incompressible flow ([`flowjax.advect_mesh`][] through a
    divergence-free field) this stays constant up to the time integrator's error and
    the error of representing the carried surface by flat triangles; through a
    [`flowjax.Source`][] inside the mesh it grows at the discharge rate `4 pi strength`.

    **Arguments:**

    - `mesh`: a [`flowjax.Mesh`][], with optional leading frame axes.

    **Returns:** the volume, one per frame (a scalar for a single mesh).
    """
    return _volume(_as_mesh(mesh, "mesh_volume"))


@jax.jit
def _volume(mesh: Mesh) -> Array:
    v = mesh.vertices - jnp.mean(mesh.vertices, axis=-2, keepdims=True)
    tri = v[..., mesh.faces, :]
    det = jnp.sum(tri[..., 0, :] * jnp.cross(tri[..., 1, :], tri[..., 2, :]), axis=-1)
    return jnp.sum(det, axis=-1) / 6.0


def mesh_area(mesh: Mesh) -> Float[Array, "*frames"]:
    """The total surface area of a triangle mesh (one per frame)."""
    return _area(_as_mesh(mesh, "mesh_area"))


@jax.jit
def _area(mesh: Mesh) -> Array:
    tri = mesh.triangles()
    n = jnp.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    return 0.5 * jnp.sum(jnp.sqrt(jnp.sum(n * n, axis=-1)), axis=-1)


def triangle_areas(vertices: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, " F"]:
    """The area of every face."""
    tri = vertices[faces]
    n = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return 0.5 * jnp.sqrt(jnp.sum(n * n, axis=-1))


def sample_surface(
    key: Array, vertices: Float[Array, "V 3"], faces: Int[Array, "F 3"]
) -> Float[Array, "3"]:
    """One point uniformly distributed over the surface (by area)."""
    k_face, k_bary = jax.random.split(key)
    areas = triangle_areas(vertices, faces)
    logits = jnp.log(jnp.maximum(areas, jnp.finfo(areas.dtype).tiny))
    logits = jnp.where(areas > 0, logits, -jnp.inf)
    f = jax.random.categorical(k_face, logits)
    a, b, c = vertices[faces[f, 0]], vertices[faces[f, 1]], vertices[faces[f, 2]]
    r1, r2 = jax.random.uniform(k_bary, (2,), dtype=vertices.dtype)
    # The square root makes the barycentric density uniform in area (Osada et al. 2002).
    s = jnp.sqrt(r1)
    return (1.0 - s) * a + s * (1.0 - r2) * b + s * r2 * c
