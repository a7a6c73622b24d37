"""Distances of torch_cmtm.costs: closed forms vs python-fcl (1e-9), meshes vs brute force, gradients."""
import numpy as np
import pytest
import torch
import trimesh

from torch_cmtm.costs import Box, Capsule, Mesh, Sphere, fcl_signed_distance

torch.set_num_threads(1)
D = torch.float64


def _rot(w):
    return torch.linalg.matrix_exp(torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]],
                                                dtype=D)).numpy()


PRIMS = [Sphere([0.3, 0.1, 0.2], 0.2), Capsule([0.0, 0.0, 0.0], [0.5, 0.2, 0.1], 0.1),
         Box([0.1, -0.2, 0.3], [0.2, 0.1, 0.3], R=_rot([0.1, -0.3, 0.2]))]


def _cloud(n=600, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, generator=g, dtype=D) * 0.5, torch.rand(n, generator=g, dtype=D) * 0.1


def _point_triangle(p, tri):
    """Brute-force exact distance from points p (N,3) to triangles tri (F,3,3) (Ericson's regions,
    written independently via projection + edge distances)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    out = np.full(len(p), np.inf)
    for i, x in enumerate(p):
        # projection onto the plane, inside test by barycentrics
        h = ((x - a) * n).sum(1)
        y = x - h[:, None] * n
        v0, v1, v2 = b - a, c - a, y - a
        d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
        d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
        den = d00 * d11 - d01 * d01
        v = (d11 * d20 - d01 * d21) / den
        w = (d00 * d21 - d01 * d20) / den
        inside = (v >= 0) & (w >= 0) & (v + w <= 1)
        best = np.where(inside, np.abs(h), np.inf)
        for s, e in ((a, b), (b, c), (c, a)):
            t = np.clip(((x - s) * (e - s)).sum(1) / ((e - s) ** 2).sum(1), 0, 1)
            best = np.minimum(best, np.linalg.norm(x - s - t[:, None] * (e - s), axis=1))
        out[i] = best.min()
    return out


def test_closed_form_equals_fcl_separated():
    c, r = _cloud()
    d = fcl_signed_distance(c, r, PRIMS)
    cf = torch.stack([o.signed_distance(c) - r for o in PRIMS], -1)
    sep = cf > 1e-6
    assert sep.float().mean() > 0.8
    assert (d - cf)[sep].abs().max() < 1e-9


def test_penetration_sign_matches_fcl_signed_distance():
    """fcl returns -1 for penetrating primitives (checked), its EPA signed distance agrees with the closed
    form in sign and to EPA's accuracy; the fcl backend returns the exact closed form there."""
    import fcl

    c, r = _cloud(2000, seed=1)
    cf = torch.stack([o.signed_distance(c) - r for o in PRIMS], -1)
    pen = cf < -1e-3
    assert pen.sum() > 20
    d = fcl_signed_distance(c, r, PRIMS)
    assert (d - cf)[pen].abs().max() < 1e-12
    from torch_cmtm.costs.fcl_distance import fcl_object

    req = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
    errs = []
    for i, k in pen.nonzero().tolist()[:40]:
        s = fcl.CollisionObject(fcl.Sphere(float(r[i])), fcl.Transform(c[i].numpy()))
        res = fcl.DistanceResult()
        unsigned = fcl.distance(s, fcl_object(PRIMS[k]), fcl.DistanceRequest(), fcl.DistanceResult())
        assert unsigned == -1.0
        ds = fcl.distance(s, fcl_object(PRIMS[k]), req, res)
        assert ds < 0
        errs.append(abs(ds - float(cf[i, k])))
    assert max(errs) < 1e-4  # EPA's tolerance, not ours: our value is the exact closed form


def test_closed_form_values_by_hand():
    c = torch.tensor([[0.3, 0.1, 0.6], [0.3, 0.1, 0.2], [0.25, 0.1, -0.3]], dtype=D)
    s = Sphere([0.3, 0.1, 0.2], 0.2).signed_distance(c)
    assert torch.allclose(s, torch.tensor([0.2, -0.2, (0.05 ** 2 + 0.5 ** 2) ** 0.5 - 0.2], dtype=D))
    cap = Capsule([0, 0, 0], [1, 0, 0], 0.1)
    x = torch.tensor([[0.5, 0.3, 0.0], [-0.3, 0.4, 0.0], [0.5, 0.05, 0.0]], dtype=D)
    assert torch.allclose(cap.signed_distance(x), torch.tensor([0.2, 0.4, -0.05], dtype=D))
    box = Box([0, 0, 0], [1, 2, 3])
    y = torch.tensor([[2.0, 0, 0], [2.0, 3.0, 0], [0.5, 0, 0], [0, 0, 0]], dtype=D)
    assert torch.allclose(box.signed_distance(y), torch.tensor([1.0, 2 ** 0.5, -0.5, -1.0], dtype=D))


