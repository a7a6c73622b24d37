"""load_collision_geometry on URDF robots (Talos, Panda, every example-robot-data file) against Pinocchio's
buildGeomFromUrdf, and the collision costs on those shapes against python-fcl on Pinocchio-placed shapes."""
import glob
import os
import re
import warnings
import xml.etree.ElementTree as ET
from collections import Counter, defaultdict

import fcl
import numpy as np
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm.costs import Context, ObstacleDistance, SelfCollision
from oracles import erd_path, to_pin

import pinocchio as pin
D = torch.float64
ERD = os.path.dirname(erd_path("talos_data"))           # .../example-robot-data/robots
SHARE = os.path.dirname(os.path.dirname(ERD))          # the folder that contains the package


def _pin_geom(pm, path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return pin.buildGeomFromUrdf(pm, path, pin.COLLISION, [SHARE])


def _srdf_exclusions(model, rel):
    root = ET.parse(erd_path(rel)).getroot()
    return [(e.get("link1"), e.get("link2")) for e in root.iter("disable_collisions")
            if e.get("link1") in model.link_index and e.get("link2") in model.link_index]


def _srdf_state(model, rel, name):
    q = torch.zeros(model.nq, dtype=D)
    root = ET.parse(erd_path(rel)).getroot()
    for gs in root.iter("group_state"):
        if gs.get("name") == name:
            for j in gs.iter("joint"):
                v = [float(x) for x in j.get("value").split()]
                if j.get("name") in model.joint_names and len(v) == 1:  # (the free flyer's pose: not used)
                    q[model.q_slice(j.get("name"))] = v[0]
    return q


def _fcl_of_pin(go):
    """A python-fcl object of one Pinocchio geometry object (its own shapes and mesh loading)."""
    G = go.geometry
    t = type(G).__name__
    if t.startswith("BVH"):
        V = np.asarray(G.vertices(), dtype=np.float64)
        F = np.array([[G.tri_indices(i)[k] for k in range(3)] for i in range(G.num_tris)], dtype=np.int64)
        b = fcl.BVHModel()
        b.beginModel(len(V), len(F))
        b.addSubModel(V, F)
        b.endModel()
        return b
    if t == "Box":
        return fcl.Box(*(2 * np.asarray(G.halfSide)))
    if t == "Cylinder":
        return fcl.Cylinder(G.radius, 2 * G.halfLength)
    if t == "Capsule":
        return fcl.Capsule(G.radius, 2 * G.halfLength)
    if t == "Sphere":
        return fcl.Sphere(G.radius)
    raise NotImplementedError(t)


class PinScene:
    """Pinocchio's geometry of a robot, placed by Pinocchio's kinematics, measured by python-fcl."""

    def __init__(self, model, path, floating):
        self.pm = pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer()) if floating else pin.buildModelFromUrdf(path)
        self.gm = _pin_geom(self.pm, path)
        self.model = model
        self.by_link = defaultdict(list)
        for k, go in enumerate(self.gm.geometryObjects):
            self.by_link[self.pm.frames[go.parentFrame].name].append(k)
        self._objs = {}
        self.gd = None

    def obj(self, k):
        """The fcl object of geometry k at the last placement."""
        if k not in self._objs:
            self._objs[k] = fcl.CollisionObject(_fcl_of_pin(self.gm.geometryObjects[k]), fcl.Transform())
        M = self.gd.oMg[k]
        self._objs[k].setTransform(fcl.Transform(M.rotation, M.translation))
        return self._objs[k]

    def place(self, q):
        pd, self.gd = self.pm.createData(), self.gm.createData()
        qp, _, _ = to_pin(self.model, self.pm, q.numpy())
        pin.updateGeometryPlacements(self.pm, pd, self.gm, self.gd, qp)
        return self.gd

    def pin_index(self, shapes, i):
        """Pinocchio geometry index of our shape i (same order per link)."""
        link = shapes[i][0]
        return self.by_link[link][[j for j, (l, _) in enumerate(shapes) if l == link].index(i)]


@pytest.fixture(scope="module")
def talos():
    path = erd_path("talos_data/robots/talos_reduced.urdf")
    m = tc.load_urdf(path, floating_base=True)
    geo = tc.load_collision_geometry(path, m, package_dirs=[ERD])
    return m, geo, PinScene(m, path, True), _srdf_exclusions(m, "talos_data/srdf/talos.srdf")


