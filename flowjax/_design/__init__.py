from ._fit import (
    FitSolution as FitSolution,
    FitStep as FitStep,
    TargetReport as TargetReport,
    choose_jacobian as choose_jacobian,
    fit as fit,
    parameter_spec as parameter_spec,
)
from ._targets import (
    AbstractRegularizer as AbstractRegularizer,
    AbstractTarget as AbstractTarget,
    AvoidTarget as AvoidTarget,
    KineticEnergy as KineticEnergy,
    Magnitude as Magnitude,
    PathTarget as PathTarget,
    ReachTarget as ReachTarget,
    Smoothness as Smoothness,
)
