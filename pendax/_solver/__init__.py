"""Stiff ODE solvers for diffrax: linearly-implicit Rosenbrock (Rodas) methods."""

from .rosenbrock import (
    AbstractRosenbrock,
    Rodas4,
    Rodas5P,
    RosenbrockInterpolation,
    RosenbrockTableau,
    rosenbrock_stats,
)

__all__ = [
    "AbstractRosenbrock",
    "Rodas4",
    "Rodas5P",
    "RosenbrockInterpolation",
    "RosenbrockTableau",
    "rosenbrock_stats",
]
