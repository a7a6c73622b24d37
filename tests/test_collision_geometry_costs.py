"""Link-attached shapes in the collision costs: closed forms against brute force and python-fcl, gradients
(closed forms and the fcl path) against finite differences, composition with the kinematics, the API."""
import numpy as np
import pytest
import torch
import trimesh

import torch_cmtm as tc
from torch_cmtm import so3
from torch_cmtm.costs import (Box, Capsule, Context, Cylinder, HalfSpace, Mesh, ObstacleDistance, SelfCollision,
                              Sphere)
from torch_cmtm.costs import closed_form as cf
from torch_cmtm.costs.shape_pairs import ShapePairs

D = torch.float64


def _rot(w):
    return so3.exp(torch.as_tensor(w, dtype=D)).numpy()


SHAPES = {
    "sphere": Sphere([0.01, 0.02, 0.03], 0.05),
    "capsule": Capsule([0, 0, -0.1], [0, 0.02, 0.1], 0.04),
    "box": Box([0.01, 0, 0], [0.05, 0.08, 0.1], _rot([0.3, 0.2, 0.1])),
    "cylinder": Cylinder([0, 0, -0.08], [0.01, 0, 0.08], 0.05),
    "mesh": Mesh(trimesh.creation.icosphere(subdivisions=2, radius=0.07)),
    "open_mesh": Mesh(trimesh.creation.annulus(0.03, 0.08, 0.05), signed=False),
}
FLOOR = HalfSpace([0.1, 0.2, 1.0], -0.3)


def _poses(n, seed, spread=0.12):
    g = torch.Generator().manual_seed(seed)
    return so3.exp(torch.randn(n, 2, 3, generator=g, dtype=D)), spread * torch.randn(n, 2, 3, generator=g, dtype=D)


def _along_axis(a, b, Ra, pa, Rb, pb, n=200001):
    """Distance of the sphere / capsule ``a`` to ``b`` from ``b``'s own point distance along ``a``'s axis,
    sampled (both shapes placed by ``transformed``): an independent route to the pair's number."""
    aw, bw = a.transformed(Ra, pa), b.transformed(Rb, pb)
    if aw.kind == "sphere":
        return bw.signed_distance(torch.as_tensor(aw.center)[None])[0] - aw.radius
    t = torch.linspace(0, 1, n, dtype=D)[:, None]
    x = torch.as_tensor(aw.p0) + t * torch.as_tensor(aw.p1 - aw.p0)
    return bw.signed_distance(x).min() - aw.radius


def test_closed_forms_against_brute_force():
    g = torch.Generator().manual_seed(0)
    N = 2000
    a = torch.randn(N, 3, generator=g, dtype=D) * 0.3
    b = a + torch.randn(N, 3, generator=g, dtype=D) * 0.3
    c = torch.randn(N, 3, generator=g, dtype=D) * 0.05
    R = so3.exp(torch.randn(N, 3, generator=g, dtype=D))
    h = torch.rand(N, 3, generator=g, dtype=D) * 0.2 + 0.02
    # segment-box: dense samples plus a ternary refinement of the convex function of t
    d = cf.sd_segment_box(a, b, c, R, h)
    f = lambda t: cf.sd_point_box(a[:, None] + t[..., None] * (b - a)[:, None], c[:, None], R[:, None], h[:, None])
    t = torch.linspace(0, 1, 4001, dtype=D).expand(N, -1)
    v = f(t)
    i = v.argmin(1)
    lo, hi = t[0, (i - 1).clamp(min=0)], t[0, (i + 1).clamp(max=4000)]
    for _ in range(80):
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        left = f(m1[:, None])[:, 0] > f(m2[:, None])[:, 0]
        lo, hi = torch.where(left, m1, lo), torch.where(left, hi, m2)
    ref = torch.minimum(f(((lo + hi) / 2)[:, None])[:, 0], v.min(1).values)
    assert (ref > 0).sum() > 500 and (ref < 0).sum() > 50
    assert (d - ref).abs().max() < 1e-14
    # segment-segment: never above any sampled pair, equal to the refined minimum
    s = torch.linspace(0, 1, 2001, dtype=D)
    P = a[:200, None] + s[:, None] * (b - a)[:200, None]
    Q0, Q1 = c[:200] + 0.2, c[:200] + 0.2 + torch.randn(200, 3, generator=g, dtype=D) * 0.3
    Q1[:20] = Q0[:20] + (b - a)[:20] * 0.5          # parallel segments
    dss = cf.dist_segment_segment(a[:200], b[:200], Q0, Q1)
    ref = cf.sd_point_segment(P, Q0[:, None], Q1[:, None]).amin(1)
    assert (dss - ref).max() < 1e-15 and (dss - ref).min() > -2e-6
    # point-cylinder against the mesh of a fine cylinder (outside: exact up to the polygon)
    cyl = SHAPES["cylinder"]
    x = torch.randn(400, 3, generator=g, dtype=D) * 0.2
    tm = trimesh.creation.cylinder(radius=0.05, segment=[cyl.p0, cyl.p1], sections=2048)
    dm = Mesh(tm).signed_distance(x)
    assert (cyl.signed_distance(x) - dm).abs().max() < 0.05 * (1 - np.cos(np.pi / 2048)) + 1e-9
    # half-space: box / cylinder lowest points against their meshes' vertices
    n, o = torch.as_tensor(FLOOR.normal), FLOOR.offset
    bx = SHAPES["box"]
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * bx.half_extents
    Vb = corners @ bx.R.T + bx.center
    db = cf.sd_box_halfspace(torch.as_tensor(bx.center), torch.as_tensor(bx.R), torch.as_tensor(bx.half_extents), n, o)
    assert abs(float(db) - (Vb @ FLOOR.normal - o).min()) < 1e-15
    dc = cf.sd_cylinder_halfspace(torch.as_tensor(cyl.p0), torch.as_tensor(cyl.p1), torch.tensor(cyl.radius, dtype=D),
                                  n, o)
    assert abs(float(dc) - (tm.vertices @ FLOOR.normal - o).min()) < 0.05 * (1 - np.cos(np.pi / 2048)) + 1e-15


