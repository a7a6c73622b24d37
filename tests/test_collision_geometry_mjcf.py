"""load_collision_geometry on MJCF (gymnasium's humanoid, a model with meshes) against MuJoCo: shapes placed by
MuJoCo's kinematics, distances from mj_geomDistance and python-fcl."""
import os

import fcl
import numpy as np
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm.costs import Context, ObstacleDistance, SelfCollision

import mujoco
D = torch.float64


def _gym(name):
    import gymnasium

    return os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", name)


@pytest.fixture(scope="module")
def humanoid():
    path = _gym("humanoid.xml")
    mj = mujoco.MjModel.from_xml_path(path)
    m = tc.load_mjcf(mj)
    return mj, m, tc.MujocoStateMap(m, mj), tc.load_collision_geometry(path, m)


def _states(mj, n, seed, crouch=False):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        qpos = mj.qpos0.copy()
        qpos[7:] += rng.uniform(-1.0, 1.0, mj.nq - 7)
        qpos[3:7] = rng.normal(size=4) * [1, 0.2, 0.2, 0.2]
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        qpos[2] = 0.3 if crouch else 1.4
        out.append(qpos)
    return np.array(out)


def _geom_index(mj, link_shapes):
    """MuJoCo geom id of each shape (by geom name)."""
    return [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, ob.name) for _, ob in link_shapes]


def _mj_distance(mj, d, g1, g2):
    ft = np.zeros(6)
    return mujoco.mj_geomDistance(mj, d, g1, g2, 10.0, ft)


def test_humanoid_shapes_are_mujoco_geoms(humanoid):
    mj, m, smap, geo = humanoid
    col = [g for g in range(mj.ngeom) if mj.geom_contype[g] or mj.geom_conaffinity[g]]
    assert sum(len(v) for v in geo.values()) == len(col) == 18
    qpos = _states(mj, 3, seed=0)
    R, p = Context(m, smap.q(qpos)[:, None]).link_poses
    d = mujoco.MjData(mj)
    for s in range(3):
        d.qpos[:] = qpos[s]
        mujoco.mj_kinematics(mj, d)
        for link, shapes in geo.items():
            i = m.link(link)
            Rl, pl = R[s, 0, i].numpy(), p[s, 0, i].numpy()
            for ob in shapes:
                g = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, ob.name)
                w = ob.transformed(Rl, pl)
                X, x = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
                if ob.kind == "capsule":
                    h = mj.geom_size[g, 1] * X[:, 2]
                    assert np.abs(np.stack((w.p0, w.p1)) - np.stack((x - h, x + h))).max() < 1e-12
                    assert w.radius == mj.geom_size[g, 0]
                elif ob.kind == "sphere":
                    assert np.abs(w.center - x).max() < 1e-12
                else:
                    assert ob.kind == "halfspace" and np.allclose(w.normal, X[:, 2])
                    assert abs(w.offset - X[:, 2] @ x) < 1e-12


@pytest.mark.parametrize("crouch", [False, True])
def test_humanoid_distances_equal_mujoco(humanoid, crouch):
    """Floor and self-collision distances equal mj_geomDistance (exact for these primitive pairs), in
    contact too; a crouching humanoid (root at 0.3 m) is in the floor and folds into itself."""
    mj, m, smap, geo = humanoid
    floor = geo["world"]
    body = {k: v for k, v in geo.items() if k != "world"}
    od = ObstacleDistance(m, body, floor)
    sc = SelfCollision(m, body)
    qpos = _states(mj, 4, seed=1 + crouch, crouch=crouch)
    ctx = Context(m, smap.q(qpos)[:, None])
    d_floor = od.distances(ctx)[:, 0, :, 0]
    d_self = sc.distances(ctx)[:, 0]
    gi = _geom_index(mj, od.shapes)
    gf = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, floor[0].name)
    data = mujoco.MjData(mj)
    n_neg = 0
    for s in range(4):
        data.qpos[:] = qpos[s]
        mujoco.mj_forward(mj, data)
        for i, g in enumerate(gi):
            assert abs(float(d_floor[s, i]) - _mj_distance(mj, data, g, gf)) < 1e-12
        for k, (i, j) in enumerate(sc.pairs):
            ref = _mj_distance(mj, data, gi[i], gi[j])
            assert abs(float(d_self[s, k]) - ref) < 1e-12
            n_neg += ref < 0
    if crouch:
        assert (d_floor < 0).any() and float(od.violation(ctx).max()) > 0.1
        assert n_neg > 0 and float(sc.violation(ctx).max()) > 0
    else:
        assert float(od.violation(ctx).max()) == 0.0


def test_humanoid_adjacency_skips_joined_bodies(humanoid):
    """pelvis -> right_thigh has three hinges (two hidden bodies here): still one joint apart."""
    mj, m, _, geo = humanoid
    body = {k: v for k, v in geo.items() if k != "world"}
    sc = SelfCollision(m, body)
    linked = {frozenset((sc.shapes[i][0], sc.shapes[j][0])) for i, j in sc.pairs}
    for b in range(2, mj.nbody):
        parent = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, int(mj.body_parentid[b]))
        child = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, b)
        assert frozenset((parent, child)) not in linked
    assert frozenset(("pelvis", "right_shin")) in linked
    n_all = len(SelfCollision(m, body, skip_adjacent=False).pairs)
    assert n_all > len(sc.pairs)


