"""Shapes (obstacles in the world, or collision shapes fixed in a link) and their signed distance to a point.

A shape's coordinates are given in one frame: the world for an obstacle, the link frame for a shape
attached to a link (what :func:`torch_cmtm.load_collision_geometry` returns); :meth:`Obstacle.transformed`
re-expresses a shape in another frame.

``signed_distance(c)`` is the distance from the point ``c`` to the shape, negative inside (minus the
penetration depth). The distance between a sphere (centre ``c``, radius ``r``) and the shape is then
``signed_distance(c) - r``, negative when they overlap. Sphere, capsule, box, cylinder and half-space have
vectorised closed forms in torch (:mod:`torch_cmtm.costs.closed_form`, differentiable by autograd); a
:class:`Mesh` goes through python-fcl (:mod:`torch_cmtm.costs.fcl_distance`) with the inside/outside sign
from the generalised winding number.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from . import closed_form as cf
from .points import safe_norm

__all__ = ["Obstacle", "Sphere", "Capsule", "Box", "Cylinder", "HalfSpace", "Mesh", "winding_number"]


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


def _rotation(R, what):
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all() or not np.allclose(R.T @ R, np.eye(3), atol=1e-9) \
            or np.linalg.det(R) < 0:
        raise ValueError(f"{what} must be a 3x3 rotation matrix")
    return R


class Obstacle:
    """Base class of the shapes. ``closed_form``: whether :meth:`signed_distance` is available in torch;
    ``kind``: the shape's name in the distance tables (``"sphere"``, ``"capsule"``, ...); ``name``: an
    optional label (the URDF collision element or MJCF geom it came from), used in messages."""

    closed_form = True
    kind = "shape"
    name: Optional[str] = None

    def signed_distance(self, c: torch.Tensor) -> torch.Tensor:
        """Signed distance ``(...)`` of points ``c (..., 3)`` to the shape (negative inside)."""
        raise NotImplementedError

    def transformed(self, R, p) -> "Obstacle":
        """The same shape expressed in a frame in which this shape's frame has rotation ``R`` and origin
        ``p`` (``x_new = R x + p``)."""
        raise NotImplementedError

    def _named(self, other: "Obstacle") -> "Obstacle":
        other.name = self.name
        return other

    def _t(self, a, like):
        return torch.as_tensor(a, dtype=like.dtype, device=like.device)


def _pose(R, p):
    return _rotation(R, "transformed: R"), _vec(p, 3, "transformed: p")


class Sphere(Obstacle):
    """Ball of radius ``radius`` about ``center``."""

    kind = "sphere"

    def __init__(self, center, radius):
        self.center = _vec(center, 3, "Sphere: center")
        self.radius = _radius(radius, "Sphere: radius")

    def signed_distance(self, c):
        """Signed distance ``(...)`` of points ``c (..., 3)`` to the ball."""
        return safe_norm(c - self._t(self.center, c)) - self.radius

    def transformed(self, R, p):
        """The ball in a frame where this one has pose ``(R, p)``."""
        R, p = _pose(R, p)
        return self._named(Sphere(R @ self.center + p, self.radius))

    def __repr__(self):
        return f"Sphere(center={self.center.tolist()}, radius={self.radius})"


class Capsule(Obstacle):
    """Points within ``radius`` of the segment ``p0``-``p1`` (``p0 == p1``: a sphere)."""

    kind = "capsule"

    def __init__(self, p0, p1, radius):
        self.p0 = _vec(p0, 3, "Capsule: p0")
        self.p1 = _vec(p1, 3, "Capsule: p1")
        self.radius = _radius(radius, "Capsule: radius")

    @property
    def length(self) -> float:
        """Length of the axis segment (without the end caps)."""
        return float(np.linalg.norm(self.p1 - self.p0))

    def signed_distance(self, c):
        """Signed distance ``(...)`` of points ``c (..., 3)`` to the capsule."""
        return cf.sd_point_segment(c, self._t(self.p0, c), self._t(self.p1, c)) - self.radius

    def transformed(self, R, p):
        """The capsule in a frame where this one has pose ``(R, p)``."""
        R, p = _pose(R, p)
        return self._named(Capsule(R @ self.p0 + p, R @ self.p1 + p, self.radius))

    def __repr__(self):
        return f"Capsule(p0={self.p0.tolist()}, p1={self.p1.tolist()}, radius={self.radius})"


class Box(Obstacle):
    """Box ``|R^T (x - center)|_i <= half_extents_i`` (``R``: its orientation, default identity)."""

    kind = "box"

    def __init__(self, center, half_extents, R=None):
        self.center = _vec(center, 3, "Box: center")
        self.half_extents = _vec(half_extents, 3, "Box: half_extents")
        if (self.half_extents <= 0).any():
            raise ValueError(f"Box: half_extents must be > 0, got {self.half_extents.tolist()}")
        self.R = _rotation(R, "Box: R")

    def signed_distance(self, c):
        """Signed distance ``(...)`` of points ``c (..., 3)`` to the box."""
        return cf.sd_point_box(c, self._t(self.center, c), self._t(self.R, c), self._t(self.half_extents, c))

    def transformed(self, R, p):
        """The box in a frame where this one has pose ``(R, p)``."""
        R, p = _pose(R, p)
        return self._named(Box(R @ self.center + p, self.half_extents, R @ self.R))

    def __repr__(self):
        return f"Box(center={self.center.tolist()}, half_extents={self.half_extents.tolist()})"


class Cylinder(Obstacle):
    """Solid cylinder of radius ``radius`` whose axis is the segment ``p0``-``p1`` (flat end caps)."""

    kind = "cylinder"

    def __init__(self, p0, p1, radius):
        self.p0 = _vec(p0, 3, "Cylinder: p0")
        self.p1 = _vec(p1, 3, "Cylinder: p1")
        self.radius = _radius(radius, "Cylinder: radius")
        if not (self.radius > 0 and self.length > 0):
            raise ValueError(f"Cylinder: radius and length must be > 0, got {self.radius} and {self.length}")

    @property
    def length(self) -> float:
        """Length of the axis."""
        return float(np.linalg.norm(self.p1 - self.p0))

    def signed_distance(self, c):
        """Signed distance ``(...)`` of points ``c (..., 3)`` to the cylinder (exact)."""
        return cf.sd_point_cylinder(c, self._t(self.p0, c), self._t(self.p1, c), self.radius)

    def transformed(self, R, p):
        """The cylinder in a frame where this one has pose ``(R, p)``."""
        R, p = _pose(R, p)
        return self._named(Cylinder(R @ self.p0 + p, R @ self.p1 + p, self.radius))

    def __repr__(self):
        return f"Cylinder(p0={self.p0.tolist()}, p1={self.p1.tolist()}, radius={self.radius})"


class HalfSpace(Obstacle):
    """The half-space ``normal . x <= offset`` (e.g. a floor; an MJCF ``plane`` geom). ``normal`` is
    normalised; the signed distance of a point is ``normal . x - offset``."""

    kind = "halfspace"

    def __init__(self, normal, offset=0.0):
        n = _vec(normal, 3, "HalfSpace: normal")
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            raise ValueError("HalfSpace: normal must be non-zero")
        self.normal = n / norm
        self.offset = float(offset) / norm
        if not np.isfinite(self.offset):
            raise ValueError(f"HalfSpace: offset must be finite, got {offset}")

    def signed_distance(self, c):
        """Signed distance ``(...)`` of points ``c (..., 3)`` to the half-space."""
        return (c * self._t(self.normal, c)).sum(-1) - self.offset

    def transformed(self, R, p):
        """The half-space in a frame where this one has pose ``(R, p)``."""
        R, p = _pose(R, p)
        n = R @ self.normal
        return self._named(HalfSpace(n, self.offset + float(n @ p)))

    def __repr__(self):
        return f"HalfSpace(normal={self.normal.tolist()}, offset={self.offset})"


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
    kind = "mesh"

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
        """Signed distance ``(...)`` of points ``c (..., 3)`` to the mesh (through python-fcl)."""
        from .fcl_distance import fcl_signed_distance
        return fcl_signed_distance(c, c.new_zeros(c.shape[:-1]), [self])[..., 0]

    def transformed(self, R, p):
        """The mesh in a frame where this one has pose ``(R, p)``."""
        R, p = _pose(R, p)
        out = Mesh.__new__(Mesh)
        out.__dict__.update({k: v for k, v in self.__dict__.items() if not k.startswith("_")})
        out.vertices = self.vertices @ R.T + p
        return out

    def convex_hull(self):
        """``(vertices (H, 3), triangles (F, 3))`` of the convex hull (cached; the lowest point of the mesh
        along any direction is one of its vertices; penetrations are measured on it)."""
        h = self.__dict__.get("_hull")
        if h is None:
            import trimesh

            hull = trimesh.Trimesh(self.vertices, self.faces, process=False).convex_hull
            h = self.__dict__["_hull"] = (np.asarray(hull.vertices, dtype=np.float64),
                                          np.asarray(hull.faces, dtype=np.int64))
        return h

    def __repr__(self):
        label = f"{self.name!r}, " if self.name else ""
        return f"Mesh({label}{len(self.vertices)} vertices, {len(self.faces)} faces, signed={self.signed})"