@pytest.mark.parametrize("ka, kb", [("capsule", "box"), ("capsule", "capsule"), ("sphere", "cylinder"),
                                    ("sphere", "box")])
def test_closed_form_pairs_against_sampling(ka, kb):
    """The pair's closed form, fed by the link poses, equals the shapes' own point distances (placed by
    ``transformed``) along the sphere centre or the capsule axis, apart and in contact."""
    R, p = _poses(30, seed=1, spread=0.08)
    sp = ShapePairs([(0, SHAPES[ka]), (1, SHAPES[kb])], [(0, 1)])
    d = sp(R, p)[:, 0]
    ref = torch.stack([_along_axis(SHAPES[ka], SHAPES[kb], R[s, 0], p[s, 0], R[s, 1], p[s, 1]) for s in range(30)])
    assert (d > 0).sum() > 5 and (d < 0).sum() > 2
    # (sampling the axis at a step of 5e-6: exact where apart, within slope * step of a kink inside)
    assert (d <= ref + 1e-14).all() and (ref - d)[d > 0].max() < 1e-11 and (ref - d).max() < 1e-6


def test_fcl_and_closed_form_agree_where_both_exist():
    """Separated pairs: exact fcl pairs to 1e-12; penetrating: the same sign (depth measures differ)."""
    R, p = _poses(300, seed=2)
    kinds = ["sphere", "capsule", "box"]
    entries = [(0, SHAPES[k]) for k in kinds] + [(1, SHAPES[k]) for k in kinds] + [(None, FLOOR)]
    pairs = [(i, j) for i in range(3) for j in range(3, 7)]
    d, df = ShapePairs(entries, pairs)(R, p), ShapePairs(entries, pairs, backend="fcl")(R, p)
    for k, (i, j) in enumerate(pairs):
        key = (entries[i][1].kind, entries[j][1].kind)
        sep = (d[:, k] > 1e-6) & (df[:, k] > 1e-6)
        tol = 1e-3 if set(key) == {"capsule", "box"} else 1e-12   # fcl's GJK for capsule-box
        assert sep.sum() > 100 and (d[sep, k] - df[sep, k]).abs().max() < tol
        assert ((d[:, k] > 0) == (df[:, k] > 0)).float().mean() > 0.99


