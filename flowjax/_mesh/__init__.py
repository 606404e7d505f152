from ._io import (
    load_mesh as load_mesh,
    write_mesh as write_mesh,
    write_mesh_sequence as write_mesh_sequence,
)
from ._mesh import Mesh as Mesh, mesh_area as mesh_area, mesh_volume as mesh_volume
