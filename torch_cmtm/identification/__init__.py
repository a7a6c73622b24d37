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

__all__ = ["PARAMETER_NAMES", "Consistency", "check_physical_consistency", "inertial_parameters", "parameter_names",
           "physical_consistency", "pseudo_inertia", "parameters_from_pseudo_inertia", "REGRESSOR_KINDS",
           "external_wrench_regressor", "joint_torque_regressor"]
