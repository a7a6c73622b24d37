"""Spatial algebra of the CMTM framework, batched over leading dimensions.

Conventions (docs/conventions.md): spatial vectors are ``[linear; angular]``; ``A(p, R)`` maps a body-frame twist
to the parent frame; ``[v .]`` is the motion cross product; forces ``[force; moment]``.

The dense 6x6 / 18x18 matrices here are the paper's objects; the recursions in
:mod:`torch_cmtm.algorithms` use their structured (3-vector) forms, and the tests check that both agree.
"""
from __future__ import annotations

import torch

from .so3 import skew

__all__ = [
    "skew", "A", "A_inv", "motion_cross", "force_cross", "cmtm", "cmtm_inv", "S", "S_inv", "xi_cross",
    "inertia_matrix", "transform_motion", "inv_transform_motion", "transform_force", "inv_transform_force",
    "cross_motion", "cross_force_dual",
]


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product over the last dim with full broadcasting of the leading dims."""
    a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b)


def _blocks(a, b, c, d):
    return torch.cat((torch.cat((a, b), -1), torch.cat((c, d), -1)), -2)


def A(p: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Eq. (6): ``A(p, R) = [[R, [p x] R], [0, R]]`` (..., 6, 6)."""
    return _blocks(R, skew(p) @ R, torch.zeros_like(R), R)


def A_inv(p: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """``A(p, R)^-1 = A(-R^T p, R^T)``."""
    Rt = R.transpose(-1, -2)
    return A(-(Rt @ p[..., None])[..., 0], Rt)


def motion_cross(v: torch.Tensor) -> torch.Tensor:
    """Eq. (8): ``[v .] = [[[w x], [v x]], [0, [w x]]]`` for ``v = [v; w]`` (..., 6) -> (..., 6, 6)."""
    W, V = skew(v[..., 3:]), skew(v[..., :3])
    return _blocks(W, V, torch.zeros_like(W), W)


def force_cross(h: torch.Tensor) -> torch.Tensor:
    """Eq. (35): ``[h ^.] = [[0, [f x]], [[f x], [n x]]]`` for ``h = [f; n]``; ``[a .]^T h = [h ^.] a``."""
    F, N = skew(h[..., :3]), skew(h[..., 3:])
    return _blocks(torch.zeros_like(F), F, F, N)


def inertia_matrix(m: torch.Tensor, c: torch.Tensor, Ic: torch.Tensor) -> torch.Tensor:
    """Eq. (16): 6x6 spatial inertia from mass, centre of mass and inertia about the CoM."""
    C = skew(c)
    m = torch.as_tensor(m, dtype=c.dtype, device=c.device)[..., None, None]
    eye = torch.eye(3, dtype=c.dtype, device=c.device).expand(C.shape)
    return _blocks(m * eye, m * C.transpose(-1, -2), m * C, Ic + m * C @ C.transpose(-1, -2))


def _z6(like: torch.Tensor) -> torch.Tensor:
    return torch.zeros(like.shape[:-2] + (6, 6), dtype=like.dtype, device=like.device)


def cmtm(Am: torch.Tensor, v: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """Eq. (10): the 18x18 comprehensive motion transformation matrix ``X(A, v, dv)``."""
    Vx = motion_cross(v)
    Av = Am @ Vx
    Z = _z6(Am)
    return torch.cat(
        (
            torch.cat((Am, Z, Z), -1),
            torch.cat((Av, Am, Z), -1),
            torch.cat((0.5 * Am @ (motion_cross(dv) + Vx @ Vx), Av, Am), -1),
        ),
        -2,
    )


def cmtm_inv(Am: torch.Tensor, v: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """``X(A, v, dv)^-1 = X(A^-1, -A v, -A dv)`` (the jet of ``A(t)^-1``)."""
    Ai = torch.linalg.inv(Am)
    return cmtm(Ai, -(Am @ v[..., None])[..., 0], -(Am @ dv[..., None])[..., 0])


def S(v: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """Eq. (13): ``S(v, dv)`` with ``d xi = S d x``."""
    Vx = motion_cross(v)
    E = torch.eye(6, dtype=v.dtype, device=v.device).expand(Vx.shape)
    Z = torch.zeros_like(Vx)
    return torch.cat(
        (
            torch.cat((E, Z, Z), -1),
            torch.cat((-Vx, E, Z), -1),
            torch.cat((-0.5 * (motion_cross(dv) - Vx @ Vx), -0.5 * Vx, 0.5 * E), -1),
        ),
        -2,
    )


def S_inv(v: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of Eq. (13): ``[[E,0,0],[[v.],E,0],[[dv.], [v.], 2E]]``."""
    Vx = motion_cross(v)
    E = torch.eye(6, dtype=v.dtype, device=v.device).expand(Vx.shape)
    Z = torch.zeros_like(Vx)
    return torch.cat(
        (
            torch.cat((E, Z, Z), -1),
            torch.cat((Vx, E, Z), -1),
            torch.cat((motion_cross(dv), Vx, 2 * E), -1),
        ),
        -2,
    )


def xi_cross(xi: torch.Tensor) -> torch.Tensor:
    """Eq. (14): ``[xi .]`` for ``xi = [alpha; zeta; eta]`` (..., 18) -> (..., 18, 18)."""
    a, z, e = motion_cross(xi[..., :6]), motion_cross(xi[..., 6:12]), motion_cross(xi[..., 12:])
    Z = torch.zeros_like(a)
    return torch.cat(
        (torch.cat((a, Z, Z), -1), torch.cat((z, a, Z), -1), torch.cat((e, z, a), -1)), -2
    )


# ---- structured (3-vector) forms used by the recursions -------------------------------------------

def cross_motion(v: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``[v .] u`` without forming the matrix: ``[w x u_l + v x u_a; w x u_a]``."""
    w, vl = v[..., 3:], v[..., :3]
    ua = u[..., 3:]
    return torch.cat((_cross(w, u[..., :3]) + _cross(vl, ua), _cross(w, ua)), -1)


def cross_force_dual(v: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """``[v .]^T h = [h ^.] v = [f x w; f x v + n x w]`` (Eq. 35)."""
    w, vl = v[..., 3:], v[..., :3]
    f, n = h[..., :3], h[..., 3:]
    return torch.cat((_cross(f, w), _cross(f, vl) + _cross(n, w)), -1)


def transform_motion(R: torch.Tensor, p: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``A(p, R) v``: child-frame twist to parent frame."""
    w = (R @ v[..., 3:, None])[..., 0]
    return torch.cat(((R @ v[..., :3, None])[..., 0] + _cross(p, w), w), -1)


def inv_transform_motion(R: torch.Tensor, p: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``A(p, R)^-1 v``: parent-frame twist to child frame."""
    Rt = R.transpose(-1, -2)
    w = v[..., 3:]
    return torch.cat(((Rt @ (v[..., :3] - _cross(p, w))[..., None])[..., 0], (Rt @ w[..., None])[..., 0]), -1)


def transform_force(R: torch.Tensor, p: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """``A(p, R)^-T h``: child-frame wrench to parent frame (``[R f; p x R f + R n]``)."""
    f = (R @ h[..., :3, None])[..., 0]
    return torch.cat((f, _cross(p, f) + (R @ h[..., 3:, None])[..., 0]), -1)


def inv_transform_force(R: torch.Tensor, p: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """``A(p, R)^T h``: parent-frame wrench to child frame."""
    Rt = R.transpose(-1, -2)
    f = h[..., :3]
    return torch.cat(((Rt @ f[..., None])[..., 0], (Rt @ (h[..., 3:] - _cross(p, f))[..., None])[..., 0]), -1)
