from ._blob import VortexBlob as VortexBlob
from ._population import (
    Turbulence as Turbulence,
    TurbulenceState as TurbulenceState,
    TurbulentField as TurbulentField,
    TurbulentFlow as TurbulentFlow,
    simulate_turbulence as simulate_turbulence,
)
from ._sampling import (
    AbstractDistribution as AbstractDistribution,
    AxisDistribution as AxisDistribution,
    KolmogorovSpectrum as KolmogorovSpectrum,
    LogNormal as LogNormal,
    UniformRange as UniformRange,
)
from ._source import TurbulentSource as TurbulentSource
