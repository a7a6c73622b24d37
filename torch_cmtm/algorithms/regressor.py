"""Inverse dynamics linear in the inertial parameters: the regressors (pure torch reference).

Each body's inertia ``M_b`` of Eq. (16) is linear in its ten standard parameters, in Pinocchio's order
(``Inertia.toDynamicParameters``)::

    phi_b = [m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]

with ``h = m c`` the first moment and ``I`` the rotational inertia about the body frame's origin, both in
the body frame: ``M_b = [[m E, -[h x]], [[h x], I]]``. The body's inertial force of Eq. (18),
``f_b = M_b dv_b - [v_b .]^T M_b v_b``, is then ``f_b = Yb(v_b, dv_b) phi_b`` with the 6 x 10 matrix::

    Yb = [[ a',  [dw x] + [w x]^2,  0                  ],
          [ 0,  -[a' x],            L(dw) + [w x] L(w) ]],    a' = dv_lin + w x v_lin,

where ``L(x)`` is the 3 x 6 matrix with ``L(x) [I_xx, I_xy, I_yy, I_xz, I_yz, I_zz] = I x``. Gravity enters
as the base acceleration ``-g``, so ``dv`` is the body acceleration of the forward pass with gravity.

Moved to the world frame about the origin, ``W_b = A_b^{-T} Yb`` (A_b the body's world pose, Eq. 6), the
regressors are closed-form functions of the body states (R, p world; v, dv body frame):

- the external wrench of Eq. (39) is the sum of every body's world inertial wrench:
  ``F_ex = sum_b W_b phi_b``;
- the torque of dof i, ``tau_i = K_i^T f_{b(i)}^{p(b(i))}`` (Eqs. 31, 36), collects the bodies d of the
  subtree of b(i): ``Y[i, d] = S_i^T W_d`` with ``S_i = A_{b(i)} K_i`` the world joint axis, zero for the
  other bodies. A fixed base's body 0 has no dof: its columns are zero.

Their vector-Jacobian products (:func:`regressor_vjp`) map a cotangent of Y to cotangents of the body
states; the kinematics VJP (Eqs. 25-27) then carries them to (q, qd, qdd).
"""
from __future__ import annotations

from typing import Tuple

import torch

from ..so3 import skew
from ..spatial import transform_force, transform_motion
from .kinematics import BodyStates

__all__ = ["PARAMETER_NAMES", "KINDS", "inertia_from_parameters", "parameters_from_inertia", "body_regressor",
           "world_regressors", "dof_body_mask", "regressor_from_states", "regressor_vjp", "n_rows"]

#: Names of the ten standard inertial parameters of a body, in the order of ``phi_b`` (Pinocchio's
#: ``Inertia.toDynamicParameters``): mass, first moment ``m c``, rotational inertia about the body origin.
PARAMETER_NAMES = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
"""Names of the ten standard parameters of a body, in order."""

KINDS = ("torque", "wrench")
"""The regressors: ``"torque"`` (..., nv, nb, 10) of the joint torques, ``"wrench"`` (..., 6, nb, 10) of F_ex."""


# ------------------------------------------------------------------------------------------------------
# parameters <-> Eq. (16)
# ------------------------------------------------------------------------------------------------------

def _sym(I6: torch.Tensor) -> torch.Tensor:
    """[I_xx, I_xy, I_yy, I_xz, I_yz, I_zz] (..., 6) -> the symmetric 3 x 3."""
    xx, xy, yy, xz, yz, zz = I6.unbind(-1)
    return torch.stack((torch.stack((xx, xy, xz), -1), torch.stack((xy, yy, yz), -1),
                        torch.stack((xz, yz, zz), -1)), -2)


def inertia_from_parameters(phi: torch.Tensor) -> torch.Tensor:
    """Eq. (16) from the standard parameters: (..., 10) -> (..., 6, 6) ``[[m E, -[h x]], [[h x], I]]``.

    Linear (and differentiable) in ``phi``; any 10-vector gives a matrix of this structure, physically
    consistent or not.
    """
    m, h, I = phi[..., 0], phi[..., 1:4], _sym(phi[..., 4:10])
    H = skew(h)
    E = torch.eye(3, dtype=phi.dtype, device=phi.device)
    top = torch.cat((m[..., None, None] * E, -H), -1)
    return torch.cat((top, torch.cat((H, I), -1)), -2)


