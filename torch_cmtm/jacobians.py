"""Public analytic Jacobians (seed Eqs. 27, 32, 38, 41-42), with respect to the tangent coordinates
``dchi = [dq; dpsi; dpsi_dot]`` of DESIGN.md (Pinocchio's convention), or to the coordinates passed
(rotation vectors) with ``tangent=False``. Computed by the paper's recursions, not by autograd.
"""
from __future__ import annotations

import torch

from . import backend
from .algorithms import derivatives as der
from .algorithms import dynamics as dyn
from .algorithms.dynamics import zmp_from_wrench, external_wrench_from
from .autograd import coordinate_jacobian
from .model import Model
from .so3 import skew
from .validation import check_state, gravity_acc

__all__ = ["inverse_dynamics_jacobians", "external_wrench_jacobians", "zmp_jacobians",
           "link_state_jacobians", "center_of_mass_jacobians", "link_jacobian"]


def _states(model, fn, q, qd, qdd, base_acc_fn, forces):
    m, q, qd, qdd = check_state(model, fn, q, qd, qdd)
    ba = base_acc_fn(m, q)
    bs, fr = backend.forward_states(m, q, qd, qdd, ba, with_forces=forces)
    return m, q, qd, qdd, bs, fr


def _to_coords(m, q, J, tangent):
    """Right-multiply the dq Jacobian by d(tangent)/d(q) when coordinates are asked for."""
    return J if tangent else J @ coordinate_jacobian(m, q)


def _q_block_to_coords(m, q, J):
    """For (..., X, 3, rows, nv) Jacobians: map the d/dq block (index 0 of dim -3) to coordinates."""
    C = coordinate_jacobian(m, q)
    extra = J.dim() - 3 - (q.dim() - 1)
    C = C.reshape(C.shape[:-2] + (1,) * extra + C.shape[-2:])
    return torch.cat(((J[..., 0, :, :] @ C).unsqueeze(-3), J[..., 1:, :, :]), -3)


def _dyn_jacobians(model, fn, q, qd, qdd, gravity):
    """(model, q, dtau, dF) and a thunk giving F_ex: fused in C++ when it applies."""
    m, q, qd, qdd = check_state(model, fn, q, qd, qdd)
    ba = gravity_acc(m, gravity, q)
    if backend.inertia_requires_grad(m):
        # inertias that require grad (model.with_inertial_parameters): the Jacobians are linear in them, and
        # the torch reference composes on them by autograd (the states carry no graph)
        bs, _ = backend.forward_states(m, q, qd, qdd, ba, with_forces=False)
        fr = dyn.body_forces(m, bs)
        dtau, dF = der.dynamics_jacobians(m, bs, fr, qd)
        return m, q, dtau, dF, lambda: external_wrench_from(m, bs, fr.fj)
    with torch.no_grad():
        if backend.fused_dynamics_ok(q, qd, qdd):
            dtau, dF = backend._cppd.rnea_jacobians(m, q, qd, qdd, ba)
            return m, q, dtau, dF, lambda: backend.external_wrench(m, q, qd, qdd, ba)
        bs, fr = backend.forward_states(m, q, qd, qdd, ba, with_forces=True)
        dtau, dF = backend.dynamics_jacobians(m, bs, fr, qd)
    return m, q, dtau, dF, lambda: external_wrench_from(m, bs, fr.fj)


def inverse_dynamics_jacobians(model: Model, q, qd, qdd, gravity=None, tangent: bool = True):
    """``(dtau_dq, dtau_dqd, dtau_dqdd)``, each (..., nv, nv): Eq. (38) ``N^ = K^T N`` with N of Eq. (32).

    ``dtau_dqdd`` is the mass matrix. Equal to Pinocchio's ``computeRNEADerivatives`` (dtau_dq, dtau_dv, M).
    """
    m, q, dtau, _, _ = _dyn_jacobians(model, "inverse_dynamics_jacobians", q, qd, qdd, gravity)
    return _to_coords(m, q, dtau[..., 0, :, :], tangent), dtau[..., 1, :, :], dtau[..., 2, :, :]


