"""pendax: differentiable dynamics and control of n-body planar pendulums.

Importing pendax enables JAX's 64-bit mode (`jax_enable_x64`), the one global setting it
changes: every array pendax makes is float64. The paper's tolerances (rtol 1e-7, atol 1e-10)
and the sliding-mode gain beta/eps = 1e9 are beyond float32.
"""

import jax

from ._version import __version__ as __version__

jax.config.update("jax_enable_x64", True)

from . import solvers as solvers
from ._bodies import Body as Body
from ._bodies import l_body as l_body
from ._bodies import polygon_area_centroid_inertia as polygon_area_centroid_inertia
from ._bodies import polygon_body as polygon_body
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._chain import mass_matrix_product as mass_matrix_product
from ._chain import mass_matrix_solve as mass_matrix_solve
from ._closed_loop import CoupledLoop as CoupledLoop
from ._closed_loop import NominalLoop as NominalLoop
from ._closed_loop import SimulationError as SimulationError
from ._closed_loop import TrackingErrorLoop as TrackingErrorLoop
from ._closed_loop import solve_loop as solve_loop
from ._control import ControlDiagnostics as ControlDiagnostics
from ._control import LyapunovController as LyapunovController
from ._control import SlidingModeController as SlidingModeController
from ._control import fundamental_control as fundamental_control
from ._damping import cubic_damping as cubic_damping
from ._damping import damping_forces as damping_forces
from ._damping import damping_matrix as damping_matrix
from ._damping import dissipation_rate as dissipation_rate
from ._damping import hinge_torques as hinge_torques
from ._dynamics import CHAIN_MIN_N as CHAIN_MIN_N
from ._dynamics import cm_positions as cm_positions
from ._dynamics import coriolis_matrix as coriolis_matrix
from ._dynamics import energy as energy
from ._dynamics import forward_dynamics as forward_dynamics
from ._dynamics import generalized_forces as generalized_forces
from ._dynamics import gravity_forces as gravity_forces
from ._dynamics import hinge_positions as hinge_positions
from ._dynamics import kinetic_energy as kinetic_energy
from ._dynamics import mass_matrix as mass_matrix
from ._dynamics import potential_energy as potential_energy
from ._dynamics import spd_solve as spd_solve
from ._equilibrium import equilibrium_stiffness as equilibrium_stiffness
from ._equilibrium import static_equilibrium as static_equilibrium
from ._gains import GAIN_NAMES as GAIN_NAMES
from ._gains import GainMap as GainMap
from ._lyapunov import AbstractLyapunov as AbstractLyapunov
from ._lyapunov import CustomLyapunov as CustomLyapunov
from ._lyapunov import QuadraticLyapunov as QuadraticLyapunov
from ._lyapunov import lyapunov_constraint as lyapunov_constraint
from ._objectives import OBJECTIVE_TERMS as OBJECTIVE_TERMS
from ._objectives import Trajectory as Trajectory
from ._objectives import TuningProblem as TuningProblem
from ._objectives import make_objective as make_objective
from ._objectives import make_problem as make_problem
from ._objectives import objective_terms as objective_terms
from ._objectives import trajectory as trajectory
from ._objectives import value_and_grad as value_and_grad
from ._paper import PAPER_CASES as PAPER_CASES
from ._paper import PaperCase as PaperCase
from ._paper import paper_case as paper_case
from ._pendulum import PAPER_ACTUAL_DENSITIES as PAPER_ACTUAL_DENSITIES
from ._pendulum import PAPER_DENSITY as PAPER_DENSITY
from ._pendulum import Pendulum as Pendulum
from ._pendulum import paper_pendulum as paper_pendulum
from ._report import PRESETS as PRESETS
from ._report import parse_objective as parse_objective
from ._report import run_tuning_report as run_tuning_report
from ._robust import beta_required as beta_required
from ._robust import propose_beta as propose_beta
from ._simulate import NominalResult as NominalResult
from ._simulate import UncertainResult as UncertainResult
from ._simulate import simulate as simulate
from ._simulate import simulate_uncertain as simulate_uncertain
from ._solver import ROS34PW2 as ROS34PW2
from ._solver import AbstractRosenbrock as AbstractRosenbrock
from ._solver import AbstractWMethod as AbstractWMethod
from ._solver import Rodas4 as Rodas4
from ._solver import Rodas5P as Rodas5P
from ._solver import rosenbrock_stats as rosenbrock_stats
from ._sweeps import SweepChunk as SweepChunk
from ._sweeps import SweepResult as SweepResult
from ._sweeps import SweepStats as SweepStats
from ._sweeps import solve_nominal_dense as solve_nominal_dense
from ._sweeps import sweep as sweep
from ._sweeps import sweep_pendulums as sweep_pendulums
from ._tuning import TuningError as TuningError
from ._tuning import TuningResult as TuningResult
from ._tuning import tune as tune
from ._uncertainty import Normal as Normal
from ._uncertainty import UncertaintyModel as UncertaintyModel
from ._uncertainty import UncertaintySpec as UncertaintySpec
from ._uncertainty import Uniform as Uniform
from ._uncertainty import paper_uncertainty as paper_uncertainty
from ._uncertainty import parse_uncertainty as parse_uncertainty
from ._uncertainty import sample_actual_pendulums as sample_actual_pendulums
