"""Closed-form signed distances between primitive shapes, batched in torch (differentiable by autograd).

Every function broadcasts over leading dimensions: points and segment ends are ``(..., 3)``, rotations
``(..., 3, 3)`` (columns: the shape's axes in the common frame), radii and half-extents ``(...)`` /
``(..., 3)``. Signed means negative inside or when overlapping.

- point to box, segment (capsule axis), finite cylinder, half-space: the exact signed distance (the
  penetration depth inside).
- segment to segment: the exact distance (two capsules: minus both radii, exact penetration depth too, as a
  capsule is a segment grown by a ball).
- segment to box: the exact distance when they are apart; when the segment enters the box, the depth of
  its deepest point, ``min_t sd_box(x(t))`` (a lower bound of the pair's penetration depth, equal to it
  when the deepest point can leave along its own box-face normal).
- box, cylinder, capsule to a half-space: the exact signed distance of their lowest point.

Minima over a segment are exact: the candidates include every point where the minimum can lie (ends,
breakpoints of the piecewise definition, stationary points of each piece), and the true minimum is the
smallest candidate. Gradients at the minimiser follow from the envelope theorem.
"""
from __future__ import annotations

import itertools

import torch

from .points import safe_norm

__all__ = ["sd_point_box", "sd_point_segment", "sd_point_cylinder", "dist_segment_segment",
           "sd_segment_box", "sd_box_halfspace", "sd_cylinder_halfspace"]


def _dot(a, b):
    return (a * b).sum(-1)


def _safe_div(num, den, eps):
    """``num / den`` where ``|den| > eps``, else 0, with finite gradients everywhere."""
    ok = den.abs() > eps
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


def _eps(t: torch.Tensor) -> float:
    return 1e-12 if t.dtype == torch.float64 else 1e-6


def _sd_box_local(x, h):
    """Signed distance of points ``x (..., 3)`` given in the box frame to the box ``|x_i| <= h_i``."""
    q = x.abs() - h
    return safe_norm(torch.relu(q)) + q.amax(-1).clamp(max=0.0)


def sd_point_box(x, c, R, h):
    """Signed distance of ``x (..., 3)`` to the box of centre ``c``, axes ``R`` and half-extents ``h``."""
    return _sd_box_local(((x - c)[..., None, :] @ R)[..., 0, :], h)


def sd_point_segment(x, a, b):
    """Distance of ``x`` to the segment ``a``-``b`` (``a == b``: a point)."""
    d = b - a
    L2 = _dot(d, d)
    t = _safe_div(_dot(x - a, d), L2, 0.0).clamp(0.0, 1.0)
    return safe_norm(x - a - t[..., None] * d)


def sd_point_cylinder(x, a, b, r):
    """Signed distance of ``x`` to the solid cylinder of axis ``a``-``b`` and radius ``r``: the exact 2-D
    box distance in (radial, axial) coordinates."""
    d = b - a
    L = safe_norm(d)
    u = d / torch.where(L > 0, L, torch.ones_like(L))[..., None]
    m = 0.5 * (a + b)
    y = x - m
    z = _dot(y, u)
    rho = safe_norm(y - z[..., None] * u)
    q = torch.stack((rho - r, z.abs() - 0.5 * L), -1)
    return safe_norm(torch.relu(q)) + q.amax(-1).clamp(max=0.0)


def dist_segment_segment(a0, a1, b0, b1):
    """Distance between the segments ``a0``-``a1`` and ``b0``-``b1``: the smallest of the interior
    stationary pair (when it lies inside both segments) and the four end-to-segment distances."""
    da, db, r = a1 - a0, b1 - b0, a0 - b0
    A, E, B = _dot(da, da), _dot(db, db), _dot(da, db)
    C, F = _dot(da, r), _dot(db, r)
    den = A * E - B * B
    eps = _eps(den) * (A * E).clamp(min=1e-300)
    s = _safe_div(B * F - C * E, den, 0.0)
    t = _safe_div(A * F - B * C, den, 0.0)
    inside = (den > eps) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    d_in = safe_norm(r + s[..., None] * da - t[..., None] * db)
    d_in = torch.where(inside, d_in, torch.full_like(d_in, float("inf")))
    ends = torch.stack((sd_point_segment(a0, b0, b1), sd_point_segment(a1, b0, b1),
                        sd_point_segment(b0, a0, a1), sd_point_segment(b1, a0, a1), d_in), -1)
    return ends.amin(-1)


# sign patterns of the pieces of |x_i| - h_i: (axis i, sign) active or not, for the stationary points
_PATTERNS = torch.tensor([p for p in itertools.product((-1.0, 0.0, 1.0), repeat=3) if any(p)])  # (26, 3)
_PAIRS = [(i, j, si, sj) for i, j in ((0, 1), (0, 2), (1, 2)) for si in (-1.0, 1.0) for sj in (-1.0, 1.0)]


def sd_segment_box(a, b, c, R, h):
    """``min_t`` signed distance of ``a + t (b - a)``, ``t in [0, 1]``, to the box ``(c, R, h)``.

    The function is convex in ``t``; outside the box its square is piecewise quadratic, inside it is the
    maximum of six linear functions. Candidates: both ends, the six face crossings, the three axis-plane
    crossings, the twelve crossings of two linear pieces, and the stationary point of each of the 26
    quadratic pieces (clamped to [0, 1]).
    """
    A = ((a - c)[..., None, :] @ R)[..., 0, :]          # R^T (a - c)
    D = ((b - a)[..., None, :] @ R)[..., 0, :]
    eps = _eps(D)
    cand = [torch.zeros_like(A[..., 0]), torch.ones_like(A[..., 0])]
    for i in range(3):
        for s in (-1.0, 1.0):
            cand.append(_safe_div(s * h[..., i] - A[..., i], D[..., i], eps))
        cand.append(_safe_div(-A[..., i], D[..., i], eps))
    for i, j, si, sj in _PAIRS:
        cand.append(_safe_div(h[..., i] - h[..., j] - si * A[..., i] + sj * A[..., j],
                              si * D[..., i] - sj * D[..., j], eps))
    P = _PATTERNS.to(A)                                  # (26, 3)
    act = P.abs()
    alpha = A[..., None, :] - P * h[..., None, :]        # (..., 26, 3)
    num = -(act * alpha * D[..., None, :]).sum(-1)
    den = (act * D[..., None, :].square()).sum(-1)
    t = torch.cat((torch.stack(cand, -1), _safe_div(num, den, eps * eps)), -1).clamp(0.0, 1.0)
    x = A[..., None, :] + t[..., None] * D[..., None, :]  # (..., K, 3)
    return _sd_box_local(x, h[..., None, :]).amin(-1)


def sd_box_halfspace(c, R, h, n, o):
    """Signed distance of the box ``(c, R, h)`` to the half-space ``n . x <= o`` (unit ``n``)."""
    return _dot(c, n) - o - (h * (n[..., None, :] @ R)[..., 0, :].abs()).sum(-1)


def sd_cylinder_halfspace(a, b, r, n, o):
    """Signed distance of the cylinder of axis ``a``-``b`` and radius ``r`` to ``n . x <= o``."""
    d = b - a
    L = safe_norm(d)
    u = d / torch.where(L > 0, L, torch.ones_like(L))[..., None]
    cu = _dot(n, u)
    sin = safe_norm(n - cu[..., None] * u)  # sqrt(1 - (n.u)^2) with a finite gradient at n = +-u
    return _dot(0.5 * (a + b), n) - o - 0.5 * L * cu.abs() - r * sin