def _tangent_fd(sp, R0, p0, eps=1e-6):
    """Autograd and central-difference gradients of sum(d) w.r.t. tangent coordinates (w, v) of the poses
    ``R = exp(w) R0``, ``p = p0 + v``."""
    w = torch.zeros_like(p0, requires_grad=True)
    v = torch.zeros_like(p0, requires_grad=True)
    f = lambda w, v: sp(so3.exp(w) @ R0, p0 + v)[..., 0]
    d = f(w, v)
    g = torch.cat(torch.autograd.grad(d.sum(), (w, v)), -1)
    fd = torch.zeros_like(g)
    with torch.no_grad():
        for a in range(p0.shape[-2]):
            for c in range(3):
                e = torch.zeros_like(p0)
                e[..., a, c] = eps
                fd[..., a, c] = (f(e, 0 * e) - f(-e, 0 * e)) / (2 * eps)
                fd[..., a, 3 + c] = (f(0 * e, e) - f(0 * e, -e)) / (2 * eps)
    return d.detach(), g, fd


EXACT = [("sphere", "sphere"), ("sphere", "capsule"), ("sphere", "box"), ("sphere", "cylinder"), ("sphere", "mesh"),
         ("sphere", "open_mesh"), ("capsule", "capsule"), ("capsule", "box"), ("capsule", "mesh"),
         ("capsule", "open_mesh"), ("box", "box"), ("box", "mesh"),
         ("box", "open_mesh"), ("mesh", "mesh"), ("mesh", "open_mesh"), ("capsule", "halfspace"),
         ("box", "halfspace"), ("cylinder", "halfspace"), ("mesh", "halfspace")]


@pytest.mark.parametrize("ka, kb", EXACT)
@pytest.mark.parametrize("backend", ["auto", "fcl"])
def test_gradients_against_finite_differences(ka, kb, backend):
    if backend == "fcl" and {ka, kb} in ({"capsule", "box"}, {"sphere", "cylinder"}):
        pytest.skip("fcl's GJK pair: covered by test_gjk_pairs_gradient_direction")
    """d(dist)/d(pose) (closed forms by autograd, fcl from its witness points) equals central differences,
    apart and in contact, for every pair whose distance is exact (fcl's GJK pairs are not smooth at 1e-6)."""
    b = FLOOR if kb == "halfspace" else SHAPES[kb]
    sp = ShapePairs([(0, SHAPES[ka]), (1 if kb != "halfspace" else None, b)], [(0, 1)], backend=backend)
    R, p = _poses(40, seed=3)
    d, g, fd = _tangent_fd(sp, R, p)
    err = (g - fd).abs().amax((-2, -1))
    assert (d > 1e-4).sum() > 10
    # samples within 1e-4 of contact (a kink: fcl switches to the convex stand-ins) are left out
    assert err[d > 1e-4].max() < 1e-6
    # in contact: exact depths are the closed forms and fcl's EPA on boxes and convex hulls; EPA on spheres
    # and capsules is accurate to ~1e-6 only (its gradient direction to ~1e-3)
    exact_epa = {ka, kb} <= {"box", "mesh", "open_mesh"}
    # (capsule-mesh: exact apart; in contact the depth is fcl's EPA on the capsule)
    closed_form = backend == "auto" and (ka, kb) != ("sphere", "mesh") and not (ka == "capsule" and "mesh" in kb)
    pen = d < -1e-4
    if pen.any() and (closed_form or exact_epa):
        assert err[pen].max() < 1e-6


def test_gjk_pairs_gradient_direction():
    """Pairs with a cylinder (fcl's GJK): the gradient still points the right way (finite differences with
    a wide step), the distance within fcl's accuracy of the sampled one."""
    for ka, kb, backend in [("cylinder", "box", "auto"), ("cylinder", "mesh", "auto"), ("capsule", "cylinder", "auto"),
                            ("cylinder", "cylinder", "auto"), ("capsule", "box", "fcl"), ("sphere", "cylinder", "fcl")]:
        sp = ShapePairs([(0, SHAPES[ka]), (1, SHAPES[kb])], [(0, 1)], backend=backend)
        R, p = _poses(30, seed=4)
        d, g, fd = _tangent_fd(sp, R, p, eps=1e-3)
        sep = d > 1e-3
        cos = (g * fd).sum((-2, -1))[sep] / (g.norm(dim=(-2, -1)) * fd.norm(dim=(-2, -1)))[sep]
        assert sep.sum() > 10 and cos.min() > 0.99


def _arm():
    b = tc.ModelBuilder()
    b.add_link("base")
    prev = "base"
    for k in range(4):
        b.add_link(f"l{k}", mass=1.0, com=(0, 0, 0.1), inertia=np.eye(3) * 1e-2)
        b.add_joint(f"j{k}", "revolute", prev, f"l{k}", xyz=(0, 0, 0.2 if k else 0.05),
                    axis=(0, 1, 0) if k % 2 else (0, 0, 1))
        prev = f"l{k}"
    b.add_link("tool")
    b.add_joint("jt", "fixed", "l3", "tool", xyz=(0, 0, 0.2))
    return b.build()


