"""The preview renderer: a camera, particles splatted with depth and alpha, meshes drawn
with a z-buffer, and the colours and motion vectors a compositor wants.

jit-compiled JAX with static shapes; the images it makes are written with
`flowjax.io.write_render_exr` and `flowjax.io.write_png`.
"""

from ._render import (
    Camera as Camera,
    RenderedImage as RenderedImage,
    id_colors as id_colors,
    motion_vectors as motion_vectors,
    particle_colors as particle_colors,
    rasterize_mesh as rasterize_mesh,
    splat_particles as splat_particles,
)
