"""torch_cmtm: differentiable robot kinematics and dynamics with the comprehensive motion
transformation matrix (CMTM) of Ayusawa & Yoshida."""
from . import so3, spatial
from .model import FIXED, FREE, PRISMATIC, REVOLUTE, SPHERICAL, Model, ModelBuilder, ModelError
from .loaders import MujocoStateMap, load_collision_geometry, load_mjcf, load_urdf
from .api import (FKResult, bias_forces, center_of_mass, external_wrench, forward_kinematics,
                  inverse_dynamics, joint_forces, mass_matrix, zmp)
from .backend import get_backend, get_gradient_mode, gradient_mode, set_backend, set_gradient_mode
from .jacobians import (center_of_mass_jacobians, external_wrench_jacobians, inverse_dynamics_jacobians,
                        link_jacobian, link_state_jacobians, zmp_jacobians)
from . import identification
from .identification import (BaseParameters, IdentificationError, IdentificationResult, LogCholeskyParameters,
                             base_parameters, external_wrench_regressor, fit_inertial_parameters,
                             identify_base_parameters, inertial_parameters, joint_torque_regressor,
                             physical_consistency, regressor_condition_number)

__version__ = "0.1.0"
