"""Segment-triangle closest points (torch_cmtm.costs.triangle) against independent routes: the torch
closed form of segment-segment distance, and a bounded 1-D minimisation of the point-to-triangle distance
along the segment (convex in the segment's parameter); and the exact capsule-mesh pair distances that
replace fcl's GJK, against a brute-force minimum over every face."""
import numpy as np
import pytest
import torch
import trimesh
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation

from torch_cmtm.costs import Capsule, Mesh, closed_form as cf
from torch_cmtm.costs.shape_pairs import ShapePairs
from torch_cmtm.costs.triangle import (closest_points_segment_triangle, closest_points_segments,
                                       refine_segment_mesh, vertex_faces)


def _triangles(rng, n):
    tri = rng.normal(size=(n, 3, 3))
    tri[: n // 10, 2] = tri[: n // 10, 1] + 1e-9 * rng.normal(size=(n // 10, 3))  # slivers
    tri[n // 10: n // 5, 2] = 0.5 * (tri[n // 10: n // 5, 0] + tri[n // 10: n // 5, 1])  # degenerate: a segment
    return tri


def test_segments_equal_the_torch_closed_form():
    rng = np.random.default_rng(1)
    P = 0.5 * rng.normal(size=(4, 3000, 3))
    P[1, :300] = P[0, :300]            # points
    P[3, 300:600] = P[2, 300:600] + 1e-3 * (P[1, 300:600] - P[0, 300:600])  # nearly parallel
    s, t = closest_points_segments(*P)
    d = np.linalg.norm(s - t, axis=1)
    ref = cf.dist_segment_segment(*(torch.as_tensor(x) for x in P)).numpy()
    assert np.abs(d - ref).max() < 1e-12
    for x, a, b in ((s, P[0], P[1]), (t, P[2], P[3])):  # on their segments
        u = np.einsum("ni,ni->n", x - a, b - a) / np.maximum(np.einsum("ni,ni->n", b - a, b - a), 1e-300)
        assert np.linalg.norm(a + np.clip(u, 0, 1)[:, None] * (b - a) - x, axis=1).max() < 1e-12


def _oracle(p0, p1, tri):
    """min over u in [0, 1] of the distance of p0 + u (p1 - p0) to the triangle (trimesh's point query)."""
    f = lambda u: float(np.linalg.norm(trimesh.triangles.closest_point(tri[None], (p0 + u * (p1 - p0))[None])[0]
                                       - (p0 + u * (p1 - p0))))
    r = minimize_scalar(f, bounds=(0.0, 1.0), method="bounded", options=dict(xatol=1e-13))
    return min(r.fun, f(0.0), f(1.0))


def test_segment_triangle_equals_the_1d_minimisation():
    rng = np.random.default_rng(2)
    tri = _triangles(rng, 300)
    p0, p1 = 1.5 * rng.normal(size=(2, 300, 3))
    n = 0
    for k in range(300):
        # segments that cross the triangle (or pass within 1e-6 of it) are outside the function's contract
        if _oracle(p0[k], p1[k], tri[k]) < 1e-6:
            continue
        s, t = closest_points_segment_triangle(p0[k], p1[k], tri[k][None])
        ref = _oracle(p0[k], p1[k], tri[k])
        assert abs(np.linalg.norm(s[0] - t[0]) - ref) < 1e-9, k   # the 1-D minimiser's own accuracy
        assert np.linalg.norm(s[0] - t[0]) <= ref + 1e-13         # never above a point of the segment
        n += 1
    assert n > 200


@pytest.mark.parametrize("name", ["icosphere", "torus", "box"])
def test_capsule_mesh_pairs_are_exact(name):
    """ShapePairs' capsule-mesh distance equals the exact minimum over every face (brute force), where
    python-fcl's GJK is off by up to ~1e-5 m; the witness points lie on both shapes."""
    tm = {"icosphere": trimesh.creation.icosphere(2, 0.07), "torus": trimesh.creation.torus(0.07, 0.025),
          "box": trimesh.creation.box((0.12, 0.08, 0.05))}[name]
    mesh, cap = Mesh(tm), Capsule([0, 0, -0.06], [0.01, 0.0, 0.06], 0.02)
    sp = ShapePairs([(0, mesh), (1, cap)], [(0, 1)])
    n = 40
    R = torch.as_tensor(Rotation.random(2 * n, random_state=3).as_matrix()).reshape(n, 2, 3, 3)
    p = 0.14 * torch.as_tensor(np.random.default_rng(4).normal(size=(n, 2, 3)))
    d = sp(R, p)[:, 0].numpy()
    V, F = np.asarray(tm.vertices), np.asarray(tm.faces)
    worst, n_sep = 0.0, 0
    for i in range(n):
        if d[i] <= 1e-6:
            continue
        n_sep += 1
        # the capsule's axis in the mesh frame, against every face
        a0, a1 = ((R[i, 1].numpy() @ x + p[i, 1].numpy() - p[i, 0].numpy()) @ R[i, 0].numpy() for x in (cap.p0, cap.p1))
        S, T = closest_points_segment_triangle(a0, a1, V[F])
        ref = np.linalg.norm(S - T, axis=1).min() - cap.radius
        worst = max(worst, abs(d[i] - ref))
    assert n_sep > 15 and worst < 1e-14


def test_refinement_walks_to_the_nearest_face():
    """Started on a far face, the walk through shared vertices reaches the nearest face of a convex mesh."""
    tm = trimesh.creation.icosphere(3, 1.0)
    V, F = np.asarray(tm.vertices), np.asarray(tm.faces)
    ring = vertex_faces(F)
    shared = [set(F[f]) for f in range(len(F))]
    assert ring.shape == (len(F), 13)   # 13 on a subdivided icosahedron: the face and its 12 neighbours
    assert all(f in ring[f] and all(shared[f] & shared[g] for g in ring[f]) for f in range(len(F)))
    rng = np.random.default_rng(5)
    p0 = rng.normal(size=(50, 3))
    p0 *= (1.2 + rng.uniform(0, 0.5, size=(50, 1))) / np.linalg.norm(p0, axis=1, keepdims=True)
    p1 = p0 + 0.2 * rng.normal(size=(50, 3))
    S, T = closest_points_segment_triangle(p0[:, None], p1[:, None], V[F][None])
    d = np.linalg.norm(S - T, axis=-1)                  # (50, F): every face
    far = np.argmax(d, 1)                               # start on the far side of the sphere
    s, t = refine_segment_mesh(p0, p1, V, F, ring, far)
    assert np.abs(np.linalg.norm(s - t, axis=1) - d.min(1)).max() < 1e-15
