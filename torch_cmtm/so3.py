"""SO(3) helpers, batched over leading dimensions.

Rotation vectors ``r`` (axis times angle) map to matrices by ``R = exp([r x])``. Tangent perturbations
are local (right): ``R(r + dr) ~ R exp([(Jr(r) dr) x])`` where ``Jr`` is the right Jacobian of SO(3).
All functions are smooth at ``r = 0`` (Taylor branches) and differentiable by autograd.
Quaternions are ``(w, x, y, z)`` (MuJoCo's and Pinocchio's ``Quaternion(w, x, y, z)`` order).
"""
from __future__ import annotations

import torch

__all__ = [
    "skew", "vex", "exp", "log", "right_jacobian", "right_jacobian_inv", "right_jacobian_dot",
    "quat_to_matrix", "matrix_to_quat", "rotvec_to_quat", "quat_to_rotvec",
]


def skew(x: torch.Tensor) -> torch.Tensor:
    """``[x x]`` of Eq. (5): (..., 3) -> (..., 3, 3)."""
    x1, x2, x3 = x.unbind(-1)
    z = torch.zeros_like(x1)
    return torch.stack(
        (torch.stack((z, -x3, x2), -1), torch.stack((x3, z, -x1), -1), torch.stack((-x2, x1, z), -1)), -2
    )


def vex(S: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`skew` on the skew-symmetric part: (..., 3, 3) -> (..., 3)."""
    return 0.5 * torch.stack(
        (S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]), -1
    )


def _angle_coeffs(r: torch.Tensor):
    """theta^2 and the safe theta (no NaN gradient at zero)."""
    t2 = (r * r).sum(-1)
    small = t2 < 1e-8 if r.dtype == torch.float64 else t2 < 1e-4
    t2s = torch.where(small, torch.ones_like(t2), t2)
    return t2, t2s.sqrt(), small


def _sinc_terms(r: torch.Tensor):
    """a = sin t / t, b = (1 - cos t) / t^2, c = (t - sin t) / t^3, with Taylor series near zero."""
    t2, t, small = _angle_coeffs(r)
    s, co = torch.sin(t), torch.cos(t)
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, s / t)
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - co) / (t * t))
    c = torch.where(small, 1.0 / 6 - t2 / 120 + t2 * t2 / 5040, (t - s) / (t * t * t))
    return a, b, c


def exp(r: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vector (..., 3) -> rotation matrix (..., 3, 3)."""
    a, b, _ = _sinc_terms(r)
    K = skew(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def right_jacobian(r: torch.Tensor) -> torch.Tensor:
    """Right Jacobian ``Jr(r) = E - b [r x] + c [r x]^2``: local angular velocity ``w = Jr(r) r_dot``."""
    _, b, c = _sinc_terms(r)
    K = skew(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye - b[..., None, None] * K + c[..., None, None] * (K @ K)


def right_jacobian_inv(r: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`right_jacobian`: ``E + [r x]/2 + d [r x]^2``, d = 1/t^2 - (1+cos t)/(2 t sin t)."""
    t2, t, small = _angle_coeffs(r)
    d = torch.where(
        small, 1.0 / 12 + t2 / 720 + t2 * t2 / 30240, 1 / (t * t) - (1 + torch.cos(t)) / (2 * t * torch.sin(t))
    )
    K = skew(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye + 0.5 * K + d[..., None, None] * (K @ K)


def right_jacobian_dot(r: torch.Tensor, r_dot: torch.Tensor) -> torch.Tensor:
    """Time derivative of ``Jr(r(t))`` given ``r_dot``: so ``w_dot = Jr r_ddot + Jr_dot r_dot``.

    ``Jr = E - b K + c K^2`` with ``b(t), c(t)`` functions of the angle; their derivatives by the chain
    rule (``db/dt2``, ``dc/dt2`` times ``d(t^2)/dt = 2 r.r_dot``), with Taylor branches near zero.
    """
    t2, t, small = _angle_coeffs(r)
    tt = t * t  # the safe angle squared (1 on the small branch): finite gradients at r = 0
    s, co = torch.sin(t), torch.cos(t)
    # b = (1 - cos t)/t^2, c = (t - sin t)/t^3 as functions of u = t^2
    db = torch.where(small, -1.0 / 24 + t2 / 360, (t * s - 2 * (1 - co)) / (2 * tt * tt))
    dc = torch.where(small, -1.0 / 120 + t2 / 2520, (3 * s - t * co - 2 * t) / (2 * tt * tt * t))
    _, b, c = _sinc_terms(r)
    du = 2 * (r * r_dot).sum(-1)
    K, Kd = skew(r), skew(r_dot)
    bd, cd = (db * du)[..., None, None], (dc * du)[..., None, None]
    return -bd * K - b[..., None, None] * Kd + cd * (K @ K) + c[..., None, None] * (Kd @ K + K @ Kd)


def log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix (..., 3, 3) -> rotation vector (..., 3), angle in [0, pi]; robust near 0 and pi."""
    return quat_to_rotvec(matrix_to_quat(R))


def quat_to_matrix(qt: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) (..., 4) -> (..., 3, 3). The quaternion is normalised first."""
    qt = qt / qt.norm(dim=-1, keepdim=True)
    w, x, y, z = qt.unbind(-1)
    return torch.stack(
        (
            torch.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            torch.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            torch.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        -2,
    )


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method, branch-free pick)."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = torch.stack(
        (
            torch.stack((1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1),
            torch.stack((R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]), -1),
            torch.stack((R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]), -1),
            torch.stack((R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22), -1),
        ),
        -2,
    )  # (..., 4, 4): candidate i is 4 q_i * q, largest when |q_i| is
    diag = torch.stack((1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), -1)
    idx = diag.argmax(-1, keepdim=True)
    qt = torch.gather(cands, -2, idx[..., None].expand(*idx.shape[:-1], 1, 4)).squeeze(-2)
    qt = qt / qt.norm(dim=-1, keepdim=True)
    return torch.where(qt[..., :1] < 0, -qt, qt)


def quat_to_rotvec(qt: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) -> rotation vector with angle in [0, pi]."""
    qt = qt / qt.norm(dim=-1, keepdim=True)
    qt = torch.where(qt[..., :1] < 0, -qt, qt)
    w, xyz = qt[..., 0], qt[..., 1:]
    sn = xyz.norm(dim=-1)
    small = sn < 1e-6
    ang = 2 * torch.atan2(sn, w)
    sns = torch.where(small, torch.ones_like(sn), sn)
    # near zero: r = 2 xyz / w * (1 - (sn/w)^2/3 ...), first order is 2 xyz / w
    scale = torch.where(small, 2 / w * (1 - sn * sn / (3 * w * w)), ang / sns)
    return scale[..., None] * xyz


def rotvec_to_quat(r: torch.Tensor) -> torch.Tensor:
    """Rotation vector -> unit quaternion (w, x, y, z)."""
    t2, t, small = _angle_coeffs(r)
    h = torch.where(small, 0.5 - t2 / 48, torch.sin(t / 2) / t)
    w = torch.where(small, 1 - t2 / 8, torch.cos(t / 2))
    return torch.cat((w[..., None], h[..., None] * r), -1)
