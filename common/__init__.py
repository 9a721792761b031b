"""clarkeflow's library: the Clarke-coordinate math (pure numpy, no I/O).

Array rule: the **last axis holds one object**. ``(..., n)`` arrays are joint values
``[rho_1, ..., rho_n]`` of one segment (m, positive = shortening), ``(..., 2)`` arrays are Clarke
coordinates ``[rho_Re, rho_Im]`` (m). Leading axes are batch axes and broadcast; a single object
is a 1-D array (batch rank 0). Functions return new float64 arrays and raise ``ValueError`` with
the quantity, index, value and bound in the message on invalid input (wrong shapes, n < 3,
rank-deficient layouts, NaN/inf, negative limits).

Modules: :mod:`~common.clarke` (layouts, encoder/decoder, transcoding), :mod:`~common.kinematics`
(arc parameters, frames), :mod:`~common.sampling`, :mod:`~common.trajectory`,
:mod:`~common.control`, :mod:`~common.actuator`, :mod:`~common.switching`. This package imports no
middleware (zenoh, msgpack, rerun). Its subpackages, imported explicitly by whoever needs them:
:mod:`common.wire` (messages, keys, config: msgpack and tomllib, no zenoh) and
:mod:`common.runtime` (node, publisher, health, session, CLI: the only importers of zenoh).
Dependencies point one way: math <- wire <- runtime <- services <- tools.
"""

from . import actuator, clarke, control, kinematics, sampling, trajectory
from .actuator import PT1, FloatPT1, UniformNoise
from .clarke import (LAYOUT_RANK_TOL, ON_MANIFOLD_TOL_M, SYMMETRY_TOL, JointLayout, residual,
                     transcode, validate_clarke, validate_joints, validate_scalar)
from .control import ClarkeController
from .kinematics import backbone, bending, clarke_from_bending, segment_transform, to_crvis
from .sampling import FEASIBILITY_TOL_RAD, as_generator, feasibility_error, is_feasible, sample_clarke
from .trajectory import (HEPTIC_PEAK_ACCELERATION, HEPTIC_PEAK_VELOCITY,
                         HEPTIC_TAU_PEAK_ACCELERATION, LIMIT_REL_TOL, Motion, PlanMode, PointToPoint, Replan,
                         duration, heptic, manifold_limits, max_joint_rates, motion_state, plan, replan,
                         segment_durations, stop)

__all__ = [*clarke.__all__, *kinematics.__all__, *sampling.__all__, *trajectory.__all__, *control.__all__,
           *actuator.__all__]
"""Every module's public names (each module's ``__all__``, so a name is listed once)."""
