"""Sphere-to-obstacle distances through python-fcl, as a ``torch.autograd.Function``.

Forward: for every sphere (centre ``c``, radius ``r``) and obstacle, ``fcl.distance`` with nearest points.
Backward: ``d(distance)/dc`` is the unit normal ``(c - p_o) / |c - p_o|`` from the obstacle's nearest point
``p_o`` (negated inside), so autograd composes it with the point's position from forward kinematics
(the chain ``dd/dq = n^T dp/dq``, the positional part of the Jacobian of Eq. 10's pose).

What fcl returns, checked here (python-fcl 0.7): for separated primitives the exact distance and world
nearest points; for penetrating primitives ``-1`` and zero nearest points (its ``enable_signed_distance``
option gives an EPA estimate, accurate to ~1e-7 only), so penetrations use the exact closed form of
:mod:`torch_cmtm.costs.geometry`. A BVH mesh is a triangle soup to fcl: a sphere crossing the surface gives
garbage, a point inside gives the (positive) distance to the surface, and the nearest points of a
mesh-shape pair come in mixed frames. Meshes are therefore queried with the sphere's centre (a radius-0
sphere, whose nearest point is picked by consistency with the distance), signed by the winding number,
and offset by ``r``.
"""
from __future__ import annotations

from typing import Dict, List, Sequence

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from .geometry import Box, Capsule, Mesh, Obstacle, Sphere

__all__ = ["fcl_signed_distance", "fcl_object"]


def _fcl():
    try:
        import fcl
    except ImportError as e:  # pragma: no cover
        raise ImportError("fcl distances need python-fcl (pip install python-fcl)") from e
    return fcl


def _frame_z(u: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit vector ``u``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, u)
    x /= np.linalg.norm(x)
    return np.stack((x, np.cross(u, x), u), 1)


def fcl_object(ob: Obstacle):
    """The (cached) ``fcl.CollisionObject`` of an obstacle, posed in the world."""
    obj = ob.__dict__.get("_fcl_obj")
    if obj is not None:
        return obj
    fcl = _fcl()
    if isinstance(ob, Sphere):
        obj = fcl.CollisionObject(fcl.Sphere(ob.radius), fcl.Transform(ob.center))
    elif isinstance(ob, Capsule):
        L = ob.length
        if L == 0.0:
            obj = fcl.CollisionObject(fcl.Sphere(ob.radius), fcl.Transform(ob.p0))
        else:
            R = _frame_z((ob.p1 - ob.p0) / L)
            obj = fcl.CollisionObject(fcl.Capsule(ob.radius, L), fcl.Transform(R, (ob.p0 + ob.p1) / 2))
    elif isinstance(ob, Box):
        h = 2 * ob.half_extents
        obj = fcl.CollisionObject(fcl.Box(h[0], h[1], h[2]), fcl.Transform(ob.R, ob.center))
    elif isinstance(ob, Mesh):
        bvh = fcl.BVHModel()
        bvh.beginModel(len(ob.vertices), len(ob.faces))
        bvh.addSubModel(ob.vertices, ob.faces)
        bvh.endModel()
        obj = fcl.CollisionObject(bvh, fcl.Transform())
    else:
        raise TypeError(f"no fcl geometry for obstacle type {type(ob).__name__}")
    ob.__dict__["_fcl_obj"] = obj
    return obj


def _pick(points, c, dist, order):
    """The obstacle's nearest point: the first of ``points[order]`` with ``|c - p| = dist`` (fcl's order and
    frames of the two nearest points vary by geometry pair), else the most consistent one."""
    errs = [abs(np.linalg.norm(c - points[j]) - dist) for j in order]
    for j, e in zip(order, errs):
        if e <= 1e-9 * (1.0 + dist):
            return points[j]
    return points[order[int(np.argmin(errs))]]