@pytest.fixture(scope="module")
def panda():
    path = erd_path("panda_description/urdf/panda.urdf")
    m = tc.load_urdf(path)
    geo = tc.load_collision_geometry(path, m, package_dirs=[SHARE])
    return m, geo, PinScene(m, path, False), _srdf_exclusions(m, "panda_description/srdf/panda.srdf")


def _fcl_pair(scene, shapes, i, j):
    req, res = fcl.DistanceRequest(), fcl.DistanceResult()
    return fcl.distance(scene.obj(scene.pin_index(shapes, i)), scene.obj(scene.pin_index(shapes, j)), req, res)


def _inside_by_ray(V, F, x):
    """Whether ``x`` is inside the closed triangle mesh ``(V, F)``: parity of the crossings of a ray
    (Moller-Trumbore), independent of the library's winding number."""
    d = np.array([0.5773, 0.5774, 0.5775])
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = (e1 * h).sum(1)
    s = x - a
    u = (s * h).sum(1) / det
    qv = np.cross(s, e1)
    v = (qv @ d) / det
    t = (e2 * qv).sum(1) / det
    return int(((u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)).sum()) % 2 == 1


def _random_q(m, n, seed):
    g = torch.Generator().manual_seed(seed)
    lo = torch.where(torch.isfinite(m.lower), m.lower, torch.full_like(m.lower, -1.0))
    hi = torch.where(torch.isfinite(m.upper), m.upper, torch.full_like(m.upper, 1.0))
    q = lo + (hi - lo) * torch.rand(n, m.nq, generator=g, dtype=D)
    if m.floating_base:
        q[:, :6] = 0.3 * torch.randn(n, 6, generator=g, dtype=D)
    return q


# ----------------------------------------------------------------------------------------- Talos --------
def test_talos_shapes_and_known_configurations(talos):
    m, geo, scene, excl = talos
    assert sum(len(v) for v in geo.values()) == len(scene.gm.geometryObjects) == 52
    sc = SelfCollision(m, geo, exclude=excl)
    shapes = sc.shapes
    # half sitting (SRDF): no pair in contact; our verdict equals python-fcl's on Pinocchio's shapes
    q_hs = _srdf_state(m, "talos_data/srdf/talos.srdf", "half_sitting")
    d = sc.distances(Context(m, q_hs[None, None]))[0, 0]
    assert d.min() > 0 and float(sc.violation(Context(m, q_hs[None, None]))) == 0.0
    # left arm folded into the torso: reported, and by the pairs fcl finds in contact
    q = q_hs.clone()
    for name, v in (("arm_left_1_joint", 0.8), ("arm_left_2_joint", 0.0), ("arm_left_4_joint", -2.0)):
        q[m.q_slice(name)] = v
    d2 = sc.distances(Context(m, q[None, None]))[0, 0]
    assert float(sc.violation(Context(m, q[None, None]))) > 0.01
    scene.place(q)
    hit = {k for k in range(len(sc.pairs)) if d2[k] < 0}
    names = {(shapes[sc.pairs[k][0]][0], shapes[sc.pairs[k][1]][0]) for k in hit}
    assert any(a == "torso_2_link" and b.startswith("arm_left") for a, b in names)
    for k in hit:  # fcl on Pinocchio's shapes: in contact too (-1 = collision)
        assert _fcl_pair(scene, shapes, *sc.pairs[k]) <= 0


def test_talos_distances_equal_fcl_on_pinocchio_shapes(talos):
    m, geo, scene, excl = talos
    sc = SelfCollision(m, geo, exclude=excl)
    q = _random_q(m, 2, seed=3)
    d = sc.distances(Context(m, q[:, None]))[:, 0]
    worst, worst_gjk, n_sep = 0.0, 0.0, 0
    for s in range(2):
        scene.place(q[s])
        for k, (i, j) in enumerate(sc.pairs):
            ref = _fcl_pair(scene, sc.shapes, i, j)
            if ref > 1e-6 and d[s, k] > 1e-6:
                n_sep += 1
                err = abs(float(d[s, k]) - ref)
                if "cylinder" in (sc.shapes[i][1].kind, sc.shapes[j][1].kind):
                    worst_gjk = max(worst_gjk, err / ref)
                else:
                    worst = max(worst, err)
            else:
                assert (ref <= 0) == (d[s, k] <= 0), (sc.shapes[i], sc.shapes[j], ref, float(d[s, k]))
    assert n_sep > 1500
    assert worst < 1e-9        # mesh-mesh, mesh-box: exact in fcl
    assert worst_gjk < 1e-4    # pairs with a cylinder: fcl's GJK, relative


