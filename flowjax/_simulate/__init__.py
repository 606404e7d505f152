"""The grid fluid solver family and stored runs as fields (Gates 1994, sections 1.2.3, 4.6)."""

from ._advection import (
    BFECC as BFECC,
    AbstractAdvection as AbstractAdvection,
    MacCormack as MacCormack,
    SemiLagrangian as SemiLagrangian,
)
from ._field import SimulatedField as SimulatedField
from ._import import load_simulation as load_simulation, save_simulation as save_simulation
from ._mac import Boundary as Boundary, MACGrid as MACGrid
from ._sim import (
    Buoyancy as Buoyancy,
    FluidState as FluidState,
    Guidance as Guidance,
    Obstacle as Obstacle,
    Simulation as Simulation,
    SimulationRecord as SimulationRecord,
    SimulationStatus as SimulationStatus,
    SmokeSource as SmokeSource,
    simulate as simulate,
)
from ._solve import (
    AbstractPressure as AbstractPressure,
    CGPressure as CGPressure,
    CGSettings as CGSettings,
    SpectralPressure as SpectralPressure,
)