def parameters_from_inertia(M: torch.Tensor) -> torch.Tensor:
    """The standard parameters (..., 10) of Eq. (16) inertias (..., 6, 6) (the inverse of
    :func:`inertia_from_parameters` on matrices of that structure)."""
    h = torch.stack((M[..., 5, 1], M[..., 3, 2], M[..., 4, 0]), -1)  # [h x] in the lower-left block
    I = M[..., 3:, 3:]
    I6 = torch.stack((I[..., 0, 0], I[..., 0, 1], I[..., 1, 1], I[..., 0, 2], I[..., 1, 2], I[..., 2, 2]), -1)
    return torch.cat((M[..., 0, 0, None], h, I6), -1)


# ------------------------------------------------------------------------------------------------------
# forward
# ------------------------------------------------------------------------------------------------------

def _L(x: torch.Tensor) -> torch.Tensor:
    """``L(x)`` (..., 3, 6) with ``L(x) [I_xx, I_xy, I_yy, I_xz, I_yz, I_zz] = I x``."""
    x0, x1, x2 = x.unbind(-1)
    z = torch.zeros_like(x0)
    return torch.stack((torch.stack((x0, x1, z, x2, z, z), -1), torch.stack((z, x0, x1, z, x2, z), -1),
                        torch.stack((z, z, z, x0, x1, x2), -1)), -2)


def _Lt(G: torch.Tensor) -> torch.Tensor:
    """The adjoint of :func:`_L`: ``<G, L(x)> = x . Lt(G)`` for G (..., 3, 6)."""
    return torch.stack((G[..., 0, 0] + G[..., 1, 1] + G[..., 2, 3], G[..., 0, 1] + G[..., 1, 2] + G[..., 2, 4],
                        G[..., 0, 3] + G[..., 1, 4] + G[..., 2, 5]), -1)


def _ax(G: torch.Tensor) -> torch.Tensor:
    """``<G, [x x]> = x . ax(G)`` for G (..., 3, 3)."""
    return torch.stack((G[..., 2, 1] - G[..., 1, 2], G[..., 0, 2] - G[..., 2, 0], G[..., 1, 0] - G[..., 0, 1]), -1)


