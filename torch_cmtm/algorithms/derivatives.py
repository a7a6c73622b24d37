"""Analytic Jacobians of the CMTM framework (seed section 2.3, Eqs. 24-35, and 3.2, Eqs. 36-42).

Notation (body b, parent p(b), all in the body frame unless named ``world``):
``B_b = (A_b^{p(b)})^-1`` the inverse relative transform, ``vj_b = K_b psi_b`` the joint twist,
``vp_b = B_b v_p``, ``ap_b = B_b dv_p`` the parent's twist/acceleration seen in b (from the forward pass),
``dx_b = [d alpha_b; d v_b; d dv_b]`` (Eq. 11), ``dchi_b = [dq_b; dpsi_b; dpsi_dot_b]`` (Eq. 21) with
``dq`` the local (right) tangent of the conventions page (docs/conventions.md).

The paper's ``X^ = S_b^-1 X_b^{p(b)-1} S_p`` of Eq. (25) and ``J_(b,b) = S_b^-1 S(vj, aj) G_b`` of Eq. (27)
are sparse; written out (derived here from Eqs. 10-13, and checked against the dense 18x18 products in the
tests) they are::

  X^_b:    d alpha_b = B d alpha_p,   d v_b = B d v_p,   d dv_b = B d dv_p - [vj .] B d v_p
  J_(b,b): d alpha_b = K dq,          d v_b = [vp .] K dq + K dpsi,
           d dv_b = ([ap .] - [vj .][vp .]) K dq + [vp .] K dpsi + K dpsi_dot.

With ``H_b = [0, -D_b, M_b]`` (Eqs. 19-20; ``D = [(M v) ^.] + [v .]^T M``, docs/conventions.md) the recursion of
Eq. (33) keeps the first block of ``H^`` zero and reads, for ``H^_b = [0, Dh_b, Mh_b]``::

  Mh_b = M_b + sum_c B_c^T Mh_c B_c,    Dh_b = -D_b + sum_c B_c^T (Dh_c - Mh_c [vj_c .]) B_c     (Eq. 33)

and the joint-force Jacobian of Eq. (32) is ``N_(j,k) = H^_j X^_{j<-k} J_(k,k)`` for ``k`` on the path to the
root and ``B_{k->j}^T Y_k`` with ``Y_k = H^_k J_(k,k) - [f_k^{p(k)} ^.] K_k [E 0 0]`` for descendants; torques
are ``K_j^T N_(j,k)`` (Eq. 38) and the external wrench is the world's row (Eq. 39, 41).

The vector-Jacobian products contract the same recursions with a cotangent: a forward sweep of force
cotangents ``lambda_b = K_b g_b + B_b lambda_p`` (the transpose of the force balance) and one backward sweep
of ``U_b = r_b + sum_c U_c X^_c`` followed by ``U_b J_(b,b)``; both are O(number of bodies).
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch

from ..model import Model
from ..spatial import A_inv, cross_force_dual, cross_motion, force_cross, inv_transform_motion, motion_cross, \
    transform_force
from ..so3 import vex
from .dynamics import Forces, composite_inertias
from .kinematics import BodyStates, _K_times

__all__ = ["state_sweep_vjp", "fk_vjp", "force_cotangents", "dynamics_vjp", "dynamics_jacobians",
           "state_jacobians", "zmp_matrix"]


def _KT(model: Model, b: int, x: torch.Tensor) -> torch.Tensor:
    """``K_b^T x`` for a 6-vector (..., 6) -> (..., n_b)."""
    return x @ model.K[b]


def _vj(model: Model, b: int, qd: torch.Tensor) -> torch.Tensor:
    s, n = model.q_start[b], model.nqj[b]
    return _K_times(model, b, qd[..., s:s + n]) if n else qd.new_zeros(qd.shape[:-1] + (6,))


# ------------------------------------------------------------------------------------------------------
# vector-Jacobian products
# ------------------------------------------------------------------------------------------------------

def state_sweep_vjp(model: Model, bs: BodyStates, qd: torch.Tensor, u_alpha: torch.Tensor, u_v: torch.Tensor,
                    u_a: torch.Tensor, extra_q: Optional[torch.Tensor] = None):
    """Backward sweep shared by every VJP: given cotangents of ``dx_b`` (rows of Eq. 26 contracted),
    ``u_alpha, u_v, u_a`` (..., nb, 6), return the cotangents of (dq tangent, qd, qdd), each (..., nv).

    ``U_b = r_b + sum_c U_c X^_c`` (Eq. 25 transposed), then ``g_chi_b = U_b J_(b,b)`` (Eq. 27);
    ``extra_q`` (..., nb, 6) adds a term ``K_b^T extra_q_b`` to dq (the ``[f ^.]`` term of Eq. 32).
    """
    ua, uv, uacc = list(u_alpha.unbind(-2)), list(u_v.unbind(-2)), list(u_a.unbind(-2))
    gq, gqd, gqdd = [None] * model.nb, [None] * model.nb, [None] * model.nb
    for b in range(model.nb - 1, -1, -1):
        vp, ap = bs.vp[..., b, :], bs.ap[..., b, :]
        vj = _vj(model, b, qd)
        if model.nqj[b]:
            cu = cross_force_dual(vp, uacc[b])
            tq = ua[b] + cross_force_dual(vp, uv[b]) + cross_force_dual(ap, uacc[b]) \
                - cross_force_dual(vp, cross_force_dual(vj, uacc[b]))
            if extra_q is not None:
                tq = tq + extra_q[..., b, :]
            gq[b] = _KT(model, b, tq)
            gqd[b] = _KT(model, b, uv[b] + cu)
            gqdd[b] = _KT(model, b, uacc[b])
        par = model.parent[b]
        if par >= 0:
            Rr, pr = bs.Rr[..., b, :, :], bs.pr[..., b, :]
            ua[par] = ua[par] + transform_force(Rr, pr, ua[b])
            uv[par] = uv[par] + transform_force(Rr, pr, uv[b] - cross_force_dual(vj, uacc[b]))
            uacc[par] = uacc[par] + transform_force(Rr, pr, uacc[b])
    cat = lambda xs: torch.cat([x for x in xs if x is not None], -1) if any(x is not None for x in xs) \
        else u_v.new_zeros(u_v.shape[:-2] + (0,))
    return cat(gq), cat(gqd), cat(gqdd)


def fk_vjp(model: Model, bs: BodyStates, qd: torch.Tensor, gR, gp, gv, ga):
    """VJP of the body states (R, p world; v, dv body frame) w.r.t. (dq tangent, qd, qdd).

    The pose cotangent becomes a cotangent of the local tangent ``d alpha = [R^T dp; vex(R^T dR)]``:
    ``[R^T g_p; 2 vex(R^T g_R)]``.
    """
    Rt = bs.R.transpose(-1, -2)
    u_alpha = torch.cat(((Rt @ gp[..., None])[..., 0], 2 * vex(Rt @ gR)), -1)
    return state_sweep_vjp(model, bs, qd, u_alpha, gv, ga)


def force_cotangents(model: Model, bs: BodyStates, g_tau: Optional[torch.Tensor],
                     g_wrench: Optional[torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
    """Cotangents of the joint forces ``f_b^{p(b)}`` given those of (tau, F_ex): the transpose of the force
    balance, ``lambda_b = K_b g_tau_b + B_b lambda_p`` (the world's ``lambda = g_wrench``).

    Returns ``(lambda, B lambda_p)``, each (..., nb, 6). Since ``f_b`` enters ``f_b^{p(b)}`` with weight one,
    ``-lambda_b`` is also the cotangent of the external wrench ``fext_b`` of :func:`dynamics.body_forces`.
    """
    batch = bs.v.shape[:-2]
    z6 = bs.v.new_zeros(batch + (6,))
    lam = [None] * model.nb
    lam_par = [None] * model.nb
    for b in range(model.nb):
        par = model.parent[b]
        src = (g_wrench if g_wrench is not None else z6) if par < 0 else lam[par]
        lp = inv_transform_motion(bs.Rr[..., b, :, :], bs.pr[..., b, :], src)
        lam_par[b] = lp
        if model.nqj[b] and g_tau is not None:
            s, n = model.q_start[b], model.nqj[b]
            lam[b] = lp + _K_times(model, b, g_tau[..., s:s + n])
        else:
            lam[b] = lp
    return torch.stack(lam, -2), torch.stack(lam_par, -2)


def dynamics_vjp(model: Model, bs: BodyStates, fr: Forces, qd: torch.Tensor, g_tau: Optional[torch.Tensor],
                 g_wrench: Optional[torch.Tensor]):
    """VJP of (tau, F_ex) w.r.t. (dq tangent, qd, qdd): the contraction of Eqs. (32), (38), (41).

    ``lambda_b = K_b g_tau_b + B_b lambda_p`` with the world's ``lambda = g_wrench``; rows
    ``r_b = lambda_b^T H_b = [0, -lambda^T D_b, lambda^T M_b]``; the ``-[f ^.] K dq`` term of Eq. (32)
    gives ``K^T cross_force_dual(B lambda_p, f_b^{p(b)})``.
    """
    L, Lp = force_cotangents(model, bs, g_tau, g_wrench)
    M = model.M
    Mv = (M @ bs.v[..., None])[..., 0]
    ML = (M @ L[..., None])[..., 0]
    DtL = -cross_force_dual(L, Mv) + (M @ cross_motion(bs.v, L)[..., None])[..., 0]  # D^T lambda
    extra = cross_force_dual(Lp, fr.fj)
    return state_sweep_vjp(model, bs, qd, torch.zeros_like(L), -DtL, ML, extra_q=extra)


# ------------------------------------------------------------------------------------------------------
# full Jacobians
# ------------------------------------------------------------------------------------------------------

def _Jbb_cols(model: Model, b: int, bs: BodyStates, qd: torch.Tensor):
    """Columns of ``J_(b,b)`` (Eq. 27) as (..., 18, n_b) blocks for (dq, dpsi, dpsi_dot)."""
    K = model.K[b].expand(bs.v.shape[:-2] + model.K[b].shape)
    vp, ap = bs.vp[..., b, :], bs.ap[..., b, :]
    Vp, Ap, Vj = motion_cross(vp), motion_cross(ap), motion_cross(_vj(model, b, qd))
    Z = torch.zeros_like(K)
    jq = torch.cat((K, Vp @ K, (Ap - Vj @ Vp) @ K), -2)
    jpsi = torch.cat((Z, K, Vp @ K), -2)
    jdpsi = torch.cat((Z, Z, K), -2)
    return jq, jpsi, jdpsi


def _subtree_end(model: Model):
    """Exclusive end of each body's subtree in depth-first body order, and its end in dof order."""
    nb = model.nb
    end = list(range(1, nb + 1))
    for b in range(nb - 1, -1, -1):
        par = model.parent[b]
        if par >= 0:
            end[par] = max(end[par], end[b])
    vend = [model.v_start[e - 1] + model.nqj[e - 1] for e in end]
    return end, vend


def dynamics_jacobians(model: Model, bs: BodyStates, fr: Forces, qd: torch.Tensor):
    """Full Jacobians of tau (Eq. 38) and of F_ex (Eq. 41's N_(W,i)) w.r.t. (dq tangent, qd, qdd).

    Returns ``(dtau (..., 3, nv, nv), dwrench (..., 3, 6, nv))``, the leading 3 indexing dq, dqd, dqdd.
    """
    nb, nv = model.nb, model.nv
    batch = bs.v.shape[:-2]
    dt, dev = bs.v.dtype, bs.v.device
    M = model.M.expand(batch + (nb, 6, 6))
    Mv = (M @ bs.v[..., None])[..., 0]
    D = force_cross(Mv) + motion_cross(bs.v).transpose(-1, -2) @ M
    B = A_inv(bs.pr, bs.Rr)  # (..., nb, 6, 6)
    Bt = B.transpose(-1, -2)
    Vj = motion_cross(torch.stack([_vj(model, b, qd) for b in range(nb)], -2))
    # Eq. (33): composite Mh (the CRBA inertias) and Dh, leaves to root
    Mh = list(composite_inertias(model, bs).unbind(-3))
    Dh = list((-D).unbind(-3))
    for b in range(nb - 1, -1, -1):
        par = model.parent[b]
        if par >= 0:
            Dh[par] = Dh[par] + Bt[..., b, :, :] @ (Dh[b] - Mh[b] @ Vj[..., b, :, :]) @ B[..., b, :, :]
    out = torch.zeros(batch + (3, nv, nv), dtype=dt, device=dev)
    end, vend = _subtree_end(model)
    rows_v = [None] * nb  # rows of tau of the subtree of b, propagated into b's dx coordinates (v and a parts)
    rows_a = [None] * nb
    cols = [None] * nb    # columns (..., 3, 6, ncols) of strict-descendant Y's, in b's frame
    wrench = torch.zeros(batch + (3, 6, nv), dtype=dt, device=dev)
    for b in range(nb - 1, -1, -1):
        n = model.nqj[b]
        s = model.v_start[b]
        kids = model.children[b]
        # rows: own K^T H^_b then children's rows pushed through X^_c (transposed action on row vectors)
        rv_parts, ra_parts = [], []
        if n:
            Kt = model.K[b].T
            rv_parts.append(Kt @ Dh[b])
            ra_parts.append(Kt @ Mh[b])
        for c in kids:
            if rows_v[c] is None:
                continue
            Bc = B[..., c, :, :]
            rv_parts.append((rows_v[c] - rows_a[c] @ Vj[..., c, :, :]) @ Bc)
            ra_parts.append(rows_a[c] @ Bc)
            rows_v[c] = rows_a[c] = None
        if rv_parts:
            rv, ra = torch.cat(rv_parts, -2), torch.cat(ra_parts, -2)
            rows_v[b], rows_a[b] = rv, ra
        # descendant columns of b (in b's frame), before adding b's own Y
        cparts = []
        for c in kids:
            if cols[c] is not None:
                cparts.append(Bt[..., c, :, :].unsqueeze(-3) @ cols[c])
                cols[c] = None
        if n:
            jq, jpsi, jdpsi = _Jbb_cols(model, b, bs, qd)
            J = torch.stack((jq, jpsi, jdpsi), -3)  # (..., 3, 18, n)
            # rows of the subtree times J_(b,b): rows are 6-blocks acting on (v, a); alpha block of H^ is zero
            blk = rv.unsqueeze(-3) @ J[..., 6:12, :] + ra.unsqueeze(-3) @ J[..., 12:, :]
            out[..., :, s:vend[b], s:s + n] = blk
            # Y_b = H^_b J_(b,b) - [f_b^{p(b)} ^.] K T G
            Y = Dh[b].unsqueeze(-3) @ J[..., 6:12, :] + Mh[b].unsqueeze(-3) @ J[..., 12:, :]
            Y = Y.clone()
            Y[..., 0, :, :] = Y[..., 0, :, :] - force_cross(fr.fj[..., b, :]) @ model.K[b]
            # torques of b from its strict descendants' columns
            if cparts:
                Cb = torch.cat(cparts, -1)
                out[..., :, s:s + n, s + n:vend[b]] = model.K[b].T @ Cb
            cols[b] = torch.cat([Y] + cparts, -1)
        elif cparts:
            cols[b] = torch.cat(cparts, -1)
        if model.parent[b] < 0 and cols[b] is not None:
            # the world's row (Eq. 39): F_ex = A_b^-T f_b^{p(b)} for a root body
            lo = s if n else model.v_start[b] + n
            wrench[..., :, :, lo:vend[b]] = wrench[..., :, :, lo:vend[b]] + Bt[..., b, :, :].unsqueeze(-3) @ cols[b]
    return out, wrench


def state_jacobians(model: Model, bs: BodyStates, qd: torch.Tensor) -> torch.Tensor:
    """``J_(b,k)`` of Eq. (27) for every body: d(alpha, v, dv of b)/d(dq, dqd, dqdd), (..., nb, 3, 18, nv)."""
    nb, nv = model.nb, model.nv
    batch = bs.v.shape[:-2]
    out = torch.zeros(batch + (nb, 3, 18, nv), dtype=bs.v.dtype, device=bs.v.device)
    B = A_inv(bs.pr, bs.Rr)
    for b in range(nb):
        par = model.parent[b]
        if par >= 0:
            Bb = B[..., b, :, :].unsqueeze(-3)
            P = out[..., par, :, :, :]
            Vj = motion_cross(_vj(model, b, qd)).unsqueeze(-3)
            a_ = Bb @ P[..., 0:6, :]
            v_ = Bb @ P[..., 6:12, :]
            acc = Bb @ P[..., 12:, :] - Vj @ v_
            out[..., b, :, :, :] = torch.cat((a_, v_, acc), -2)
        n = model.nqj[b]
        if n:
            s = model.v_start[b]
            out[..., b, :, :, s:s + n] = torch.stack(_Jbb_cols(model, b, bs, qd), -3)
    return out


def zmp_matrix(F: torch.Tensor, plane_height=0.0) -> torch.Tensor:
    """Eq. (42) generalised to the plane z = h: dZMP/dF_ex (..., 2, 6)."""
    fx, fy, fz, nx, ny = F[..., 0], F[..., 1], F[..., 2], F[..., 3], F[..., 4]
    h = torch.as_tensor(plane_height, dtype=F.dtype, device=F.device).expand_as(fz)
    z = torch.zeros_like(fz)
    rx = torch.stack((h / fz, z, (ny - h * fx) / fz ** 2, z, -1 / fz, z), -1)
    ry = torch.stack((z, h / fz, -(nx + h * fy) / fz ** 2, 1 / fz, z, z), -1)
    return torch.stack((rx, ry), -2)
