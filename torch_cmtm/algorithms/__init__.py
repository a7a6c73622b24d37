"""The recursions of the CMTM framework (pure-torch reference implementations).

Each algorithm is one module here, with its C++ twin of the same names in ``csrc/``; the public
functions (:mod:`torch_cmtm.api`, :mod:`torch_cmtm.jacobians`) check their inputs and dispatch to one of
the two.
"""
from . import derivatives, dynamics, forward_dynamics, kinematics

__all__ = ["kinematics", "dynamics", "derivatives", "forward_dynamics"]
