"""Public kinematics and dynamics functions.

Every function validates its inputs, casts the model to the inputs' dtype/device, then evaluates the
recursions; gradients come from the analytic Jacobians (:mod:`torch_cmtm.autograd`) unless the
gradient mode is ``"autograd"`` (the pure-autograd twin, see :func:`set_gradient_mode`).
"""
from __future__ import annotations

from typing import Optional

import torch

from . import _cpp, backend
from .algorithms import dynamics as dyn
from .model import Model
from .spatial import A, cmtm
from .validation import check_state, gravity_acc

__all__ = ["FKResult", "forward_kinematics", "inverse_dynamics", "joint_forces", "external_wrench", "zmp",
           "center_of_mass", "mass_matrix", "bias_forces"]


class FKResult:
    """Link states in ``model.link_names`` order: R (..., L, 3, 3), p (..., L, 3) in the world;
    v, w, dv, dw (..., L, 3) in the link frame; ``X`` (..., L, 18, 18) the world CMTM of each link."""

    __slots__ = ("R", "p", "v", "w", "dv", "dw")

    def __init__(self, R, p, v, w, dv, dw):
        self.R, self.p, self.v, self.w, self.dv, self.dw = R, p, v, w, dv, dw

    @property
    def twist(self) -> torch.Tensor:
        """The body twist ``[v; w]`` (..., L, 6) of every link, in the link frame."""
        return torch.cat((self.v, self.w), -1)

    @property
    def acc(self) -> torch.Tensor:
        """The body acceleration ``[dv; dw]`` (..., L, 6), the time derivative of :attr:`twist` (link frame)."""
        return torch.cat((self.dv, self.dw), -1)

    @property
    def X(self) -> torch.Tensor:
        """Eq. (10) for every link (formed on demand)."""
        return cmtm(A(self.p, self.R), self.twist, self.acc)

    def __iter__(self):
        return iter((self.R, self.p, self.v, self.w, self.dv, self.dw))


def forward_kinematics(model: Model, q, qd=None, qdd=None) -> FKResult:
    """Pose, body velocity and body acceleration of every link by CMTM products (no gravity)."""
    m, q, qd, qdd = check_state(model, "forward_kinematics", q, qd, qdd)
    R, p, v, a = backend.link_kinematics(m, q, qd, qdd)
    return FKResult(R, p, v[..., :3], v[..., 3:], a[..., :3], a[..., 3:])


def inverse_dynamics(model: Model, q, qd, qdd, gravity=None) -> torch.Tensor:
    """Joint torques ``tau`` (..., nv) (Eq. 36); a floating base's first 6 are its wrench in the base frame."""
    if gravity is None and not torch.compiler.is_compiling():
        tau = _cpp.rnea_fast(model, q, qd, qdd)  # the common call, validated in one pass (None otherwise)
        if tau is not None:
            return tau
    m, q, qd, qdd = check_state(model, "inverse_dynamics", q, qd, qdd, need=("q", "qd", "qdd"))
    return backend.rnea(m, q, qd, qdd, gravity_acc(m, gravity, q))


def joint_forces(model: Model, q, qd, qdd, gravity=None):
    """Per body: inertial forces ``f_b`` (Eq. 18) and joint constraint forces ``f_b^{p(b)}`` (Eq. 31),
    each (..., nb, 6) in the body frame (bodies are fixed-joint-merged links; see ``model.parent``)."""
    m, q, qd, qdd = check_state(model, "joint_forces", q, qd, qdd, need=("q", "qd", "qdd"))
    return backend.joint_forces(m, q, qd, qdd, gravity_acc(m, gravity, q))


def external_wrench(model: Model, q, qd, qdd, gravity=None) -> torch.Tensor:
    """``F_ex`` (..., 6) of Eq. (39): the wrench the world applies to the root, world frame, about the origin."""
    m, q, qd, qdd = check_state(model, "external_wrench", q, qd, qdd, need=("q", "qd", "qdd"))
    return backend.external_wrench(m, q, qd, qdd, gravity_acc(m, gravity, q))


def zmp(model: Model, q, qd, qdd, plane_height: float = 0.0, gravity=None) -> torch.Tensor:
    """Zero-moment point (..., 2) on the plane ``z = plane_height`` (Eq. 40 generalised; the formula is on
    the conventions page, docs/conventions.md)."""
    m, q, qd, qdd = check_state(model, "zmp", q, qd, qdd, need=("q", "qd", "qdd"))
    F = backend.external_wrench(m, q, qd, qdd, gravity_acc(m, gravity, q))
    return dyn.zmp_from_wrench(F, plane_height)


def center_of_mass(model: Model, q, qd=None, qdd=None):
    """CoM position (..., 3) in the world; with ``qd`` also its velocity, with ``qdd`` its acceleration.

    Returns the position alone, or a tuple ``(c, c_dot[, c_ddot])``.
    """
    m, q, qd_, qdd_ = check_state(model, "center_of_mass", q, qd, qdd)
    out = backend.center_of_mass(m, q, qd_, qdd_, qd is not None, qdd is not None)
    return out[0] if len(out) == 1 else tuple(out)


def mass_matrix(model: Model, q) -> torch.Tensor:
    """Joint-space inertia matrix (..., nv, nv) by the composite rigid body algorithm (= dtau/dqdd)."""
    m, q, qd, qdd = check_state(model, "mass_matrix", q)
    return backend.mass_matrix(m, q)


def bias_forces(model: Model, q, qd, gravity=None) -> torch.Tensor:
    """``tau(q, qd, qdd = 0)``: Coriolis, centrifugal and gravity terms (..., nv)."""
    m, q, qd, qdd = check_state(model, "bias_forces", q, qd, None, need=("q", "qd"))
    return backend.rnea(m, q, qd, torch.zeros_like(qd), gravity_acc(m, gravity, q))