def test_talos_gradient_wrt_q_matches_finite_differences(talos):
    m, geo, _, _ = talos
    links = ("torso_2_link", "arm_left_3_link", "arm_left_4_link", "arm_left_5_link", "base_link", "leg_left_1_link")
    sub = {k: geo[k] for k in links}
    sc = SelfCollision(m, sub, skip_adjacent=True)
    q = _srdf_state(m, "talos_data/srdf/talos.srdf", "half_sitting")
    for name, v in (("arm_left_1_joint", 0.6), ("arm_left_2_joint", 0.1), ("arm_left_4_joint", -1.7)):
        q[m.q_slice(name)] = v
    q = q[None, None].clone().requires_grad_(True)
    d = sc.distances(Context(m, q))[0, 0]
    assert (d < 0).any() and (d > 0).any()  # penetrating and separated pairs (exact mesh pairs in fcl)
    w = torch.linspace(0.5, 1.5, len(d), dtype=D)
    (g,) = torch.autograd.grad((w * d).sum(), q)
    eps = 1e-6
    fd = torch.zeros_like(q)
    with torch.no_grad():
        for c in range(m.nq):
            e = torch.zeros_like(q)
            e[..., c] = eps
            fd[..., c] = ((w * sc.distances(Context(m, q + e))[0, 0]).sum()
                          - (w * sc.distances(Context(m, q - e))[0, 0]).sum()) / (2 * eps)
    assert (g - fd).abs().max() < 1e-6 * (1 + fd.abs().max())


def test_talos_obstacles(talos):
    m, geo, scene, _ = talos
    obs = [tc.costs.Box([0.35, 0.1, 0.9], [0.05, 0.2, 0.3]), tc.costs.Sphere([0.0, -0.45, 1.0], 0.1),
           tc.costs.HalfSpace([0, 0, 1], 0.0)]
    sub = {k: geo[k] for k in ("arm_left_7_link", "arm_right_4_link", "leg_left_6_link", "gripper_left_base_link",
                               "wrist_left_ft_link")}
    od = ObstacleDistance(m, sub, obs)
    q = _random_q(m, 3, seed=5)
    q[:, 2] += 1.0
    d = od.distances(Context(m, q[:, None]))[:, 0]          # (3, P, O)
    shapes = od.shapes
    fobs = [fcl.CollisionObject(fcl.Box(0.1, 0.4, 0.6), fcl.Transform(np.array([0.35, 0.1, 0.9]))),
            fcl.CollisionObject(fcl.Sphere(0.1), fcl.Transform(np.array([0.0, -0.45, 1.0])))]
    for s in range(3):
        gd = scene.place(q[s])
        for i in range(len(shapes)):
            k = scene.pin_index(shapes, i)
            for o in range(2):
                ref = fcl.distance(scene.obj(k), fobs[o], fcl.DistanceRequest(), fcl.DistanceResult())
                if ref > 1e-6:
                    tol = 1e-4 * ref if shapes[i][1].kind == "cylinder" else 1e-9
                    assert abs(float(d[s, i, o]) - ref) < tol
                else:
                    assert d[s, i, o] <= 0
            # floor: lowest vertex of Pinocchio's mesh / shape placed by Pinocchio
            M = gd.oMg[k]
            G = scene.gm.geometryObjects[k].geometry
            if type(G).__name__.startswith("BVH"):
                z = (np.asarray(G.vertices()) @ M.rotation.T + M.translation)[:, 2].min()
                assert abs(float(d[s, i, 2]) - z) < 1e-12