def test_mesh_box_equals_box_closed_form_inside_and_outside():
    R = _rot([0.2, 0.1, -0.4])
    m = trimesh.creation.box(extents=(0.4, 0.2, 0.6))
    T = np.eye(4); T[:3, :3] = R; T[:3, 3] = [0.1, -0.1, 0.05]
    m.apply_transform(T)
    bx = Box([0.1, -0.1, 0.05], [0.2, 0.1, 0.3], R=R)
    c, r = _cloud(800, seed=2)
    c = c * 0.6
    dm = fcl_signed_distance(c, r, [Mesh(m)])[..., 0]
    db = bx.signed_distance(c) - r
    assert (db < 0).sum() > 50 and (db > 0).sum() > 50
    assert (dm - db).abs().max() < 1e-9


def test_nonconvex_mesh_vs_brute_force():
    m = trimesh.creation.annulus(r_min=0.2, r_max=0.4, height=0.2)
    c, r = _cloud(150, seed=3)
    d = fcl_signed_distance(c, r, [Mesh(m)])[..., 0].numpy()
    ref = _point_triangle(c.numpy(), m.vertices[m.faces])
    # inside the annulus solid: radius in [0.2, 0.4] and |z| < 0.1
    rho = np.linalg.norm(c.numpy()[:, :2], axis=1)
    inside = (rho > 0.2) & (rho < 0.4) & (np.abs(c.numpy()[:, 2]) < 0.1)
    # the polygonal annulus differs from the ideal one near the curved walls; skip that band
    clear = (np.abs(rho - 0.2) > 0.02) & (np.abs(rho - 0.4) > 0.02)
    ref_signed = np.where(inside, -ref, ref) - r.numpy()
    assert inside[clear].sum() > 3
    assert np.abs(d - ref_signed)[clear].max() < 1e-9
    # the unsigned option: distance to the surface, positive inside too
    du = fcl_signed_distance(c, r, [Mesh(m, signed=False)])[..., 0].numpy()
    assert np.abs(du - (ref - r.numpy())).max() < 1e-9


def test_fcl_gradcheck_primitives_and_mesh():
    c = torch.tensor([[0.9, 0.3, 0.2], [-0.4, 0.5, 0.1], [0.2, -0.2, 0.35], [0.3, 0.12, 0.25]], dtype=D)
    c.requires_grad_(True)
    r = torch.tensor([0.05, 0.02, 0.03, 0.04], dtype=D)
    obs = PRIMS + [Mesh(trimesh.creation.icosphere(subdivisions=2, radius=0.3))]
    assert torch.autograd.gradcheck(lambda x: fcl_signed_distance(x, r, obs), (c,), eps=1e-6, atol=1e-7)


def test_fcl_gradient_equals_closed_form_gradient(gen):
    c, r = _cloud(200, seed=4)
    c1 = c.clone().requires_grad_(True)
    c2 = c.clone().requires_grad_(True)
    w = torch.randn(200, 3, generator=gen, dtype=D)
    (fcl_signed_distance(c1, r, PRIMS) * w).sum().backward()
    (torch.stack([o.signed_distance(c2) - r for o in PRIMS], -1) * w).sum().backward()
    assert (c1.grad - c2.grad).abs().max() < 1e-9


def test_closed_form_gradcheck():
    c = torch.tensor([[0.9, 0.3, 0.2], [-0.4, 0.5, 0.1], [0.2, -0.25, 0.35], [0.32, 0.12, 0.25]], dtype=D,
                     requires_grad=True)
    for o in PRIMS:
        assert torch.autograd.gradcheck(o.signed_distance, (c,))


def test_fcl_batch_shapes_and_float32():
    c, r = _cloud(24, seed=5)
    d = fcl_signed_distance(c.reshape(2, 3, 4, 3).float(), r.reshape(2, 3, 4).float(), PRIMS)
    assert d.shape == (2, 3, 4, 3) and d.dtype == torch.float32
    ref = torch.stack([o.signed_distance(c) - r for o in PRIMS], -1).reshape(2, 3, 4, 3)
    assert (d.double() - ref).abs().max() < 1e-6


def test_bad_inputs():
    with pytest.raises(ValueError, match="watertight"):
        Mesh(trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 2]]))
    Mesh(trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 2]]), signed=False)
    with pytest.raises(TypeError, match="Trimesh"):
        Mesh(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="empty obstacle"):
        fcl_signed_distance(torch.zeros(2, 3, dtype=D), 0.1, [])
    with pytest.raises(ValueError, match="radius"):
        Sphere([0, 0, 0], -1.0)
    with pytest.raises(ValueError, match="center"):
        Sphere([0, 0], 1.0)
    with pytest.raises(ValueError, match="half_extents"):
        Box([0, 0, 0], [1, 0, 1])
    with pytest.raises(ValueError, match="rotation"):
        Box([0, 0, 0], [1, 1, 1], R=np.ones((3, 3)))
