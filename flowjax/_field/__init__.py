from ._base import (
    AbstractField as AbstractField,
    Superposition as Superposition,
    as_point as as_point,
    curl as curl,
    divergence as divergence,
    jacobian as jacobian,
    prepare as prepare,
    sample as sample,
)
from ._directed import DirectedFlow as DirectedFlow, directed_velocity as directed_velocity
from ._motion import RigidMotion as RigidMotion, rotate as rotate, translate as translate
from ._point import (
    Dipole as Dipole,
    GeneralizedUniform as GeneralizedUniform,
    LineVortex as LineVortex,
    Sink as Sink,
    Source as Source,
    Uniform as Uniform,
    rotation_matrix as rotation_matrix,
)
from ._regions import AbstractRegion as AbstractRegion, Box as Box, Sphere as Sphere
from ._schema import Option as Option, Parameter as Parameter
