"""Stiff ODE solvers for diffrax: linearly-implicit Rosenbrock (Rodas) methods and Rosenbrock
W-methods with Jacobian reuse (ROS34PW2); a step control that also limits the change of a
monitored scalar (`MonitoredSteps`)."""

from .monitor import MonitoredSteps
from .rosenbrock import (
    AbstractRosenbrock,
    Rodas4,
    Rodas5P,
    RosenbrockInterpolation,
    RosenbrockTableau,
    rosenbrock_stats,
)
from .wmethod import ROS34PW2, AbstractWMethod, WState

__all__ = [
    "AbstractRosenbrock",
    "AbstractWMethod",
    "MonitoredSteps",
    "ROS34PW2",
    "Rodas4",
    "Rodas5P",
    "RosenbrockInterpolation",
    "RosenbrockTableau",
    "WState",
    "rosenbrock_stats",
]
