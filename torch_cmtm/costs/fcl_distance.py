"""Distances through python-fcl as ``torch.autograd.Function`` classes: spheres to obstacles
(:func:`fcl_signed_distance`) and pairs of shapes fixed in links (:func:`fcl_pair_distance`, below).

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

from .geometry import Box, Capsule, Cylinder, Mesh, Obstacle, Sphere
from .triangle import refine_segment_mesh, vertex_faces

__all__ = ["fcl_signed_distance", "fcl_object", "fcl_pair_distance", "FCLPairSet"]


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
    elif isinstance(ob, Cylinder):
        R = _frame_z((ob.p1 - ob.p0) / ob.length)
        obj = fcl.CollisionObject(fcl.Cylinder(ob.radius, ob.length), fcl.Transform(R, (ob.p0 + ob.p1) / 2))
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


# ---------------------------------------------------------------------------------------------------------
# Pairs of shapes fixed in links (or in the world): distances and their gradient w.r.t. the link poses.
#
# python-fcl conventions checked here (python-fcl 0.7, random poses): for two primitives, and for a mesh
# given first, ``nearest_points`` are world points in the order of the objects; with the mesh second they
# come swapped, and for a mesh and a sphere in local frames. Meshes are therefore always passed first, and a
# sphere against a mesh is the existing point query (the centre, then minus the radius).
#
# Accuracy: fcl's distances are exact (to rounding) for mesh-mesh, mesh-box, box-box and every pair with a
# sphere, and for two capsules; pairs with a cylinder (and capsule-box, which the closed form handles)
# go through libccd's GJK: typically 1e-7, at worst ~1e-4 of the distance (measured against dense sampling).
# So do mesh-capsule pairs (errors up to ~1e-5 m, now and then on a face that is not the nearest): their
# distance and witness points are recomputed exactly from the capsule's axis and the faces around fcl's
# (:func:`.triangle.refine_segment_mesh`).
# When fcl reports contact it gives no depth; the depth then comes from fcl's signed distance (EPA) on
# convex stand-ins of both shapes: boxes, capsules and spheres themselves, a cylinder as a 64-sided prism
# (its EPA on true cylinders fails), a mesh as its convex hull (exact for convex meshes, deeper than the
# mesh for concave ones). A watertight mesh that contains the other shape without touching it (fcl:
# positive distance) is detected by the winding number of one point of the other shape and treated as a
# penetration; for an open mesh this cannot be decided and the distance stays positive.

_PRISM_SIDES = 64


def _local_frame(ob: Obstacle):
    """The fcl geometry of a shape in its own frame and that frame's pose ``(R0, p0)`` in the shape's
    coordinates (the link frame for a link shape)."""
    fcl = _fcl()
    g = ob.__dict__.get("_fcl_geom")
    if g is not None:
        return g
    I = np.eye(3)
    if isinstance(ob, Sphere):
        g = (fcl.Sphere(ob.radius), I, ob.center)
    elif isinstance(ob, (Capsule, Cylinder)):
        L = ob.length
        if L == 0.0:  # a capsule of length 0 (a cylinder always has a length)
            g = (fcl.Sphere(ob.radius), I, ob.p0)
        else:
            R = _frame_z((ob.p1 - ob.p0) / L)
            geom = fcl.Capsule(ob.radius, L) if isinstance(ob, Capsule) else fcl.Cylinder(ob.radius, L)
            g = (geom, R, (ob.p0 + ob.p1) / 2)
    elif isinstance(ob, Box):
        h = 2 * ob.half_extents
        g = (fcl.Box(h[0], h[1], h[2]), ob.R, ob.center)
    elif isinstance(ob, Mesh):
        bvh = fcl.BVHModel()
        bvh.beginModel(len(ob.vertices), len(ob.faces))
        bvh.addSubModel(ob.vertices, ob.faces)
        bvh.endModel()
        g = (bvh, I, np.zeros(3))
    else:
        raise TypeError(f"no fcl geometry for shape type {type(ob).__name__}")
    ob.__dict__["_fcl_geom"] = g
    return g


def _convex(vertices: np.ndarray, faces: np.ndarray):
    fcl = _fcl()
    flat = np.hstack((np.full((len(faces), 1), 3), faces)).astype(np.int64).ravel()
    return fcl.Convex(np.ascontiguousarray(vertices, dtype=np.float64), len(faces), flat)


def _proxy_geom(ob: Obstacle):
    """The convex stand-in used for penetration depths (same frame as :func:`_local_frame`)."""
    g = ob.__dict__.get("_fcl_proxy")
    if g is not None:
        return g
    geom, R0, p0 = _local_frame(ob)
    if isinstance(ob, Cylinder):
        a = np.linspace(0.0, 2 * np.pi, _PRISM_SIDES, endpoint=False)
        ring = np.stack((ob.radius * np.cos(a), ob.radius * np.sin(a)), 1)
        h = ob.length / 2
        V = np.concatenate((np.c_[ring, np.full(len(a), -h)], np.c_[ring, np.full(len(a), h)]))
        import trimesh
        hull = trimesh.Trimesh(V, process=False).convex_hull
        g = _convex(np.asarray(hull.vertices), np.asarray(hull.faces))
    elif isinstance(ob, Mesh):
        g = _convex(*ob.convex_hull())
    else:
        g = geom
    ob.__dict__["_fcl_proxy"] = g
    return g


def _anchor(ob: Obstacle) -> np.ndarray:
    """One point of the shape (its coordinates), for the containment test."""
    if isinstance(ob, Sphere):
        return ob.center
    if isinstance(ob, Box):
        return ob.center
    if isinstance(ob, (Capsule, Cylinder)):
        return (ob.p0 + ob.p1) / 2
    return ob.vertices[0]


class FCLPairSet:
    """python-fcl objects for ``pairs`` of ``shapes`` and the per-sample loop over them.

    ``shapes``: shape objects, each in the coordinates of the frame (link or world) whose pose is given per
    sample. ``pairs``: ``(a, b)`` indices into ``shapes``. Objects are built once; only their transforms
    change between samples.
    """

    def __init__(self, shapes: Sequence[Obstacle], pairs: Sequence[tuple]):
        fcl = _fcl()
        self.shapes = list(shapes)
        self.pairs = [(int(a), int(b)) for a, b in pairs]
        self._objs, self._local = [], []
        for ob in self.shapes:
            geom, R0, p0 = _local_frame(ob)
            self._objs.append(fcl.CollisionObject(geom, fcl.Transform()))
            self._local.append((np.asarray(R0, dtype=np.float64), np.asarray(p0, dtype=np.float64)))
        self._proxies: Dict[int, object] = {}
        self._point = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform())
        self._req = fcl.DistanceRequest(enable_nearest_points=True)
        self._req_signed = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
        for a, b in self.pairs:
            if "halfspace" in (self.shapes[a].kind, self.shapes[b].kind):
                raise TypeError("FCLPairSet: half-spaces have closed forms only")

    def _proxy(self, s: int):
        obj = self._proxies.get(s)
        if obj is None:
            fcl = _fcl()
            obj = self._proxies[s] = fcl.CollisionObject(_proxy_geom(self.shapes[s]), fcl.Transform())
        return obj

    def compute(self, R: np.ndarray, p: np.ndarray):
        """Distances ``(N, K)``, unit normals ``n (N, K, 3)`` and world witness points ``wa, wb (N, K, 3)``
        for frame poses ``R (N, S, 3, 3)``, ``p (N, S, 3)``: ``d = n . (wb - wa)`` to first order, and
        moving shape b along ``n`` increases ``d``."""
        fcl = _fcl()
        N, K = R.shape[0], len(self.pairs)
        D, Nrm = np.empty((N, K)), np.zeros((N, K, 3))
        WA, WB = np.empty((N, K, 3)), np.empty((N, K, 3))
        used = sorted({s for pr in self.pairs for s in pr})
        todo = []  # mesh-capsule pairs apart: (sample, pair, mesh, capsule, fcl's face), refined below
        for i in range(N):
            poses = {}
            for s in used:
                R0, p0 = self._local[s]
                Rw, pw = R[i, s] @ R0, R[i, s] @ p0 + p[i, s]
                poses[s] = (Rw, pw)
                self._objs[s].setTransform(fcl.Transform(Rw, pw))
            for k, (a, b) in enumerate(self.pairs):
                D[i, k], Nrm[i, k], WA[i, k], WB[i, k], ref = self._pair(a, b, poses, R[i], p[i])
                if ref is not None:
                    todo.append((i, k) + ref)
        if todo:
            self._refine_mesh_capsule(np.array(todo, dtype=np.int64), R, p, D, Nrm, WA, WB)
        return D, Nrm, WA, WB

    def _refine_mesh_capsule(self, todo, R, p, D, Nrm, WA, WB):
        """Mesh-capsule pairs apart (rows ``(sample, pair, mesh, capsule, face)``): fcl's GJK leaves up to
        ~1e-5 m in their distances and now and then reports a face that is not the nearest; the exact
        distance and witness points from the capsule's axis and the faces around fcl's
        (:func:`.triangle.refine_segment_mesh`), all samples of one pair of shapes at once."""
        for m, c in {(int(r[2]), int(r[3])) for r in todo}:
            rows = todo[(todo[:, 2] == m) & (todo[:, 3] == c)]
            i, k = rows[:, 0], rows[:, 1]
            M, C = self.shapes[m], self.shapes[c]
            ring = M.__dict__.get("_vertex_faces")
            if ring is None:
                ring = M.__dict__["_vertex_faces"] = vertex_faces(M.faces)
            R0, p0 = self._local[m]
            Rm = R[i, m] @ R0
            pm = np.einsum("nij,j->ni", R[i, m], p0) + p[i, m]
            # the capsule's axis in the mesh's coordinates
            e0, e1 = (np.einsum("nji,nj->ni", Rm, np.einsum("nij,j->ni", R[i, c], x) + p[i, c] - pm)
                      for x in (C.p0, C.p1))
            sa, tm = refine_segment_mesh(e0, e1, M.vertices, M.faces, ring, rows[:, 4])
            sa, tm = np.einsum("nij,nj->ni", Rm, sa) + pm, np.einsum("nij,nj->ni", Rm, tm) + pm
            dist = np.linalg.norm(sa - tm, axis=1)
            n = (sa - tm) / np.maximum(dist, 1e-300)[:, None]   # from the mesh towards the capsule
            wc = sa - C.radius * n
            first = np.asarray(self.pairs)[k, 0] == m  # the mesh is shape a of the pair
            D[i, k] = dist - C.radius
            Nrm[i, k] = np.where(first[:, None], n, -n)
            WA[i, k] = np.where(first[:, None], tm, wc)
            WB[i, k] = np.where(first[:, None], wc, tm)

    def _pair(self, a, b, poses, R, p):
        """``(d, n, wa, wb, ref)`` of one pair at one sample; ``ref = (mesh, capsule, fcl's face)`` for a
        mesh and a capsule apart (refined afterwards, all samples at once), else None."""
        A, B = self.shapes[a], self.shapes[b]
        if B.kind == "mesh" and A.kind != "mesh":
            d, n, wb, wa, ref = self._pair(b, a, poses, R, p)
            return d, -n, wa, wb, ref
        fcl = _fcl()
        if A.kind == "mesh" and B.kind == "sphere":
            c = R[b] @ B.center + p[b]
            self._point.setTranslation(c)
            res = fcl.DistanceResult()
            d0 = fcl.distance(self._objs[a], self._point, self._req, res)
            Rm, pm = poses[a]
            pts = [Rm @ x + pm for x in res.nearest_points] + list(res.nearest_points)
            w = _pick(pts, c, d0, (0, 2, 1, 3))
            s = -1.0 if A.signed and A.inside(((c - pm) @ Rm)[None])[0] else 1.0
            return s * d0 - B.radius, s * _unit(c - w), w, c, None
        res = fcl.DistanceResult()
        d = fcl.distance(self._objs[a], self._objs[b], self._req, res)
        if d > 0 and not self._contained(a, b, poses):
            wa, wb = np.array(res.nearest_points[0]), np.array(res.nearest_points[1])
            ref = (a, b, res.b1) if A.kind == "mesh" and B.kind == "capsule" and B.length > 0 else None
            return d, _unit(wb - wa), wa, wb, ref
        # contact: the depth from the convex stand-ins
        pa, pb = self._proxy(a), self._proxy(b)
        pa.setTransform(fcl.Transform(*poses[a]))
        pb.setTransform(fcl.Transform(*poses[b]))
        res = fcl.DistanceResult()
        d = fcl.distance(pa, pb, self._req_signed, res)
        wa, wb = np.array(res.nearest_points[0]), np.array(res.nearest_points[1])
        if not (np.isfinite(d) and abs(d) < 1e30):
            raise RuntimeError(f"fcl: no penetration depth between {A!r} and {B!r} (signed distance {d})")
        if d > 0:  # touching within fcl's tolerance: the stand-ins are apart
            return d, _unit(wb - wa), wa, wb, None
        return d, _unit(wa - wb), wa, wb, None

    def _contained(self, a, b, poses) -> bool:
        """Whether one shape lies inside a watertight mesh without touching its surface."""
        for m, o in ((a, b), (b, a)):
            M = self.shapes[m]
            if M.kind == "mesh" and M.signed:
                Ro, po = poses[o]
                R0, p0 = self._local[o]
                x = Ro @ (R0.T @ (_anchor(self.shapes[o]) - p0)) + po  # the anchor in the world
                Rm, pm = poses[m]
                if M.inside(((x - pm) @ Rm)[None])[0]:
                    return True
        return False


class _FCLPairDistance(torch.autograd.Function):
    """Distances of shape pairs from frame poses; backward from the witness points (each moves rigidly
    with its frame: ``dd = n . (dw_b - dw_a)``, ``dw = dp + dR r`` with ``r`` the witness point in the
    frame's coordinates)."""

    @staticmethod
    def forward(ctx, R, p, pairset):
        shape = p.shape[:-2]
        S = p.shape[-2]
        Rn = R.detach().to("cpu", torch.float64).reshape(-1, S, 3, 3).numpy()
        pn = p.detach().to("cpu", torch.float64).reshape(-1, S, 3).numpy()
        D, Nrm, WA, WB = pairset.compute(Rn, pn)
        ia = np.array([a for a, _ in pairset.pairs], dtype=np.int64)
        ib = np.array([b for _, b in pairset.pairs], dtype=np.int64)
        # witness points in the coordinates of their frames: r = R^T (w - p)
        ra = np.einsum("nkji,nkj->nki", Rn[:, ia], WA - pn[:, ia])
        rb = np.einsum("nkji,nkj->nki", Rn[:, ib], WB - pn[:, ib])
        kw = dict(dtype=p.dtype, device=p.device)
        ctx.save_for_backward(*(torch.as_tensor(x, **kw) for x in (Nrm, ra, rb)))
        ctx.ia, ctx.ib = torch.as_tensor(ia, device=p.device), torch.as_tensor(ib, device=p.device)
        ctx.shape, ctx.S = shape, S
        return torch.as_tensor(D, **kw).reshape(shape + (len(pairset.pairs),))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        n, ra, rb = ctx.saved_tensors
        K = n.shape[1]
        g = grad.reshape(-1, K, 1) * n                          # (N, K, 3)
        gp = g.new_zeros(g.shape[0], ctx.S, 3)
        gp.index_add_(1, ctx.ib, g)
        gp.index_add_(1, ctx.ia, -g)
        gR = g.new_zeros(g.shape[0], ctx.S, 3, 3)
        gR.index_add_(1, ctx.ib, g[..., :, None] * rb[..., None, :])
        gR.index_add_(1, ctx.ia, -g[..., :, None] * ra[..., None, :])
        return gR.reshape(ctx.shape + (ctx.S, 3, 3)), gp.reshape(ctx.shape + (ctx.S, 3)), None


def fcl_pair_distance(R: torch.Tensor, p: torch.Tensor, pairset: FCLPairSet) -> torch.Tensor:
    """Signed distances ``(..., K)`` of the pairs of ``pairset`` for frame poses ``R (..., S, 3, 3)``,
    ``p (..., S, 3)`` (one per shape of the set); differentiable in ``R`` and ``p``."""
    S = len(pairset.shapes)
    if R.shape[-3:] != (S, 3, 3) or p.shape[-2:] != (S, 3) or R.shape[:-3] != p.shape[:-2]:
        raise ValueError(f"fcl_pair_distance: poses must be (..., {S}, 3, 3) and (..., {S}, 3), got "
                         f"{tuple(R.shape)} and {tuple(p.shape)}")
    return _FCLPairDistance.apply(R, p, pairset)