def body_regressor(v: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """``Yb(v, dv)`` (..., 6, 10) with ``f = M dv - [v .]^T M v = Yb phi`` (Eq. 18), body frame."""
    vl, w, dw = v[..., :3], v[..., 3:], a[..., 3:]
    ap = a[..., :3] + torch.linalg.cross(w, vl)
    W = skew(w)
    z31 = torch.zeros_like(ap[..., None])
    top = torch.cat((ap[..., None], skew(dw) + W @ W, torch.zeros_like(ap[..., None]).expand(ap.shape + (6,))), -1)
    bot = torch.cat((z31, -skew(ap), _L(dw) + W @ _L(w)), -1)
    return torch.cat((top, bot), -2)


def world_regressors(model, bs: BodyStates) -> Tuple[torch.Tensor, torch.Tensor]:
    """``W`` (..., nb, 6, 10): every body's inertial-wrench regressor in the world frame about the origin,
    ``A_b^{-T} Yb``; ``S`` (..., nv, 6): the world joint axes ``A_{b(i)} K_i`` of every dof."""
    Yb = body_regressor(bs.v, bs.a)
    W = transform_force(bs.R[..., None, :, :], bs.p[..., None, :], Yb.transpose(-1, -2)).transpose(-1, -2)
    db = torch.as_tensor(model.dof_body, dtype=torch.long, device=bs.v.device)
    S = transform_motion(bs.R.index_select(-3, db), bs.p.index_select(-2, db), _dof_axes(model))
    return W, S


def _dof_axes(model) -> torch.Tensor:
    """The columns of every ``K_b`` in dof order (nv, 6)."""
    cols = [K.T for K in model.K if K.shape[1]]
    return torch.cat(cols, 0) if cols else model.M.new_zeros(0, 6)


def dof_body_mask(model) -> torch.Tensor:
    """(nv, nb) bool: body d is in the subtree of the body of dof i (the nonzero pattern of the torque
    regressor). Cached on the model."""
    cached = model.__dict__.get("_dof_body_mask")
    if cached is None:
        rows = [[bool(bi in model.ancestors[d]) for d in range(model.nb)] for bi in model.dof_body]
        cached = torch.tensor(rows, dtype=torch.bool).reshape(model.nv, model.nb)
        model._dof_body_mask = cached
    return cached.to(model.M.device)


def n_rows(model, kind: str) -> int:
    """Rows of the regressor of ``kind``: nv (torque) or 6 (wrench)."""
    return model.nv if kind == "torque" else 6


def regressor_from_states(model, bs: BodyStates, kind: str) -> torch.Tensor:
    """The joint-torque regressor (..., nv, nb, 10) or the external-wrench regressor (..., 6, nb, 10) from
    the body states of a forward pass whose base acceleration was ``-g``."""
    W, S = world_regressors(model, bs)
    if kind == "wrench":
        return W.permute(*range(W.dim() - 3), -2, -3, -1)
    Y = torch.einsum("...is,...dsk->...idk", S, W)
    return Y * dof_body_mask(model)[:, :, None].to(Y.dtype)


# ------------------------------------------------------------------------------------------------------
# vector-Jacobian product
# ------------------------------------------------------------------------------------------------------

def _body_regressor_vjp(v: torch.Tensor, a: torch.Tensor, G: torch.Tensor):
    """Cotangents of (v, dv) (..., 6) from a cotangent G (..., 6, 10) of :func:`body_regressor`."""
    vl, w, dw = v[..., :3], v[..., 3:], a[..., 3:]
    ap = a[..., :3] + torch.linalg.cross(w, vl)
    W = skew(w)
    G0, Gt, Gb, GI = G[..., :3, 0], G[..., :3, 1:4], G[..., 3:, 1:4], G[..., 3:, 4:]
    g_ap = G0 - _ax(Gb)
    # <Gt, [dw x] + W W>, <GI, L(dw) + W L(w)>
    g_dw = _ax(Gt) + _Lt(GI)
    g_w = -_ax(Gt @ W + W @ Gt) + _ax(GI @ _L(w).transpose(-1, -2)) + _Lt(W.transpose(-1, -2) @ GI)
    # a' = dv_lin + w x v_lin
    g_w = g_w + torch.linalg.cross(vl, g_ap)
    g_vl = torch.linalg.cross(g_ap, w)
    return torch.cat((g_vl, g_w), -1), torch.cat((g_ap, g_dw), -1)


def regressor_vjp(model, bs: BodyStates, G: torch.Tensor, kind: str):
    """Cotangents ``(gR, gp, gv, ga)`` of the body states (the inputs of the kinematics VJP) from a cotangent
    ``G`` of :func:`regressor_from_states` (its shape)."""
    W, S = world_regressors(model, bs)
    if kind == "wrench":
        gW = G.permute(*range(G.dim() - 3), -2, -3, -1)
        gS = None
    else:
        Gm = G * dof_body_mask(model)[:, :, None].to(G.dtype)
        gW = torch.einsum("...is,...idk->...dsk", S, Gm)
        gS = torch.einsum("...dsk,...idk->...is", W, Gm)
    R, p = bs.R, bs.p
    Yb = body_regressor(bs.v, bs.a)
    # W = A^{-T} Yb column by column: top = R f, bottom = p x (R f) + R n
    f, n = Yb[..., :3, :], Yb[..., 3:, :]
    u = R @ f
    gt, gb = gW[..., :3, :], gW[..., 3:, :]
    pe = p[..., :, None].expand_as(u)
    g_u = gt + torch.linalg.cross(gb, pe, dim=-2)
    gp = torch.linalg.cross(u, gb, dim=-2).sum(-1)
    gR = g_u @ f.transpose(-1, -2) + gb @ n.transpose(-1, -2)
    gYb = torch.cat((R.transpose(-1, -2) @ g_u, R.transpose(-1, -2) @ gb), -2)
    gv, ga = _body_regressor_vjp(bs.v, bs.a, gYb)
    if gS is not None:
        # S_i = [R k_l + p x (R k_a); R k_a] for the body b(i) of dof i
        K = _dof_axes(model)
        db = torch.as_tensor(model.dof_body, dtype=torch.long, device=G.device)
        Rb, pb = R.index_select(-3, db), p.index_select(-2, db)
        kl, ka = K[:, :3], K[:, 3:]
        Rka = (Rb @ ka[..., None])[..., 0]
        gl, ga_ = gS[..., :3], gS[..., 3:]
        g_Rka = ga_ + torch.linalg.cross(gl, pb)
        gpb = torch.linalg.cross(Rka, gl)
        gRb = gl[..., :, None] * kl[..., None, :] + g_Rka[..., :, None] * ka[..., None, :]
        gR = gR.index_add(-3, db, gRb)
        gp = gp.index_add(-2, db, gpb)
    return gR, gp, gv, ga
