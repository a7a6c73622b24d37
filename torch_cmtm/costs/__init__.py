"""Costs and constraints for trajectory optimisation on top of the CMTM kinematics and dynamics.

Samples are shaped ``(*batch, T, n)``. Build a :class:`Context` once per evaluation; every :class:`Term`
returns ``residual`` ``g (*batch, m)`` (feasible iff ``g <= 0``), ``penalty`` ``sum relu(g)^2`` and
``violation`` ``max relu(g)``::

    ctx = Context(model, q, qd, qdd)
    terms = [TorqueLimit(model, 0.1), ObstacleDistance(model, spheres, [Capsule(a, b, 0.05)], margin=0.05)]
    loss = total_penalty(terms, ctx).sum(); worst = max_violation(terms, ctx)
"""
from .base import Context, Cost, Term, max_violation, total_penalty
from .balance import WrenchLimit, ZMPSupport
from .collision import ObstacleDistance, SelfCollision
from .fcl_distance import fcl_signed_distance
from .geometry import Box, Capsule, Cylinder, HalfSpace, Mesh, Obstacle, Sphere
from .limits import JointPositionLimit, JointVelocityLimit, TorqueLimit
from .points import ViaPoint
from .smoothness import Smoothness

__all__ = ["Context", "Term", "Cost", "total_penalty", "max_violation", "TorqueLimit", "JointPositionLimit",
           "JointVelocityLimit", "ViaPoint", "ObstacleDistance", "SelfCollision", "ZMPSupport", "WrenchLimit",
           "Smoothness", "Sphere", "Capsule", "Box", "Cylinder", "HalfSpace", "Mesh", "Obstacle",
           "fcl_signed_distance"]
