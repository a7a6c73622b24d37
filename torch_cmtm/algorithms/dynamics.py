"""Inverse dynamics on top of the CMTM forward pass (pure torch reference).

- link inertial forces ``f_b = M_b dv_b - [v_b .]^T M_b v_b`` (Eq. 18), gravity entering as the base
  acceleration ``-g`` (DESIGN.md);
- joint constraint forces ``f_b^{p(b)} = f_b + sum_{c in C(b)} A_c^{b -T} f_c^{b}`` (the force balance
  behind Eq. 31), torques ``tau_b = K_b^T f_b^{p(b)}`` (Eq. 36);
- the external wrench ``F_ex = f_W^{p(W)}`` (Eq. 39) in world coordinates about the origin, ZMP (Eq. 40
  on a plane of height h), centre of mass, and the composite-rigid-body mass matrix.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from ..model import Model
from ..spatial import cross_force_dual, transform_force
from .kinematics import BodyStates

__all__ = ["Forces", "body_forces", "external_wrench_from", "zmp_from_wrench", "com_from_states",
           "composite_inertias", "mass_matrix_from", "torques_from"]


class Forces(NamedTuple):
    f: torch.Tensor   # (..., nb, 6) inertial force of each body (Eq. 18), body frame
    fj: torch.Tensor  # (..., nb, 6) joint constraint force f_b^{p(b)} (Eq. 31), body frame


def body_forces(model: Model, bs: BodyStates) -> Forces:
    Mv = (model.M @ bs.v[..., None])[..., 0]
    f = (model.M @ bs.a[..., None])[..., 0] - cross_force_dual(bs.v, Mv)  # Eq. (18)
    fjs = list(f.unbind(-2))
    for b in range(model.nb - 1, 0, -1):  # children before parents
        par = model.parent[b]
        if par >= 0:
            fjs[par] = fjs[par] + transform_force(bs.Rr[..., b, :, :], bs.pr[..., b, :], fjs[b])
    return Forces(f, torch.stack(fjs, -2))


def torques_from(model: Model, fj: torch.Tensor) -> torch.Tensor:
    """Eq. (36): ``tau_b = K_b^T f_b^{p(b)}`` for every moving joint, in q order."""
    parts = []
    for b in range(model.nb):
        if model.nqj[b]:
            parts.append(fj[..., b, :] @ model.K[b])
    if not parts:
        return fj.new_zeros(fj.shape[:-2] + (0,))
    return torch.cat(parts, -1)


def external_wrench_from(model: Model, bs: BodyStates, fj: torch.Tensor) -> torch.Tensor:
    """Eq. (39): the world's wrench on the tree, world frame, about the world origin."""
    out = 0
    for b in range(model.nb):
        if model.parent[b] < 0:
            out = out + transform_force(bs.R[..., b, :, :], bs.p[..., b, :], fj[..., b, :])
    return out


def zmp_from_wrench(F: torch.Tensor, plane_height=0.0, eps: float = 1e-9) -> torch.Tensor:
    """Eq. (40) on the plane z = h: ``x = -(n_y - h f_x)/f_z``, ``y = (n_x + h f_y)/f_z``."""
    fz = F[..., 2]
    if not torch._C._functorch.is_functorch_wrapped_tensor(fz) and bool((fz.abs() <= eps).any()):
        raise ValueError("zmp: the vertical component of the external wrench is (close to) zero "
                         f"(min |f_z| = {float(fz.abs().min()):.3g} N): the ZMP is undefined "
                         "(no gravity, or a free fall?)")
    h = torch.as_tensor(plane_height, dtype=F.dtype, device=F.device)
    x = -(F[..., 4] - h * F[..., 0]) / fz
    y = (F[..., 3] + h * F[..., 1]) / fz
    return torch.stack((x, y), -1)


def com_from_states(model: Model, bs: BodyStates, with_vel: bool, with_acc: bool):
    """Centre of mass in the world and its first two time derivatives."""
    m = model.M[:, 0, 0]
    mtot = m.sum()
    if float(mtot.detach()) <= 0:
        raise ValueError(f"center_of_mass: model {model.name!r} has no mass")
    mc = torch.stack((-model.M[:, 4, 2], model.M[:, 3, 2], -model.M[:, 3, 1]), -1)  # m c from m [c x]
    Rmc = (bs.R @ mc[..., None])[..., 0]
    com = ((m[:, None] * bs.p + Rmc).sum(-2)) / mtot
    out = [com]
    if with_vel or with_acc:
        v, w = bs.v[..., :3], bs.v[..., 3:]
        # world velocity of each body's mass centre times its mass: R (m v + w x m c)
        mvel = m[:, None] * v + torch.linalg.cross(w, mc.expand_as(w))
        if with_vel:
            out.append((bs.R @ mvel[..., None])[..., 0].sum(-2) / mtot)
        if with_acc:
            dv, dw = bs.a[..., :3], bs.a[..., 3:]
            macc = m[:, None] * dv + torch.linalg.cross(dw, mc.expand_as(dw)) + torch.linalg.cross(w, mvel)
            out.append((bs.R @ macc[..., None])[..., 0].sum(-2) / mtot)
    return out


def composite_inertias(model: Model, bs: BodyStates) -> torch.Tensor:
    """``M^_b = M_b + sum_c B_c^T M^_c B_c`` (the M block of Eq. 33's H^), body frames."""
    from ..spatial import A_inv
    Mc = list(model.M.expand(bs.v.shape[:-1] + (6, 6)).unbind(-3))
    for b in range(model.nb - 1, 0, -1):
        par = model.parent[b]
        if par >= 0:
            B = A_inv(bs.pr[..., b, :], bs.Rr[..., b, :, :])
            Mc[par] = Mc[par] + B.transpose(-1, -2) @ Mc[b] @ B
    return torch.stack(Mc, -3)


def mass_matrix_from(model: Model, bs: BodyStates) -> torch.Tensor:
    """Composite rigid body algorithm: ``H_ij = S_i^T M^_{b(i)} S_j`` for ``b(j)`` an ancestor of ``b(i)``,
    with ``S`` the world-frame joint axes (``A_b K_b``) and ``M^`` composite inertias in the world frame."""
    from ..spatial import A, A_inv
    nv = model.nv
    batch = bs.v.shape[:-2]
    if nv == 0:
        return bs.v.new_zeros(batch + (0, 0))
    Mc = composite_inertias(model, bs)
    Aw = A(bs.p, bs.R)  # (..., nb, 6, 6)
    Bw = A_inv(bs.p, bs.R)
    Mw = Bw.transpose(-1, -2) @ Mc @ Bw
    db = torch.as_tensor(model.dof_body, device=bs.v.device)
    Kall = torch.cat([K for K in model.K if K.shape[1]], 1).T  # (nv, 6)
    Sw = (Aw.index_select(-3, db) @ Kall[..., None])[..., 0]  # (..., nv, 6)
    F = (Mw.index_select(-3, db) @ Sw[..., None])[..., 0]  # (..., nv, 6)
    anc = model.dof_ancestor_mask.to(bs.v.device)
    G = F @ Sw.transpose(-1, -2)  # G_ij = S_i^T M^_{b(i)} S_j
    L = torch.where(anc, G, torch.zeros_like(G))
    same = anc & anc.T
    return L + L.transpose(-1, -2) - torch.where(same, G, torch.zeros_like(G))