MESH_XML = """<mujoco model="meshes">
  <option><flag contact="enable"/></option>
  <asset>
    <mesh name="tet" vertex="0 0 0  0.3 0 0  0 0.2 0  0 0 0.25  0.1 0.05 0.05"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" pos="0 0 -0.5" euler="5 0 0"/>
    <geom name="wall" type="box" size="0.1 0.4 0.4" pos="0.7 0 0"/>
    <body name="a" pos="0 0 0.1">
      <joint name="ja" type="hinge" axis="0 1 0"/>
      <joint name="jb" type="hinge" axis="1 0 0" pos="0.05 0 0"/>
      <geom name="m" type="mesh" mesh="tet" pos="0.1 0 0" euler="10 20 30"/>
      <geom name="ghost" type="sphere" size="0.05" contype="0" conaffinity="0"/>
      <geom name="c" type="cylinder" size="0.04 0.1" pos="0 0.2 0" group="3"/>
      <body name="b" pos="0.35 0 0">
        <joint name="jc" type="slide" axis="1 0 0"/>
        <geom name="bx" type="box" size="0.05 0.06 0.07" euler="0 30 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>"""


def test_mjcf_mesh_box_cylinder_against_fcl_on_mujoco_placements():
    mj = mujoco.MjModel.from_xml_string(MESH_XML)
    m = tc.load_mjcf(mj)
    geo = tc.load_collision_geometry(MESH_XML, m)
    assert [ob.name for ob in geo["a"]] == ["m", "c"] and geo["b"][0].kind == "box"
    assert [ob.kind for ob in geo["world"]] == ["halfspace", "box"]
    assert [ob.name for ob in tc.load_collision_geometry(mj, m, groups=[3])["a"]] == ["c"]
    assert [ob.name for ob in tc.load_collision_geometry(MESH_XML.encode(), m)["a"]] == ["m", "c"]
    mesh = geo["a"][0]
    assert mesh.kind == "mesh" and mesh.signed  # MuJoCo collides the convex hull
    wall = geo["world"][1]
    od = ObstacleDistance(m, {"a": geo["a"], "b": geo["b"]}, [wall, geo["world"][0]])
    smap = tc.MujocoStateMap(m, mj)
    rng = np.random.default_rng(3)
    qpos = rng.uniform(-0.8, 0.8, (6, mj.nq))
    ctx = Context(m, smap.q(qpos)[:, None])
    d = od.distances(ctx)[:, 0].numpy()      # (6, 3 shapes, 2 obstacles)
    data = mujoco.MjData(mj)
    fwall = fcl.CollisionObject(fcl.Box(0.2, 0.8, 0.8), fcl.Transform(np.array([0.7, 0.0, 0.0])))
    gid = [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("m", "c", "bx")]
    vert = np.asarray(mj.mesh_vert, dtype=np.float64)
    seen_pen = False
    for s in range(6):
        data.qpos[:] = qpos[s]
        mujoco.mj_forward(mj, data)
        X, x = data.geom_xmat[gid[0]].reshape(3, 3), data.geom_xpos[gid[0]]
        Vw = vert @ X.T + x                   # MuJoCo's mesh vertices placed by MuJoCo
        floor_n = data.geom_xmat[0].reshape(3, 3)[:, 2]
        assert abs(d[s, 0, 1] - ((Vw - data.geom_xpos[0]) @ floor_n).min()) < 1e-12
        import trimesh
        hull = trimesh.Trimesh(Vw).convex_hull
        b = fcl.BVHModel()
        b.beginModel(len(hull.vertices), len(hull.faces))
        b.addSubModel(np.asarray(hull.vertices), np.asarray(hull.faces))
        b.endModel()
        ref = fcl.distance(fcl.CollisionObject(b, fcl.Transform()), fwall, fcl.DistanceRequest(), fcl.DistanceResult())
        if ref > 0:
            assert abs(d[s, 0, 0] - ref) < 1e-9
        for k, g in enumerate(gid):   # MuJoCo's own distance (its GJK tolerance: 1e-6)
            ref = _mj_distance(mj, data, g, mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, "wall"))
            assert abs(d[s, k, 0] - ref) < 1e-5
            seen_pen |= ref < 0
    assert seen_pen


def test_mjcf_unsupported_geometry_and_model_mismatch():
    ell = MESH_XML.replace('type="cylinder" size="0.04 0.1"', 'type="ellipsoid" size="0.04 0.1 0.05"')
    m = tc.load_mjcf(ell)
    with pytest.raises(tc.ModelError, match=r"geom 'c' of body 'a' is an ellipsoid.*ellipsoid='mesh'"):
        tc.load_collision_geometry(ell, m)
    (em,) = [ob for ob in tc.load_collision_geometry(ell, m, ellipsoid="mesh")["a"] if ob.name == "c"]
    r = np.linalg.norm((em.vertices - [0, 0.2, 0]) / [0.04, 0.1, 0.05], axis=1)
    assert em.kind == "mesh" and np.allclose(r, 1.0)
    hfield = '<hfield name="h" nrow="2" ncol="2" size="1 1 0.1 0.1"/>\n    <mesh name="tet"'
    hf = MESH_XML.replace('<mesh name="tet"', hfield)
    hf = hf.replace('<geom name="wall"', '<geom name="hf" type="hfield" hfield="h"/>\n    <geom name="wall"')
    mh = tc.load_mjcf(hf)
    with pytest.raises(tc.ModelError, match=r"geom 'hf' of body 'world' has unsupported geometry hfield"):
        tc.load_collision_geometry(hf, mh)
    with pytest.raises(ValueError, match="not a link of model"):
        tc.load_collision_geometry(MESH_XML, tc.load_mjcf(_gym("hopper.xml")))
    with pytest.raises(ValueError, match="ellipsoid must be"):
        tc.load_collision_geometry(MESH_XML, m, ellipsoid="box")
