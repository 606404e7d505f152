"""Triangle meshes carried by the flow (Gates 1994, sections 5.1 and 5.3, "Liquid Skull")."""

from .._custom_types import TimeLike
from .._field._base import AbstractField
from .._loop import Checkpoint
from .._mesh._mesh import Mesh, _as_mesh
from ._advect import Method, advect


def advect_mesh(
    field: AbstractField,
    mesh: Mesh,
    t0: TimeLike,
    dt: TimeLike,
    n_steps: int,
    method: Method = "rk4",
    *,
    checkpoint: Checkpoint = True,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    stepsize_controller: "diffrax.AbstractStepSizeController | None" = None,  # noqa: F821
) -> Mesh:
    """Carry a mesh with the flow: every vertex is advected as a particle.

    Gates (1994), section 5.1 ("geometric models, from particles to complex polyhedrons,
    can be advected in the flow field") and 5.3 (the *Liquid Skull* animation). The
    connectivity is kept, so the result renders as a deforming surface; differentiable
    in the field's parameters and the vertices, as [`flowjax.advect`][].

    **Arguments:**

    - `field`: any [`flowjax.AbstractField`][].
    - `mesh`: a [`flowjax.Mesh`][] with vertices of shape `(V, 3)`.
    - `t0`, `dt`, `n_steps`, `method`, `checkpoint`, `rtol`, `atol`,
      `stepsize_controller`: as [`flowjax.advect`][].

    **Returns:** a [`flowjax.Mesh`][] with vertices of shape `(n_steps + 1, V, 3)`, one
    mesh per frame (frame 0 is the input), and the same faces.

    ```python
    import trimesh
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    mesh = flowjax.Mesh(ball.vertices, ball.faces)
    frames = flowjax.advect_mesh(field, mesh, 0.0, 1 / 24, 48)
    flowjax.mesh_volume(frames)  # (49,): constant for a divergence-free field
    ```
    """
    mesh = _as_mesh(mesh, "advect_mesh")
    if mesh.vertices.ndim != 2:
        raise ValueError(
            f"advect_mesh: `mesh` must have vertices of shape (V, 3), got "
            f"{mesh.vertices.shape}; advect one frame at a time."
        )
    xs = advect(
        field,
        mesh.vertices,
        t0,
        dt,
        n_steps,
        method,
        checkpoint=checkpoint,
        rtol=rtol,
        atol=atol,
        stepsize_controller=stepsize_controller,
    )
    return Mesh(xs, mesh.faces)
