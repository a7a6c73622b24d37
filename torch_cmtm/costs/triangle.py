"""Exact closest points between a segment and triangles (numpy, float64, vectorised over triangles).

python-fcl answers capsule-to-mesh distance queries with GJK on each capsule-triangle pair, which stops
at a tolerance: the distance it returns is off by up to ~1e-5 m and its witness points, hence the
gradient, by as much; now and then the triangle it reports is not the nearest one either.
:func:`refine_segment_mesh` starts from that triangle and walks the mesh through the triangles that share
a vertex with the best one so far, computing exact distances, until none is nearer.

When a segment and a triangle do not intersect, their closest pair has an end of the segment against the
triangle (trimesh's point-triangle query) or the segment against an edge of the triangle (Ericson,
*Real-Time Collision Detection*, 5.1.9): the best of those five candidates.
"""
from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["closest_points_segments", "closest_points_segment_triangle", "vertex_faces", "refine_segment_mesh"]


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def _ratio(num, den):
    """``num / den`` (0 where ``den`` is 0)."""
    ok = den != 0
    return np.where(ok, num / np.where(ok, den, 1.0), 0.0)


def closest_points_segments(p0, p1, q0, q1):
    """The closest points ``(on p0-p1, on q0-q1)`` of pairs of segments ``(..., 3)`` (either may be a
    point)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f, c, b = _dot(d1, d1), _dot(d2, d2), _dot(d2, r), _dot(d1, r), _dot(d1, d2)
    den = a * e - b * b
    s = np.where(den > 1e-14 * a * e, np.clip(_ratio(b * f - c * e, den), 0.0, 1.0), 0.0)
    t = _ratio(b * s + f, e)
    s = np.where(t < 0, np.clip(_ratio(-c, a), 0.0, 1.0), np.where(t > 1, np.clip(_ratio(b - c, a), 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    s = np.where(a > 0, s, 0.0)
    t = np.where(a > 0, t, np.clip(_ratio(f, e), 0.0, 1.0))
    return p0 + s[..., None] * d1, q0 + t[..., None] * d2


def closest_points_segment_triangle(p0, p1, tri):
    """The closest points ``(on the segment p0-p1, on the triangle)`` ``(..., 3)`` each, for segments
    ``p0, p1 (..., 3)`` and triangles ``tri (..., 3, 3)`` (broadcast) that do not intersect."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    P0, P1, a, b, c = np.broadcast_arrays(p0, p1, a, b, c)
    flat = np.stack((a, b, c), -2).reshape(-1, 3, 3)
    seg = [P0, P1]
    on_tri = [trimesh.triangles.closest_point(flat, x.reshape(-1, 3)).reshape(x.shape) for x in (P0, P1)]
    for u, v in ((a, b), (b, c), (c, a)):
        s, t = closest_points_segments(P0, P1, u, v)
        seg.append(s)
        on_tri.append(t)
    S, T = np.stack(seg, -2), np.stack(on_tri, -2)  # (..., 5, 3)
    k = np.argmin(_dot(S - T, S - T), -1)[..., None, None]
    return np.take_along_axis(S, k, -2)[..., 0, :], np.take_along_axis(T, k, -2)[..., 0, :]


def vertex_faces(faces: np.ndarray) -> np.ndarray:
    """For each face, the faces that share a vertex with it, itself included: ``(F, m)`` indices, rows
    padded with the face itself."""
    F = np.asarray(faces)
    by_vertex: dict = {}
    for f, tri in enumerate(F):
        for v in tri:
            by_vertex.setdefault(int(v), []).append(f)
    rings = [np.unique(np.concatenate([by_vertex[int(v)] for v in tri])) for tri in F]
    out = np.repeat(np.arange(len(F))[:, None], max(len(r) for r in rings), 1)
    for f, r in enumerate(rings):
        out[f, :len(r)] = r
    return out


def refine_segment_mesh(p0, p1, vertices, faces, ring, start):
    """Exact closest points ``(on the segment, on the mesh)`` ``(Q, 3)`` each for segments ``p0, p1 (Q, 3)`` in the mesh's coordinates, walking from the faces ``start (Q,)`` through
    ``ring`` (:func:`vertex_faces`) while a face that shares a vertex with the best one is nearer; all
    queries at once."""
    Q = len(start)
    face = np.asarray(start, dtype=np.int64).copy()
    best_d = np.full(Q, np.inf)
    S_best, T_best = np.zeros((Q, 3)), np.zeros((Q, 3))
    act = np.arange(Q)
    for _ in range(64):
        idx = ring[face[act]]                                              # (A, m)
        S, T = closest_points_segment_triangle(p0[act, None], p1[act, None], vertices[faces[idx]])
        d = _dot(S - T, S - T)
        k = np.argmin(d, 1)
        r = np.arange(len(act))
        dk = d[r, k]
        better = dk < best_d[act]
        up = act[better]
        best_d[up], S_best[up], T_best[up] = dk[better], S[r, k][better], T[r, k][better]
        new = idx[r, k]
        moved = better & (new != face[act])
        face[act[better]] = new[better]
        act = act[moved]
        if len(act) == 0:
            break
    return S_best, T_best
