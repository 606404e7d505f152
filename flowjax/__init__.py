"""flowjax: differentiable design and control of incompressible flow for computer animation.

Every name here is public; nothing else is. See the documentation for the map from the
equations of Gates (1994) to the functions that implement them.
"""

import importlib.metadata

from ._field import (
    AbstractField as AbstractField,
    curl as curl,
    Dipole as Dipole,
    DirectedFlow as DirectedFlow,
    divergence as divergence,
    GeneralizedUniform as GeneralizedUniform,
    jacobian as jacobian,
    LineVortex as LineVortex,
    RigidMotion as RigidMotion,
    rotate as rotate,
    rotation_matrix as rotation_matrix,
    sample as sample,
    Sink as Sink,
    Source as Source,
    Superposition as Superposition,
    translate as translate,
    Uniform as Uniform,
)

try:
    __version__ = importlib.metadata.version("flowjax-design")
except importlib.metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"
