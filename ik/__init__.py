"""Pure kinematics of the Meca500 with a rigid tool and the RCM-constrained IK (no I/O)."""

from .kinematics import Meca500, mdh_matrix
from .params import DEFAULT_LIMITS, LIMIT_SETS, MODIFIED_LIMITS, JointLimits
from .rcm import IkResult, RcmSolver, point_to_segment_distance

__all__ = [
    "Meca500",
    "mdh_matrix",
    "JointLimits",
    "DEFAULT_LIMITS",
    "MODIFIED_LIMITS",
    "LIMIT_SETS",
    "IkResult",
    "RcmSolver",
    "point_to_segment_distance",
]
