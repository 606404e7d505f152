"""flowjax: differentiable design and control of incompressible flow for computer animation.

Every name here is public; nothing else is. See the documentation for the map from the
equations of Gates (1994) to the functions that implement them.
"""

import importlib.metadata

from ._field import (
    AbstractField as AbstractField,
    Dipole as Dipole,
    DirectedFlow as DirectedFlow,
    GeneralizedUniform as GeneralizedUniform,
    LineVortex as LineVortex,
    RigidMotion as RigidMotion,
    Sink as Sink,
    Source as Source,
    Superposition as Superposition,
    Uniform as Uniform,
    curl as curl,
    divergence as divergence,
    jacobian as jacobian,
    rotate as rotate,
    rotation_matrix as rotation_matrix,
    sample as sample,
    translate as translate,
)
from ._spline import BSpline as BSpline, SplineFlow as SplineFlow
from ._time import Keyframes as Keyframes

try:
    __version__ = importlib.metadata.version("flowjax-design")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"
