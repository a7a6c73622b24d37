"""Public regressors: joint torques and the external wrench as linear functions of the inertial parameters.

``tau = einsum("...vbk,bk->...v", Y, phi)`` and ``F_ex = einsum("...sbk,bk->...s", Y_ex, phi)`` with
``phi = inertial_parameters(model)`` (nb, 10) (standard parameters, see
:mod:`torch_cmtm.identification.parameters`). Values from the C++ kernel (csrc/regressor.cpp) or the
torch reference (:mod:`torch_cmtm.algorithms.regressor`); gradients w.r.t. (q, qd, qdd) from the
regressor's closed form in the body states composed with the kinematics VJP (Eqs. 25-27), through
:class:`torch_cmtm.autograd.RegressorFn`.
"""
from __future__ import annotations

import torch

from .. import backend
from ..model import Model
from ..validation import check_state, gravity_acc

__all__ = ["joint_torque_regressor", "external_wrench_regressor", "regressor", "REGRESSOR_KINDS"]

REGRESSOR_KINDS = ("torque", "wrench", "both")
"""``"torque"``: the joint-torque regressor; ``"wrench"``: the external-wrench regressor; ``"both"``: the two
stacked along the rows (torque rows first)."""


def joint_torque_regressor(model: Model, q, qd, qdd, gravity=None, *, out=None) -> torch.Tensor:
    """The joint-torque regressor ``Y`` (..., nv, nb, 10): ``tau = einsum("...vbk,bk->...v", Y, phi)``.

    Columns: body b (``model.body_names[b]``) and its parameter k in
    ``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]`` (about the body frame's origin, body
    frame). ``Y[..., i, b, :]`` is nonzero only for bodies b in the subtree of dof i's body (Eqs. 31, 36): a
    fixed base's body 0 has zero columns; a floating base's first 6 rows are the base wrench in the base
    frame, as :func:`torch_cmtm.inverse_dynamics` returns it. Gravity (the model's unless given) enters as
    the base acceleration ``-g``. Equal to Pinocchio's ``computeJointTorqueRegressor`` with its columns
    matched by joint name (``model.body_joint_names``).

    Differentiable w.r.t. ``q``, ``qd``, ``qdd`` (analytic backward through the link-state Jacobians).
    ``out``: a contiguous tensor of the result's shape, dtype and device to write it into (returned), as
    torch's ``out=`` arguments; for loops that evaluate batches of one size repeatedly (the output is
    100 kB per Talos state, and a fresh tensor's first touch costs about as much as computing it). Not
    differentiable.

    >>> import torch, torch_cmtm as tc
    >>> b = tc.ModelBuilder()
    >>> _ = b.add_link("base").add_link("arm", mass=2.0, com=(0.0, 0.0, 0.5))
    >>> _ = b.add_joint("j", "revolute", "base", "arm", axis=(0, 1, 0))
    >>> model = b.build()
    >>> q, qd, qdd = (torch.tensor([[x]], dtype=torch.float64) for x in (0.3, 1.0, 2.0))
    >>> Y = tc.joint_torque_regressor(model, q, qd, qdd)
    >>> tau = torch.einsum("...vbk,bk->...v", Y, tc.inertial_parameters(model))
    >>> torch.allclose(tau, tc.inverse_dynamics(model, q, qd, qdd))
    True
    """
    return regressor(model, q, qd, qdd, "torque", gravity, who="joint_torque_regressor", out=out)


def external_wrench_regressor(model: Model, q, qd, qdd, gravity=None, *, out=None) -> torch.Tensor:
    """The external-wrench regressor ``Y_ex`` (..., 6, nb, 10): ``F_ex = einsum("...sbk,bk->...s", Y_ex, phi)``
    with ``F_ex`` of Eq. (39) as :func:`torch_cmtm.external_wrench` returns it (world frame, about the world
    origin): the base-link identification of the seed's reference [4], which needs no joint torque
    sensing. Every body contributes (a fixed base's body 0 included). Columns as in
    :func:`joint_torque_regressor`; differentiable w.r.t. ``q``, ``qd``, ``qdd``; ``out`` as there."""
    return regressor(model, q, qd, qdd, "wrench", gravity, who="external_wrench_regressor", out=out)


def regressor(model: Model, q, qd, qdd, kind: str = "torque", gravity=None, who: str = "regressor",
              out=None) -> torch.Tensor:
    """The regressor of ``kind`` (one of :data:`REGRESSOR_KINDS`): (..., rows, nb, 10) with rows nv, 6 or
    nv + 6 (``"both"``: torque rows, then the wrench rows); ``out`` as in :func:`joint_torque_regressor`."""
    if kind not in REGRESSOR_KINDS:
        raise ValueError(f"{who}: kind must be one of {REGRESSOR_KINDS}, got {kind!r}")
    m, q, qd, qdd = check_state(model, who, q, qd, qdd, need=("q", "qd", "qdd"))
    ba = gravity_acc(m, gravity, q)
    if out is not None:
        rows = {"torque": m.nv, "wrench": 6, "both": m.nv + 6}[kind]
        _check_out(who, out, q.shape[:-1] + (rows, m.nb, 10), q, qd, qdd)
        if kind != "both":
            return backend.regressor_values(m, q, qd, qdd, ba, kind, out)
    if kind == "both":
        Y = torch.cat((backend.regressor(m, q, qd, qdd, ba, "torque"),
                       backend.regressor(m, q, qd, qdd, ba, "wrench")), -3)
        return Y if out is None else out.copy_(Y)
    return backend.regressor(m, q, qd, qdd, ba, kind)


def _check_out(who: str, out, shape, q, *states) -> None:
    """``out`` can receive a regressor of ``shape``: a contiguous tensor of q's dtype and device, and no
    gradient asked for (``out=`` results are not differentiable)."""
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"{who}: out must be a torch.Tensor, got {type(out).__name__}")
    if tuple(out.shape) != tuple(shape):
        raise ValueError(f"{who}: out has shape {tuple(out.shape)}, expected {tuple(shape)}")
    if out.dtype != q.dtype or out.device != q.device:
        raise TypeError(f"{who}: out is {out.dtype} on {out.device}, expected {q.dtype} on {q.device} (as q)")
    if not out.is_contiguous():
        raise ValueError(f"{who}: out must be contiguous")
    if torch.is_grad_enabled() and (out.requires_grad or any(t.requires_grad for t in (q,) + states)):
        raise RuntimeError(f"{who}: out= results are not differentiable; call without out for gradients "
                           "(or under torch.no_grad())")
