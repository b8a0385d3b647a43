"""Stiff ODE solvers for diffrax: linearly-implicit Rosenbrock (Rodas) methods and Rosenbrock
W-methods with Jacobian reuse (ROS34PW2); a step control that also limits the change of a
monitored scalar (`MonitoredSteps`); a step control whose steps take one of a fixed set of
sizes (`QuantizedSteps`)."""

from .monitor import MonitoredSteps
from .quantized import QuantizedSteps, quantize_step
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
    "QuantizedSteps",
    "ROS34PW2",
    "Rodas4",
    "Rodas5P",
    "RosenbrockInterpolation",
    "RosenbrockTableau",
    "WState",
    "quantize_step",
    "rosenbrock_stats",
]