def _closed_form(ob: Obstacle, C: np.ndarray, r: np.ndarray):
    """Exact distances and gradients from the closed form (used where fcl reports penetration)."""
    c = torch.as_tensor(C, dtype=torch.float64).requires_grad_(True)
    with torch.enable_grad():
        sd = ob.signed_distance(c)
        (g,) = torch.autograd.grad(sd.sum(), c)
    return sd.detach().numpy() - r, g.numpy()


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x)
    return x / n if n > 1e-300 else np.zeros(3)


def _distances_np(C: np.ndarray, r: np.ndarray, obstacles: Sequence[Obstacle]):
    """Distances ``(N, O)`` and their gradients w.r.t. the centres ``(N, O, 3)`` (float64 numpy)."""
    fcl = _fcl()
    N, O = len(C), len(obstacles)
    D, G = np.empty((N, O)), np.empty((N, O, 3))
    req = fcl.DistanceRequest(enable_nearest_points=True)
    spheres: Dict[float, object] = {}
    for k, ob in enumerate(obstacles):
        target = fcl_object(ob)
        mesh = isinstance(ob, Mesh)
        pen: List[int] = []
        for i in range(N):
            ri = 0.0 if mesh else float(r[i])
            s = spheres.get(ri)
            if s is None:
                s = spheres[ri] = fcl.CollisionObject(fcl.Sphere(ri), fcl.Transform())
            s.setTranslation(C[i])
            res = fcl.DistanceResult()
            d = fcl.distance(s, target, req, res)
            if mesh:
                p = _pick(res.nearest_points, C[i], d, (0, 1))
                D[i, k], G[i, k] = d, _unit(C[i] - p)
            elif d > 0:
                p = _pick(res.nearest_points, C[i], d + ri, (1, 0))
                D[i, k], G[i, k] = d, _unit(C[i] - p)
            else:
                pen.append(i)
        if mesh:
            if ob.signed:
                sgn = np.where(ob.inside(C), -1.0, 1.0)
                D[:, k] *= sgn
                G[:, k] *= sgn[:, None]
            D[:, k] -= r
        elif pen:
            D[pen, k], G[pen, k] = _closed_form(ob, C[pen], r[pen])
    return D, G


class _FCLDistance(torch.autograd.Function):
    @staticmethod
    def forward(ctx, c, r, obstacles):
        shape = c.shape[:-1]
        C = c.detach().to("cpu", torch.float64).reshape(-1, 3).numpy()
        R = r.detach().to("cpu", torch.float64).expand(shape).reshape(-1).numpy()
        D, G = _distances_np(C, R, obstacles)
        ctx.save_for_backward(torch.as_tensor(G, dtype=c.dtype, device=c.device))
        ctx.shape = shape
        return torch.as_tensor(D, dtype=c.dtype, device=c.device).reshape(shape + (len(obstacles),))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        (G,) = ctx.saved_tensors
        O = G.shape[-2]
        gc = (grad.reshape(-1, O, 1) * G).sum(-2).reshape(ctx.shape + (3,))
        gr = None
        if ctx.needs_input_grad[1]:
            gr = -grad.sum(-1)
        return gc, gr, None


def fcl_signed_distance(c: torch.Tensor, radius, obstacles: Sequence[Obstacle]) -> torch.Tensor:
    """Signed distance ``(..., O)`` from spheres ``(c (..., 3), radius (...) or float)`` to each obstacle
    (negative: penetration depth), by python-fcl; differentiable in ``c`` (and ``radius``)."""
    if len(obstacles) == 0:
        raise ValueError("fcl_signed_distance: empty obstacle list")
    if c.shape[-1:] != (3,):
        raise ValueError(f"fcl_signed_distance: points must have shape (..., 3), got {tuple(c.shape)}")
    r = torch.as_tensor(radius, dtype=c.dtype, device=c.device)
    if r.dim() and r.shape != c.shape[:-1]:
        r = r.expand(c.shape[:-1])
    if r.dim() == 0:
        r = r.expand(c.shape[:-1])
    return _FCLDistance.apply(c, r, tuple(obstacles))