def external_wrench_jacobians(model: Model, q, qd, qdd, gravity=None, tangent: bool = True):
    """``(dF_dq, dF_dqd, dF_dqdd)``, each (..., 6, nv): the world's row ``N_(W,i)`` of Eq. (41)."""
    m, q, _, dF, _ = _dyn_jacobians(model, "external_wrench_jacobians", q, qd, qdd, gravity)
    return _to_coords(m, q, dF[..., 0, :, :], tangent), dF[..., 1, :, :], dF[..., 2, :, :]


def zmp_jacobians(model: Model, q, qd, qdd, plane_height=0.0, gravity=None, tangent: bool = True):
    """``(dzmp_dq, dzmp_dqd, dzmp_dqdd)``, each (..., 2, nv): Eq. (41) ``Z N_(W,i)`` with Z of Eq. (42)
    generalised to the plane ``z = plane_height``."""
    m, q, _, dF, wrench = _dyn_jacobians(model, "zmp_jacobians", q, qd, qdd, gravity)
    F = wrench()
    zmp_from_wrench(F, plane_height)  # raises when f_z ~ 0
    Z = der.zmp_matrix(F, plane_height).unsqueeze(-3)
    J = Z @ dF
    return _to_coords(m, q, J[..., 0, :, :], tangent), J[..., 1, :, :], J[..., 2, :, :]


def _link_jac(m, bs, qd):
    """Eq. (27) for every link: body Jacobians moved into each link frame by ``diag(Bo, Bo, Bo)``."""
    from .spatial import A_inv
    J = backend.state_jacobians(m, bs, qd)  # (..., nb, 3, 18, nv)
    idx = torch.as_tensor(m.link_body, device=J.device)
    Jl = J.index_select(-4, idx)
    Bo = A_inv(m.link_p, m.link_R)[:, None]  # (L, 1, 6, 6)
    return torch.cat([Bo @ Jl[..., 6 * i:6 * i + 6, :] for i in range(3)], -2)


def link_state_jacobians(model: Model, q, qd=None, qdd=None, tangent: bool = True):
    """``J_(j,k)`` of Eq. (27) for every link j: (..., L, 3, 18, nv).

    Index [..., l, i, :, :] with i = 0, 1, 2 for d/dq, d/dqd, d/dqdd; rows are (d alpha, d v, d dv) of the
    link in its own frame: ``d alpha`` is the local pose tangent ``[R^T dp; (R^T dR)^vee]``, v and dv the
    body twist and its derivative (Pinocchio's LOCAL velocity/acceleration derivatives).
    """
    m, q, qd, qdd, bs, _ = _states(model, "link_state_jacobians", q, qd, qdd, lambda m, q: backend._zero_acc(q), False)
    with torch.no_grad():
        J = _link_jac(m, bs, qd)
    return J if tangent else _q_block_to_coords(m, q, J)


def center_of_mass_jacobians(model: Model, q, qd=None, qdd=None, tangent: bool = True):
    """Jacobians of the CoM position, velocity and acceleration: a tuple of three (..., 3, 3, nv) tensors
    (d/dq, d/dqd, d/dqdd along dim -3), built from the body Jacobians of Eq. (27):
    ``dc = sum_b R_b (m_b d alpha_lin - [m c_b x] d theta) / m``, and likewise for the derivatives."""
    m, q, qd, qdd, bs, _ = _states(model, "center_of_mass_jacobians", q, qd, qdd, lambda m, q: backend._zero_acc(q), False)
    with torch.no_grad():
        J = backend.state_jacobians(m, bs, qd)  # (..., nb, 3, 18, nv)
    # closed form in the inertias: differentiable w.r.t. them when they require grad
    with torch.set_grad_enabled(backend.inertia_requires_grad(m)):
        mb = m.M[:, 0, 0]
        mtot = mb.sum()
        if float(mtot.detach()) <= 0:
            raise ValueError(f"center_of_mass_jacobians: model {m.name!r} has no mass")
        mc = torch.stack((-m.M[:, 4, 2], m.M[:, 3, 2], -m.M[:, 3, 1]), -1)
        v, w, dv, dw = bs.v[..., :3], bs.v[..., 3:], bs.a[..., :3], bs.a[..., 3:]
        y = mb[:, None] * v + torch.linalg.cross(w, mc.expand_as(w))
        z = mb[:, None] * dv + torch.linalg.cross(dw, mc.expand_as(dw)) + torch.linalg.cross(w, y)
        E = torch.eye(3, dtype=q.dtype, device=q.device)
        mE = mb[:, None, None] * E
        Z3 = torch.zeros_like(skew(y))
        Mc = skew(mc).expand_as(Z3)
        # rows of d(c, c_dot, c_ddot) w.r.t. dx_b = [d alpha (lin, ang), d v (lin, ang), d dv (lin, ang)]
        Cc = torch.cat((mE.expand_as(Z3), -Mc, Z3, Z3, Z3, Z3), -1)
        Cv = torch.cat((Z3, -skew(y), mE.expand_as(Z3), -Mc, Z3, Z3), -1)
        dy_dw = -skew(y) - skew(w) @ Mc  # d(w x y)/dw with y = m v + w x mc: -[y x] - [w x][mc x]
        Ca = torch.cat((Z3, -skew(z), skew(w) * mb[:, None, None], dy_dw, mE.expand_as(Z3), -Mc), -1)
        out = []
        for C in (Cc, Cv, Ca):
            RC = bs.R @ C  # (..., nb, 3, 18)
            out.append(torch.einsum("...bij,...bkjn->...kin", RC, J) / mtot)
    return tuple(out) if tangent else tuple(_q_block_to_coords(m, q, o) for o in out)


