"""Forward kinematics by CMTM products (pure torch reference).

The world CMTM of body b is the chain product ``X_b = X_{p(b)} X_b^{p(b)}`` (Eq. 10). By the
composition identity of docs/conventions.md, the product of ``X(A1, v1, a1) X(A2, v2, a2)`` has velocity ``A2^-1 v1 + v2`` and
acceleration ``A2^-1 a1 + a2 + [(A2^-1 v1) .] v2``; with the joint's relative CMTM
``X(A_rel(q), K psi, K psi_dot)`` this is the recursion below, written on 3-vectors instead of 18x18
matrices (the test suite checks it against the dense product of :func:`torch_cmtm.spatial.cmtm`).
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from .. import so3
from ..model import FIXED, FREE, PLANAR, PRISMATIC, REVOLUTE, SPHERICAL, Model
from ..spatial import cross_motion, inv_transform_motion

__all__ = ["BodyStates", "joint_transform", "body_states", "link_states"]


class BodyStates(NamedTuple):
    """Per-body quantities of one forward pass, bodies along dim -2 (or -3 for matrices).

    R, p: world pose; Rr, pr: pose relative to the parent body (``A_b^{p(b)}``); v, a: body-frame twist
    and its body-frame derivative (``v``, ``dv`` of Eq. 10); vp, ap: the parent's twist and acceleration
    seen in this body's frame (``A_rel^-1 v_p``, ``A_rel^-1 a_p``), which the Jacobians reuse.
    """
    R: torch.Tensor
    p: torch.Tensor
    Rr: torch.Tensor
    pr: torch.Tensor
    v: torch.Tensor
    a: torch.Tensor
    vp: torch.Tensor
    ap: torch.Tensor


def joint_transform(model: Model, b: int, qb: torch.Tensor, K=None):
    """Relative pose ``A(p0, R0) exp(K q)`` of body b in its parent body: returns (R, p).

    The one place (with :func:`_K_times` and ``Model._joint_axes``) where joint types differ in the
    forward pass; csrc/recursion.h::joint_transform is its C++ twin. ``K`` is ``model.K`` (passed by loops
    over bodies so the cache is looked up once).
    """
    t = model.jtype[b]
    R0, p0 = model.R0[b], model.p0[b]
    batch = qb.shape[:-1]
    if t == REVOLUTE:
        R = R0 @ so3.exp(qb * model.axis[b])
        p = p0.expand(batch + (3,))
    elif t == SPHERICAL:
        R = R0 @ so3.exp(qb)
        p = p0.expand(batch + (3,))
    elif t == PRISMATIC:
        R = R0.expand(batch + (3, 3))
        p = p0 + qb * (R0 @ model.axis[b])
    elif t == FREE:
        R = R0 @ so3.exp(qb[..., 3:])
        p = p0 + (R0 @ qb[..., :3, None])[..., 0]
    elif t == PLANAR:  # p = x u1 + y u2, R = exp(theta n) in the joint frame
        Kb = (model.K if K is None else K)[b]
        R = R0 @ so3.exp(qb[..., 2:] * model.axis[b])
        p = p0 + (R0 @ (Kb[:3, :2] @ qb[..., :2, None]))[..., 0]
    else:
        R = R0.expand(batch + (3, 3))
        p = p0.expand(batch + (3,))
    return R, p


def _K_times(model: Model, b: int, x: torch.Tensor, K=None) -> torch.Tensor:
    """``K_b x`` for joint-space x (..., n_b) -> (..., 6) without a matmul (``K``: ``model.K``, optional)."""
    t = model.jtype[b]
    if t == REVOLUTE:
        return torch.cat((torch.zeros_like(x).expand(x.shape[:-1] + (3,)), x * model.axis[b]), -1)
    if t == PRISMATIC:
        return torch.cat((x * model.axis[b], torch.zeros_like(x).expand(x.shape[:-1] + (3,))), -1)
    if t == SPHERICAL:
        return torch.cat((torch.zeros_like(x), x), -1)
    if t == PLANAR:
        return x @ (model.K if K is None else K)[b].T
    return x  # free: K = E6


def body_states(model: Model, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor,
                base_acc: torch.Tensor) -> BodyStates:
    """The CMTM recursion over bodies in depth-first order. ``base_acc`` (..., 6) is the world's
    acceleration (``[-g; 0]`` for dynamics, zero for kinematics)."""
    batch = q.shape[:-1]
    dt, dev = q.dtype, q.device
    zero6 = torch.zeros(batch + (6,), dtype=dt, device=dev)
    K = model.K
    Rs, ps, Rrs, prs, vs, as_, vps, aps = ([None] * model.nb for _ in range(8))
    for b in range(model.nb):
        s, n = model.q_start[b], model.nqj[b]
        Rr, pr = joint_transform(model, b, q[..., s:s + n], K)
        par = model.parent[b]
        if par < 0:
            R, p = Rr, pr
            vp = zero6
            ap = inv_transform_motion(Rr, pr, base_acc)
        else:
            R = Rs[par] @ Rr
            p = ps[par] + (Rs[par] @ pr[..., None])[..., 0]
            vp = inv_transform_motion(Rr, pr, vs[par])
            ap = inv_transform_motion(Rr, pr, as_[par])
        if n:
            vj = _K_times(model, b, qd[..., s:s + n], K)
            v = vp + vj
            a = ap + _K_times(model, b, qdd[..., s:s + n], K) + cross_motion(vp, vj)
        else:
            v, a = vp, ap
        Rs[b], ps[b], Rrs[b], prs[b], vs[b], as_[b], vps[b], aps[b] = R, p, Rr, pr, v, a, vp, ap
    st = lambda xs, d: torch.stack(xs, d)
    return BodyStates(st(Rs, -3), st(ps, -2), st(Rrs, -3), st(prs, -2), st(vs, -2), st(as_, -2),
                      st(vps, -2), st(aps, -2))


def link_states(model: Model, bs: BodyStates):
    """Link frames from body states: every link is a fixed frame ``(link_p, link_R)`` of its body.

    Returns R (..., L, 3, 3), p (..., L, 3) in the world and v, a (..., L, 6) in the link frame.
    """
    idx = torch.as_tensor(model.link_body, device=bs.R.device)
    Rb, pb = bs.R.index_select(-3, idx), bs.p.index_select(-2, idx)
    vb, ab = bs.v.index_select(-2, idx), bs.a.index_select(-2, idx)
    Rl, pl = model.link_R, model.link_p
    R = Rb @ Rl
    p = pb + (Rb @ pl[..., None])[..., 0]
    v = inv_transform_motion(Rl, pl, vb)
    a = inv_transform_motion(Rl, pl, ab)
    return R, p, v, a
