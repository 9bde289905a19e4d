"""cannula_jax: equilibrium shapes of concentric-tube continuum robots in JAX.

The model is Rucker & Webster's energy model ("Parsimonious evaluation of concentric-tube
continuum robot equilibrium conformation", IEEE TBME 2009): bending and torsion
everywhere, arbitrary precurvature, any number of tubes, staggered tube ends and base
translations. Units are SI; tubes are listed innermost first.
"""

from . import examples as examples
from ._batched import BatchSolution as BatchSolution, solve_batch as solve_batch
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._calibrate import (
    Calibration as Calibration,
    IdentifiabilityWarning as IdentifiabilityWarning,
    calibrate as calibrate,
)
from ._compile import (
    compiler_options as compiler_options,
    enable_loop_kernels as enable_loop_kernels,
)
from ._equilibria import (
    Equilibria as Equilibria,
    SnapCheck as SnapCheck,
    equilibria as equilibria,
    equilibria_batch as equilibria_batch,
    snap_free as snap_free,
)
from ._force import (
    FORCE_RESULTS as FORCE_RESULTS,
    ForceEstimate as ForceEstimate,
    estimate_tip_force as estimate_tip_force,
)
from ._ik import (
    IK_RESULTS as IK_RESULTS,
    IKResult as IKResult,
    inverse_kinematics as inverse_kinematics,
)
from ._integrator import (
    AbstractIntegrator as AbstractIntegrator,
    Adaptive as Adaptive,
    FixedSteps as FixedSteps,
)
from ._jacobian import compliance as compliance, tip_jacobian as tip_jacobian
from ._measurements import (
    MeasurementFileError as MeasurementFileError,
    Measurements as Measurements,
    load_measurements as load_measurements,
    save_measurements as save_measurements,
)
from ._plot import (
    plot_backbone as plot_backbone,
    plot_calibration as plot_calibration,
    plot_sweep as plot_sweep,
    plot_twist as plot_twist,
    plot_workspace as plot_workspace,
)
from ._precurvature import (
    AbstractPrecurvature as AbstractPrecurvature,
    AbstractSmoothPrecurvature as AbstractSmoothPrecurvature,
    Arc as Arc,
    Helix as Helix,
    Piecewise as Piecewise,
    Straight as Straight,
)
from ._registration import Registration as Registration
from ._robot import NestingWarning as NestingWarning, Robot as Robot
from ._robot_file import (
    RobotFile as RobotFile,
    RobotFileError as RobotFileError,
    load_robot as load_robot,
    robot_from_dict as robot_from_dict,
    robot_to_dict as robot_to_dict,
    save_robot as save_robot,
)
from ._sampling import (
    actuation_from_unit as actuation_from_unit,
    actuation_limits as actuation_limits,
    sample_actuations as sample_actuations,
)
from ._solution import (
    RESULTS as RESULTS,
    ConvergenceError as ConvergenceError,
    Solution as Solution,
    UnstableEquilibriumWarning as UnstableEquilibriumWarning,
)
from ._solve import solve as solve
from ._stability import (
    two_tube_snap_free as two_tube_snap_free,
    two_tube_stability_parameter as two_tube_stability_parameter,
)
from ._sweep import Sweep as Sweep, sweep as sweep
from ._tube import Tube as Tube
from ._workspace import Workspace as Workspace, solve_many as solve_many, workspace as workspace

__version__ = "0.1.0"