def link_jacobian(model: Model, q, link: str, offset=None, frame: str = "world", tangent: bool = True):
    """Geometric Jacobian (..., 6, nv) of a point fixed on ``link`` (``offset`` in the link frame):
    rows ``[linear; angular]`` velocity of that point, w.r.t. the joint velocities (Eq. 28, the pose block
    of Eq. 27). ``frame="world"``: world-aligned axes (pytorch_kinematics' ``jacobian``, Pinocchio's
    LOCAL_WORLD_ALIGNED); ``frame="local"``: the link's axes (Pinocchio's LOCAL).

    Built from one forward pass: the world joint axes ``A_b K_b`` of the link's ancestors, moved to the
    point. Differentiable w.r.t. ``q`` (through the forward pass's analytic backward). ``tangent=False``
    maps columns to rotation-vector coordinates (d/dq instead of the local tangent).
    """
    from .autograd import coordinate_jacobian
    if frame not in ("world", "local"):
        raise ValueError(f"link_jacobian: frame must be 'world' or 'local', got {frame!r}")
    m, q, qd, qdd = check_state(model, "link_jacobian", q)
    li = m.link(link)
    b = m.link_body[li]
    bs = backend.body_kinematics(m, q, qd, qdd)
    off = torch.zeros(3, dtype=q.dtype, device=q.device) if offset is None else \
        torch.as_tensor(offset, dtype=q.dtype, device=q.device)
    if off.shape[-1:] != (3,):
        raise ValueError(f"link_jacobian: offset must have shape (3,), got {tuple(off.shape)}")
    R_b, p_b = bs.R[..., b, :, :], bs.p[..., b, :]
    R_l = R_b @ m.link_R[li]
    point = p_b + (R_b @ (m.link_p[li] + (m.link_R[li] @ off[..., None])[..., 0])[..., None])[..., 0]
    anc = set(m.ancestors[b])
    blocks = []
    for k in range(m.nb):
        n = m.nqj[k]
        if n == 0:
            continue
        if k not in anc:
            blocks.append(q.new_zeros(q.shape[:-1] + (6, n)))
            continue
        Rk, pk = bs.R[..., k, :, :], bs.p[..., k, :]
        ang = Rk @ m.K[k][3:]  # world joint axes: R_k K (angular), R_k K (linear) + moment arm
        lin = Rk @ m.K[k][:3] + torch.linalg.cross(ang, (point - pk)[..., :, None].expand_as(ang), dim=-2)
        blocks.append(torch.cat((lin, ang), -2))
    J = torch.cat(blocks, -1) if blocks else q.new_zeros(q.shape[:-1] + (6, 0))
    if frame == "local":
        Rt = R_l.transpose(-1, -2)
        J = torch.cat((Rt @ J[..., :3, :], Rt @ J[..., 3:, :]), -2)
    return J if tangent else J @ coordinate_jacobian(m, q)
