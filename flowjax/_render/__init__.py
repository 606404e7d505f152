from ._camera import Camera as Camera
from ._color import (
    id_colors as id_colors,
    motion_vectors as motion_vectors,
    particle_colors as particle_colors,
)
from ._image import RenderedImage as RenderedImage
from ._raster import rasterize_mesh as rasterize_mesh
from ._splat import splat_particles as splat_particles