# ----------------------------------------------------------------------------------------- Panda --------
def test_panda_clear_and_folded(panda):
    m, geo, scene, excl = panda
    sc = SelfCollision(m, geo, exclude=excl)
    ready = torch.tensor([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], dtype=D)
    q = torch.zeros(2, 1, m.nq, dtype=D)
    q[0, 0, :7] = ready
    q[1, 0, :7] = torch.tensor([0.0, 1.5, 0.0, -3.0, 0.0, 0.6, 0.0], dtype=D)  # elbow folded onto the base
    v = sc.violation(Context(m, q))
    assert v[0] == 0 and v[1] > 0.01
    d = sc.distances(Context(m, q))[:, 0]
    contained = 0
    for s in range(2):
        gd = scene.place(q[s, 0])
        for k, (i, j) in enumerate(sc.pairs):
            ref = _fcl_pair(scene, sc.shapes, i, j)
            if ref > 1e-6 and d[s, k] > 1e-6:
                assert abs(float(d[s, k]) - ref) < 1e-9
            elif ref > 0 and d[s, k] < 0:
                # fcl sees a mesh as its surface; a finger box buried inside an arm link is a penetration:
                # its centre is inside Pinocchio's mesh (ray parity), placed by Pinocchio
                contained += 1
                km, kb = scene.pin_index(sc.shapes, i), scene.pin_index(sc.shapes, j)
                G = scene.gm.geometryObjects[km].geometry
                V = np.asarray(G.vertices())
                F = np.array([[G.tri_indices(t)[c] for c in range(3)] for t in range(G.num_tris)])
                x = gd.oMg[km].actInv(gd.oMg[kb].translation)
                assert sc.shapes[i][1].kind == "mesh" and _inside_by_ray(V, F, x)
            else:
                assert (ref <= 0) == bool(d[s, k] <= 0)
    assert contained > 0


# ------------------------------------------------------------------ every example-robot-data URDF ------
def _urdfs():
    return sorted(os.path.relpath(f, ERD) for f in glob.glob(os.path.join(ERD, "**", "*.urdf"), recursive=True))


def _tc_model(path):
    return tc.load_urdf(path)


def _pin_shape_in_link(pm, go):
    """(kind, numbers) of a Pinocchio geometry object in its link's frame."""
    P = pm.frames[go.parentFrame].placement.inverse() * go.placement
    G, t = go.geometry, type(go.geometry).__name__
    if t.startswith("BVH") or t.startswith("Convex"):
        V = np.asarray(G.vertices() if t.startswith("BVH") else G.points(), dtype=np.float64)
        V = V @ P.rotation.T + P.translation
        return "mesh", np.concatenate((V.min(0), V.max(0)))
    if t == "Box":
        return "box", np.concatenate((P.translation, np.asarray(G.halfSide), P.rotation.ravel()))
    if t in ("Cylinder", "Capsule"):
        a, b = P.translation - P.rotation[:, 2] * G.halfLength, P.translation + P.rotation[:, 2] * G.halfLength
        return t.lower(), np.concatenate((a, b, [G.radius]))
    if t == "Sphere":
        return "sphere", np.concatenate((P.translation, [G.radius]))
    raise NotImplementedError(t)


def _our_numbers(ob):
    if ob.kind == "mesh":
        return np.concatenate((ob.vertices.min(0), ob.vertices.max(0)))
    if ob.kind == "box":
        return np.concatenate((ob.center, ob.half_extents, ob.R.ravel()))
    if ob.kind in ("cylinder", "capsule"):
        return np.concatenate((ob.p0, ob.p1, [ob.radius]))
    return np.concatenate((ob.center, [ob.radius]))


@pytest.mark.parametrize("rel", _urdfs())
def test_every_erd_urdf_matches_pinocchio(rel):
    path = os.path.join(ERD, rel)
    try:
        pm = pin.buildModelFromUrdf(path)
    except (RuntimeError, ValueError):
        pytest.skip("Pinocchio does not load this file")  # ur3.urdf: no robot name
    gm = _pin_geom(pm, path)
    m = _tc_model(path)
    geo = tc.load_collision_geometry(path, m, package_dirs=[ERD])
    theirs = Counter(pm.frames[go.parentFrame].name for go in gm.geometryObjects)
    ours = Counter({k: len(v) for k, v in geo.items() if v})
    assert ours == theirs
    seen = Counter()
    for go in gm.geometryObjects:
        link = pm.frames[go.parentFrame].name
        ob = geo[link][seen[link]]
        seen[link] += 1
        kind, ref = _pin_shape_in_link(pm, go)
        assert ob.kind == kind, (link, ob)
        # meshes: the bounding box of the vertices (assimp vs trimesh; float32 files)
        assert np.abs(_our_numbers(ob) - ref).max() < (1e-7 if kind == "mesh" else 1e-12), (link, ob)


