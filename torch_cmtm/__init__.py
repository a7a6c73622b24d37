"""torch_cmtm: differentiable robot kinematics and dynamics with the comprehensive motion
transformation matrix (CMTM) of Ayusawa & Yoshida."""
from . import so3, spatial
from .model import FIXED, FREE, PRISMATIC, REVOLUTE, SPHERICAL, Model, ModelBuilder, ModelError
from .loaders import MujocoStateMap, load_mjcf, load_urdf
from .api import (FKResult, bias_forces, center_of_mass, contact_wrench, external_wrench, forward_dynamics,
                  forward_kinematics, inverse_dynamics, joint_forces, mass_matrix, mass_matrix_inverse, zmp)
from .backend import get_backend, get_gradient_mode, gradient_mode, set_backend, set_gradient_mode
from .integration import difference, integrate, rk4_step, rollout, semi_implicit_euler_step
from .jacobians import (center_of_mass_jacobians, external_wrench_jacobians, forward_dynamics_jacobians,
                        inverse_dynamics_jacobians,
                        link_jacobian, link_state_jacobians, zmp_jacobians)

__version__ = "0.1.0"
