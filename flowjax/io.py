"""Files flowjax exports for other programs: images and volume slices (OpenEXR, PNG), sparse
volumes (OpenVDB), scenes of particles, meshes and cameras (USD), particle caches and point
clouds, and triangle meshes (OBJ, PLY).

Every writer writes atomically: a reader never sees a partial file, and a failed write
leaves none behind. The two readers, `load_particle_cache` and `load_mesh`, read such
exports back. (A scene or a simulation run, which flowjax saves in its own formats and
loads exactly, is written with `flowjax.save_scene` or `flowjax.save_simulation`.)
"""

from ._io._cache import (
    ParticleCache as ParticleCache,
    load_particle_cache as load_particle_cache,
    write_particle_cache as write_particle_cache,
    write_point_cloud_sequence as write_point_cloud_sequence,
)
from ._io._exr import (
    write_exr as write_exr,
    write_multipart_exr as write_multipart_exr,
    write_png as write_png,
    write_render_exr as write_render_exr,
    write_velocity_exr as write_velocity_exr,
)
from ._io._usd import write_usd as write_usd
from ._io._vdb import (
    write_vdb as write_vdb,
    write_velocity_vdb as write_velocity_vdb,
)
from ._mesh import (
    load_mesh as load_mesh,
    write_mesh as write_mesh,
    write_mesh_sequence as write_mesh_sequence,
)