# ----------------------------------------------------------------------------------------- paths --------
def test_package_paths_resolve_like_pinocchio(tmp_path, monkeypatch):
    path = erd_path("talos_data/robots/talos_left_arm.urdf")
    m = tc.load_urdf(path)
    ref = tc.load_collision_geometry(path, m, package_dirs=[SHARE])
    n = sum(len(v) for v in ref.values())
    assert n == 17
    for dirs in ([ERD], [os.path.join(SHARE, "example-robot-data")], str(SHARE), [str(tmp_path), SHARE]):
        g = tc.load_collision_geometry(path, m, package_dirs=dirs)
        assert all(a.name == b.name for k in ref for a, b in zip(ref[k], g[k]))
    monkeypatch.setenv("ROS_PACKAGE_PATH", f"{tmp_path}{os.pathsep}{SHARE}")
    g = tc.load_collision_geometry(path, m)
    assert sum(len(v) for v in g.values()) == n
    monkeypatch.delenv("ROS_PACKAGE_PATH")
    monkeypatch.setenv("AMENT_PREFIX_PATH", os.path.dirname(SHARE))  # <prefix>/share/<package>
    assert sum(len(v) for v in tc.load_collision_geometry(path, m).values()) == n


def _write_robot(tmp_path, geometry, name="r.urdf", mesh=True):
    import trimesh

    if mesh:
        (tmp_path / "meshes").mkdir(exist_ok=True)
        trimesh.creation.box(extents=(0.2, 0.4, 0.6)).export(str(tmp_path / "meshes" / "b.stl"))
    xml = f"""<?xml version="1.0" encoding="utf-8"?>
<robot name="r">
  <link name="base"><collision name="c0"><origin xyz="0.1 0 0" rpy="0 0 0.5"/><geometry>{geometry}</geometry>
  </collision></link>
  <link name="tip"/>
  <joint name="j" type="revolute"><parent link="base"/><child link="tip"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>"""
    p = tmp_path / name
    p.write_text(xml, encoding="utf-8")
    return p, xml


def test_relative_and_file_paths_scale_and_inputs(tmp_path):
    p, xml = _write_robot(tmp_path, '<mesh filename="meshes/b.stl" scale="1 2 -1"/>')
    m = tc.load_urdf(xml)
    (ob,) = tc.load_collision_geometry(p, m)["base"]
    R = tc.loaders.urdf.rpy_to_matrix([0, 0, 0.5])
    corners = np.array([[x, y, z] for x in (-0.1, 0.1) for y in (-0.4, 0.4) for z in (-0.3, 0.3)]) @ R.T + [0.1, 0, 0]
    # (STL stores float32)
    assert np.abs(np.sort(ob.vertices, 0) - np.sort(np.unique(corners.round(12), axis=0), 0)).max() < 1e-7
    assert ob.signed  # a mirroring scale keeps the box watertight and outward
    for src in (str(p), xml, "\ufeff" + xml, xml.encode("utf-8"), b"\xef\xbb\xbf" + xml.encode("utf-8")):
        base = None if isinstance(src, bytes) or src.lstrip("\ufeff").startswith("<") else tmp_path
        dirs = [str(tmp_path)] if base is None else None  # XML text: relative paths through package_dirs
        (o2,) = tc.load_collision_geometry(src, m, package_dirs=dirs)["base"]
        assert np.array_equal(o2.vertices, ob.vertices)
    p2, _ = _write_robot(tmp_path, f'<mesh filename="file://{tmp_path}/meshes/b.stl"/>', "f.urdf")
    assert tc.load_collision_geometry(p2, m)["base"][0].kind == "mesh"
    p3, _ = _write_robot(tmp_path, '<capsule radius="0.1" length="0.4"/>', "c.urdf", mesh=False)
    (cap,) = tc.load_collision_geometry(p3, m)["base"]
    assert cap.kind == "capsule" and np.allclose(cap.p1 - cap.p0, [0, 0, 0.4]) and cap.radius == 0.1