def _arm_shapes():
    box = trimesh.creation.box(extents=(0.06, 0.06, 0.1))
    return {"base": [Box([0, 0, 0], [0.08, 0.08, 0.05])],   # (no cylinder: fcl's GJK is not smooth at 1e-6)
            "l0": [Capsule([0, 0, 0], [0, 0, 0.2], 0.04)],
            "l1": [Box([0, 0, 0.1], [0.03, 0.03, 0.1])],
            "l2": [Capsule([0, 0, 0], [0, 0, 0.2], 0.03), Sphere([0, 0, 0.2], 0.04)],
            "l3": [Mesh(box.apply_translation([0, 0, 0.1]))],
            "tool": [Sphere([0, 0, 0.05], 0.03)]}


def test_costs_compose_with_kinematics_gradcheck():
    """Penalties of ObstacleDistance / SelfCollision on link shapes: gradcheck in q through the analytic
    kinematics, closed forms and the fcl path (mesh-box, mesh-capsule... pairs)."""
    m = _arm()
    shapes = _arm_shapes()
    obs = [Box([0.25, 0.0, 0.4], [0.05, 0.2, 0.1]), Sphere([-0.2, 0.1, 0.5], 0.08), HalfSpace([0, 0, 1], -0.02)]
    od = ObstacleDistance(m, shapes, obs, margin=0.3)
    sc = SelfCollision(m, shapes, min_distance=0.5)
    assert len(sc.pairs) > 5 and all(sc.shapes[i][0] != sc.shapes[j][0] for i, j in sc.pairs)
    g = torch.Generator().manual_seed(7)
    q = (0.8 * torch.randn(2, 3, m.nq, generator=g, dtype=D)).requires_grad_(True)
    for term in (od, sc):
        assert torch.autograd.gradcheck(lambda x: term.penalty(Context(m, x)), (q,), eps=1e-6, atol=1e-8, rtol=1e-6)
    # float32 and batch shapes
    ctx32 = Context(m, q.detach().float())
    assert od.residual(ctx32).shape == (2, 3 * len(od.shapes) * len(obs)) and od.residual(ctx32).dtype == torch.float32
    assert (od.residual(ctx32).double() - od.residual(Context(m, q.detach()))).abs().max() < 1e-5


def test_adjacency_and_exclusions():
    m = _arm()
    shapes = _arm_shapes()
    sc = SelfCollision(m, shapes)
    names = {(sc.shapes[i][0], sc.shapes[j][0]) for i, j in sc.pairs}
    # joined by a joint: base-l0, l0-l1, ...; l3 and tool are one body (fixed joint)
    for a, b in [("base", "l0"), ("l0", "l1"), ("l1", "l2"), ("l2", "l3"), ("l3", "tool"), ("l2", "tool")]:
        assert (a, b) not in names
    assert ("base", "l1") in names and ("l0", "l3") in names and ("l1", "tool") in names
    sc2 = SelfCollision(m, shapes, exclude=[("base", "l1"), (0, 5)])  # 0: base box, 5: l3 mesh
    assert ("base", "l1") not in {(sc2.shapes[i][0], sc2.shapes[j][0]) for i, j in sc2.pairs}
    assert (0, 5) not in sc2.pairs and len(sc2.pairs) == len(sc.pairs) - 2
    sc3 = SelfCollision(m, shapes, skip_adjacent=False)
    assert ("l0", "l1") in {(sc3.shapes[i][0], sc3.shapes[j][0]) for i, j in sc3.pairs}
    # the sphere-tuple API keeps its behaviour (only same-body pairs skipped) and its numbers
    pts = [("l0", (0, 0, 0.1), 0.02), ("l1", (0, 0, 0.1), 0.02), ("tool", (0, 0, 0), 0.01)]
    old = SelfCollision(m, pts)
    assert old.pairs == [(0, 1), (0, 2), (1, 2)]
    as_shapes = SelfCollision(m, [(l, Sphere(o, r)) for l, o, r in pts], skip_adjacent=False)
    q = torch.randn(3, 2, m.nq, dtype=D)
    assert (old.distances(Context(m, q)) - as_shapes.distances(Context(m, q))).abs().max() < 1e-15
    od_old = ObstacleDistance(m, pts, [Box([0.1, 0, 0.3], [0.1, 0.1, 0.1])])
    od_new = ObstacleDistance(m, [(l, Sphere(o, r)) for l, o, r in pts], [Box([0.1, 0, 0.3], [0.1, 0.1, 0.1])])
    assert (od_old.residual(Context(m, q)) - od_new.residual(Context(m, q))).abs().max() < 1e-15


