from ._bake import bake as bake
from ._diagnostics import (
    DivergenceReport as DivergenceReport,
    lattice_divergence as lattice_divergence,
)
from ._field import CurlGridField as CurlGridField, GridField as GridField
from ._lattice import Grid as Grid