# ----------------------------------------------------------------------------------------- errors -------
@pytest.mark.parametrize("geometry, match", [
    ('<mesh filename="package://nowhere/m.stl"/>', r"mesh 'package://nowhere/m.stl' of link 'base'.*not found"),
    ('<mesh filename="meshes/none.stl"/>', r"meshes/none.stl' of link 'base'.*not found"),
    ('<plane normal="0 0 1"/>', r"link 'base'.*unsupported geometry <plane>"),
    ('<box size="0.1 -1 0.1"/>', r"link 'base'.*box size must be > 0"),
    ('<sphere radius="nan"/>', r"link 'base'.*sphere radius"),
    ('<cylinder radius="0.1"/>', r"link 'base'.*cylinder length: missing"),
    ('', r"link 'base'.*one <geometry> with one shape"),
    ('<mesh filename="meshes/b.stl" scale="1 0 1"/>', r"link 'base'.*scale has a zero"),
])
def test_errors_name_file_and_link(tmp_path, geometry, match):
    p, _ = _write_robot(tmp_path, geometry)
    m = tc.load_urdf(_write_robot(tmp_path, '<sphere radius="1"/>', "ok.urdf")[1])
    with pytest.raises(tc.ModelError, match=match):
        tc.load_collision_geometry(p, m)


def test_errors_unreadable_mesh_model_mismatch_and_inputs(tmp_path, panda):
    p, xml = _write_robot(tmp_path, '<mesh filename="meshes/bad.stl"/>')
    (tmp_path / "meshes" / "bad.stl").write_bytes(b"solid x\nthis is not an stl\n")
    m = tc.load_urdf(xml)
    with pytest.raises(tc.ModelError, match=r"mesh '.*bad.stl' of link 'base'"):
        tc.load_collision_geometry(p, m)
    with pytest.raises(ValueError, match=r"link 'base' of the file is not a link of model"):
        tc.load_collision_geometry(_write_robot(tmp_path, '<sphere radius="0.1"/>', mesh=False)[0], panda[0])
    with pytest.raises(FileNotFoundError, match="no such file"):
        tc.load_collision_geometry(tmp_path / "missing.urdf", m)
    with pytest.raises(tc.ModelError, match="malformed XML"):
        tc.load_collision_geometry("<robot><link name='base'>", m)
    with pytest.raises(tc.ModelError, match="neither URDF"):
        tc.load_collision_geometry("<sdf version='1.6'/>", m)
    with pytest.raises(TypeError, match="torch_cmtm.Model"):
        tc.load_collision_geometry(p, "model")
    with pytest.raises(TypeError, match="expected a path"):
        tc.load_collision_geometry(3, m)


def test_readme_collision_snippet_runs(talos):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    text = open(os.path.join(root, "README.md"), encoding="utf-8").read()
    code = re.search(r"```python\n(.*?)```", text.split("## Collision geometry", 1)[1], re.S).group(1)
    code = code.replace('"talos_reduced.urdf"', repr(erd_path("talos_data/robots/talos_reduced.urdf")))
    m, _, _, excl = talos
    ns = {"tc": tc, "model": m, "erd_robots_folder": ERD, "srdf_pairs": excl}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 - our own documentation
    q = _srdf_state(m, "talos_data/srdf/talos.srdf", "half_sitting")[None, None]
    q[..., 2] = 1.1  # standing above the floor
    assert float(tc.costs.max_violation(ns["terms"], Context(m, q))) == 0.0


def test_collada_without_pycollada_is_a_clear_error(tmp_path, monkeypatch):
    import sys

    dae = os.path.join(ERD, "kinova_description", "meshes", "base.dae")
    p, xml = _write_robot(tmp_path, f'<mesh filename="file://{dae}"/>', mesh=False)
    m = tc.load_urdf(xml)
    assert tc.load_collision_geometry(p, m)["base"][0].kind == "mesh"
    monkeypatch.setitem(sys.modules, "collada", None)  # as if pycollada were not installed
    with pytest.raises(tc.ModelError, match=r"cannot read mesh '.*base.dae' of link 'base'.*pip install pycollada"):
        tc.load_collision_geometry(p, m)