def test_errors():
    m = _arm()
    with pytest.raises(ValueError, match="unknown link 'nope'"):
        SelfCollision(m, {"nope": [Sphere([0, 0, 0], 0.1)], "l0": [Sphere([0, 0, 0], 0.1)]})
    with pytest.raises(TypeError, match="shape 0 of link 'l0' must be a Sphere"):
        ObstacleDistance(m, [("l0", "sphere")], [Sphere([0, 0, 0], 0.1)])
    with pytest.raises(ValueError, match="entry 0 must be"):
        ObstacleDistance(m, [("l0", 1, 2, 3)], [Sphere([0, 0, 0], 0.1)])
    with pytest.raises(ValueError, match="no link shapes"):
        SelfCollision(m, {"l0": []})
    with pytest.raises(ValueError, match="no shape pairs left"):
        SelfCollision(m, {"l0": [Sphere([0, 0, 0], 0.1)], "l1": [Sphere([0, 0, 0], 0.1)]})
    with pytest.raises(ValueError, match="two half-spaces"):
        ObstacleDistance(m, [("l0", HalfSpace([0, 0, 1]))], [HalfSpace([0, 0, 1])])
    with pytest.raises(ValueError, match="'closed_form' has no closed form for a box-box pair"):
        ObstacleDistance(m, [("l0", Box([0, 0, 0], [1, 1, 1]))], [Box([0, 0, 0], [1, 1, 1])], backend="closed_form")
    with pytest.raises(ValueError, match="radius and length must be > 0"):
        Cylinder([0, 0, 0], [0, 0, 0], 0.1)
    with pytest.raises(ValueError, match="normal must be non-zero"):
        HalfSpace([0, 0, 0])
    with pytest.raises(ValueError, match="rotation"):
        Sphere([0, 0, 0], 1.0).transformed(np.ones((3, 3)), [0, 0, 0])


def test_transformed_shapes_keep_distances():
    R, p = _rot([0.4, -0.2, 0.7]), np.array([0.3, -0.1, 0.2])
    x = torch.randn(50, 3, dtype=D) * 0.2
    xw = x @ torch.as_tensor(R).T + torch.as_tensor(p)
    for k, ob in list(SHAPES.items()) + [("floor", FLOOR)]:
        if k == "open_mesh":
            continue
        assert (ob.signed_distance(x) - ob.transformed(R, p).signed_distance(xw)).abs().max() < 1e-12, k


def test_shape_inside_a_watertight_mesh_penetrates():
    """fcl measures a mesh as its surface (a small box deep inside: positive distance); a watertight mesh
    contains it, so the pair penetrates (depth from the convex stand-ins); an open mesh cannot say."""
    import fcl

    shell = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    small = Box([0, 0, 0], [0.01, 0.02, 0.015])
    R, p = torch.eye(3, dtype=D).expand(1, 2, 3, 3), torch.tensor([[[0.0, 0, 0], [0.03, -0.02, 0.01]]], dtype=D)
    closed = ShapePairs([(0, Mesh(shell)), (1, small)], [(0, 1)])(R, p)[0, 0]
    bvh = fcl.BVHModel()
    bvh.beginModel(len(shell.vertices), len(shell.faces))
    bvh.addSubModel(np.asarray(shell.vertices), np.asarray(shell.faces))
    bvh.endModel()
    surface = fcl.distance(fcl.CollisionObject(bvh, fcl.Transform()),
                           fcl.CollisionObject(fcl.Box(0.02, 0.04, 0.03), fcl.Transform(np.array([0.03, -0.02, 0.01]))),
                           fcl.DistanceRequest(), fcl.DistanceResult())
    assert surface > 0.1 and closed < -0.15          # depth ~ the distance to leave the shell
    opened = ShapePairs([(0, Mesh(shell, signed=False)), (1, small)], [(0, 1)])(R, p)[0, 0]
    assert abs(float(opened) - surface) < 1e-12
