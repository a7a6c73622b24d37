"""Dynamic parameter identification: regressors, base parameters, least-squares identification, the
regressor's condition number (the persistently-exciting-trajectory cost of the seed's section 3.2) and
physically consistent fitting.

- :mod:`.parameters`: standard parameters per body, checks, physical consistency;
- :mod:`.regressor`: ``joint_torque_regressor``, ``external_wrench_regressor``;
- :mod:`.base_parameters`: the identifiable combinations (Gautier's QR with column pivoting);
- :mod:`.estimation`: ``identify_base_parameters``, ``regressor_condition_number``;
- :mod:`.physical`: the log-Cholesky parameterisation and ``fit_inertial_parameters``.
"""
from .parameters import (PARAMETER_NAMES, Consistency, check_physical_consistency, inertial_parameters,
                         parameter_names, physical_consistency, pseudo_inertia, parameters_from_pseudo_inertia)
from .regressor import REGRESSOR_KINDS, external_wrench_regressor, joint_torque_regressor
from .base_parameters import BaseParameters, base_parameters, random_states
from .estimation import IdentificationError, IdentificationResult, identify_base_parameters, regressor_condition_number
from .physical import (FitInfo, LogCholeskyParameters, fit_inertial_parameters, log_cholesky_from_parameters,
                       parameters_from_log_cholesky)

__all__ = ["PARAMETER_NAMES", "Consistency", "check_physical_consistency", "inertial_parameters", "parameter_names",
           "physical_consistency", "pseudo_inertia", "parameters_from_pseudo_inertia", "REGRESSOR_KINDS",
           "external_wrench_regressor", "joint_torque_regressor", "BaseParameters", "base_parameters", "random_states",
           "IdentificationError", "IdentificationResult", "identify_base_parameters", "regressor_condition_number",
           "FitInfo", "LogCholeskyParameters", "fit_inertial_parameters", "log_cholesky_from_parameters",
           "parameters_from_log_cholesky"]
