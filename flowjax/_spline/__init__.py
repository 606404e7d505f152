from ._bspline import BSpline as BSpline, basis_functions as basis_functions
from ._flow import SplineFlow as SplineFlow
