"""Obstacle shapes and their signed distance to a point.

``signed_distance(c)`` is the distance from the point ``c`` to the shape, negative inside (minus the
penetration depth). The distance between a sphere (centre ``c``, radius ``r``) and the shape is then
``signed_distance(c) - r``, negative when they overlap. Sphere, capsule and box have vectorised closed
forms in torch (differentiable by autograd); a :class:`Mesh` goes through python-fcl
(:mod:`torch_cmtm.costs.fcl_distance`) with the inside/outside sign from the generalised winding number.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from .points import safe_norm

__all__ = ["Obstacle", "Sphere", "Capsule", "Box", "Mesh", "winding_number"]


def _vec(x, n, what):
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what} contains non-finite values")
    return a


def _radius(r, what):
    r = float(r)
    if not (np.isfinite(r) and r >= 0):
        raise ValueError(f"{what} must be a finite number >= 0, got {r}")
    return r


class Obstacle:
    """Base class. ``closed_form``: whether :meth:`signed_distance` is available in torch."""

    closed_form = True

    def signed_distance(self, c: torch.Tensor) -> torch.Tensor:
        """Signed distance ``(...)`` of points ``c (..., 3)`` to the shape (negative inside)."""
        raise NotImplementedError

    def _t(self, a, like):
        return torch.as_tensor(a, dtype=like.dtype, device=like.device)


class Sphere(Obstacle):
    """Ball of radius ``radius`` about ``center``."""

    def __init__(self, center, radius):
        self.center = _vec(center, 3, "Sphere: center")
        self.radius = _radius(radius, "Sphere: radius")

    def signed_distance(self, c):
        """``|c - center| - radius`` ``(...)`` for points ``c (..., 3)``."""
        return safe_norm(c - self._t(self.center, c)) - self.radius

    def __repr__(self):
        return f"Sphere(center={self.center.tolist()}, radius={self.radius})"


class Capsule(Obstacle):
    """Points within ``radius`` of the segment ``p0``-``p1`` (``p0 == p1``: a sphere)."""

    def __init__(self, p0, p1, radius):
        self.p0 = _vec(p0, 3, "Capsule: p0")
        self.p1 = _vec(p1, 3, "Capsule: p1")
        self.radius = _radius(radius, "Capsule: radius")

    @property
    def length(self) -> float:
        """The length ``|p1 - p0|`` of the capsule's segment."""
        return float(np.linalg.norm(self.p1 - self.p0))

    def signed_distance(self, c):
        """Distance from points ``c (..., 3)`` to the segment minus ``radius``, ``(...)``."""
        p0, d = self._t(self.p0, c), self._t(self.p1 - self.p0, c)
        L2 = float(d @ d)
        if L2 == 0.0:
            return safe_norm(c - p0) - self.radius
        t = (((c - p0) * d).sum(-1) / L2).clamp(0.0, 1.0)
        return safe_norm(c - p0 - t[..., None] * d) - self.radius

    def __repr__(self):
        return f"Capsule(p0={self.p0.tolist()}, p1={self.p1.tolist()}, radius={self.radius})"


class Box(Obstacle):
    """Box ``|R^T (x - center)|_i <= half_extents_i`` (``R``: its orientation, default identity)."""

    def __init__(self, center, half_extents, R=None):
        self.center = _vec(center, 3, "Box: center")
        self.half_extents = _vec(half_extents, 3, "Box: half_extents")
        if (self.half_extents <= 0).any():
            raise ValueError(f"Box: half_extents must be > 0, got {self.half_extents.tolist()}")
        self.R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
        if self.R.shape != (3, 3) or not np.allclose(self.R.T @ self.R, np.eye(3), atol=1e-9) \
                or np.linalg.det(self.R) < 0:
            raise ValueError("Box: R must be a 3x3 rotation matrix")

    def signed_distance(self, c):
        """Signed distance ``(...)`` of points ``c (..., 3)`` to the box (exact outside and inside)."""
        x = (c - self._t(self.center, c)) @ self._t(self.R, c)  # R^T (c - center), row vectors
        q = x.abs() - self._t(self.half_extents, c)
        return safe_norm(torch.relu(q)) + q.amax(-1).clamp(max=0.0)

    def __repr__(self):
        return f"Box(center={self.center.tolist()}, half_extents={self.half_extents.tolist()})"


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Generalised winding number of a triangle mesh at ``points (N, 3)`` (Van Oosterom-Strackee solid
    angles): +-1 inside a closed mesh, 0 outside."""
    tri = vertices[faces]  # (F, 3, 3)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        P = points[s:s + chunk]
        a, b, c = (tri[None, :, k, :] - P[:, None, :] for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc + np.einsum("nfi,nfi->nf", a, c) * lb
               + np.einsum("nfi,nfi->nf", b, c) * la)
        out[s:s + chunk] = np.arctan2(num, den).sum(-1) / (2 * np.pi)
    return out


class Mesh(Obstacle):
    """A triangle mesh (``trimesh.Trimesh``, vertices in the world frame) through python-fcl.

    ``signed=True`` (default) needs a watertight mesh: points inside get a negative distance (the sign
    from the winding number). ``signed=False`` gives the unsigned distance to the surface (any mesh)."""

    closed_form = False

    def __init__(self, mesh, signed: bool = True):
        try:
            import trimesh
        except ImportError as e:  # pragma: no cover
            raise ImportError("Mesh obstacles need trimesh (pip install trimesh)") from e
        if not isinstance(mesh, trimesh.Trimesh):
            raise TypeError(f"Mesh: expected a trimesh.Trimesh, got {type(mesh).__name__}")
        if len(mesh.faces) == 0:
            raise ValueError("Mesh: the mesh has no faces")
        if signed and not mesh.is_watertight:
            raise ValueError("Mesh: signed distance needs a watertight (closed, manifold) mesh, and this one is "
                             "not (open boundary or non-manifold edges); repair it (e.g. trimesh.repair."
                             "fill_holes) or pass signed=False for the unsigned distance to the surface")
        self.vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.faces = np.asarray(mesh.faces, dtype=np.int64)
        self.signed = bool(signed)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``(N,)``: points strictly inside the (watertight) mesh (winding number, evaluated only
        for points in the mesh's bounding box)."""
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        box = np.flatnonzero(((points >= lo) & (points <= hi)).all(1))
        out = np.zeros(len(points), dtype=bool)
        if len(box):
            out[box] = np.abs(winding_number(self.vertices, self.faces, points[box])) > 0.5
        return out

    def signed_distance(self, c):
        """Signed (or, with ``signed=False``, unsigned) distance ``(...)`` of points ``c (..., 3)`` to the
        mesh by python-fcl, differentiable in ``c``."""
        from .fcl_distance import fcl_signed_distance
        return fcl_signed_distance(c, c.new_zeros(c.shape[:-1]), [self])[..., 0]

    def __repr__(self):
        return f"Mesh({len(self.vertices)} vertices, {len(self.faces)} faces, signed={self.signed})"
