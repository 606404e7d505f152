from ._bspline import BSpline as BSpline, basis_functions as basis_functions
from ._flow import DirectedFlowSum as DirectedFlowSum, SplineFlow as SplineFlow
from ._from_path import design_from_path as design_from_path
