"""torch_cmtm: differentiable robot kinematics and dynamics with the comprehensive motion
transformation matrix (CMTM) of Ayusawa & Yoshida.

The top-level namespace holds the models, loaders, kinematics and dynamics functions, their analytic
Jacobians and the switches; the subpackages ``costs``, ``optim``, ``trajectory``, ``spatial``,
``so3``, ``loaders``, ``identification`` and ``algorithms`` are attributes of it after ``import torch_cmtm``. Conventions
(spatial vectors, frames, joint coordinates, tangent perturbations): the conventions page of the
documentation (docs/conventions.md).
"""
from . import so3, spatial
from .model import FIXED, FREE, PLANAR, PRISMATIC, REVOLUTE, SPHERICAL, Model, ModelBuilder, ModelError
from .loaders import MujocoStateMap, load_collision_geometry, load_mjcf, load_sdf, load_urdf
from .api import (FKResult, bias_forces, center_of_mass, contact_wrench, external_wrench, forward_dynamics,
                  forward_kinematics, inverse_dynamics, joint_forces, mass_matrix, mass_matrix_inverse, zmp)
from .backend import (get_backend, get_gradient_mode, gradient_mode, set_backend, set_gradient_mode,
                      use_backend)
from .integration import difference, integrate, rk4_step, rollout, semi_implicit_euler_step
from .jacobians import (center_of_mass_jacobians, external_wrench_jacobians, forward_dynamics_jacobians,
                        inverse_dynamics_jacobians, link_jacobian, link_state_jacobians, zmp_jacobians)
from ._cpp import ExtensionWarning
from ._config import config, show_config
from . import algorithms, costs, identification, loaders, optim, trajectory
from .identification import (BaseParameters, IdentificationError, IdentificationResult, LogCholeskyParameters,
                             base_parameters, external_wrench_regressor, fit_inertial_parameters,
                             identify_base_parameters, inertial_parameters, joint_torque_regressor,
                             physical_consistency, regressor_condition_number)

__version__ = "0.1.0"

__all__ = [
    # models and loaders
    "Model", "ModelBuilder", "ModelError", "load_urdf", "load_sdf", "load_mjcf", "MujocoStateMap",
    "load_collision_geometry",
    "FIXED", "REVOLUTE", "PRISMATIC", "SPHERICAL", "FREE", "PLANAR",
    # kinematics and dynamics
    "FKResult", "forward_kinematics", "inverse_dynamics", "joint_forces", "external_wrench", "zmp",
    "center_of_mass", "mass_matrix", "bias_forces",
    # forward dynamics, external wrenches, integration
    "forward_dynamics", "mass_matrix_inverse", "contact_wrench",
    "integrate", "difference", "semi_implicit_euler_step", "rk4_step", "rollout",
    # analytic Jacobians
    "inverse_dynamics_jacobians", "external_wrench_jacobians", "zmp_jacobians", "link_state_jacobians",
    "center_of_mass_jacobians", "link_jacobian", "forward_dynamics_jacobians",
    # dynamic parameter identification
    "inertial_parameters", "joint_torque_regressor", "external_wrench_regressor", "base_parameters",
    "BaseParameters", "regressor_condition_number", "identify_base_parameters", "IdentificationResult",
    "IdentificationError", "fit_inertial_parameters", "LogCholeskyParameters", "physical_consistency",
    # switches and diagnostics
    "set_backend", "get_backend", "use_backend", "set_gradient_mode", "get_gradient_mode", "gradient_mode",
    "ExtensionWarning", "config", "show_config",
    # subpackages
    "so3", "spatial", "algorithms", "loaders", "costs", "optim", "trajectory", "identification",
]
