"""load_sdf: the same robots written as SDF (generated here from example-robot-data URDFs in the two
pose conventions: SDF 1.9 poses relative to the parent link with quaternions, SDF 1.6 poses in the model
frame with axes in the model frame) and as MJCF (the seed paper's spherical arm: ball joints, joint
frames offset from their child links), the frame semantics of SDFormat's own test models, and a clear
ModelError for closed loops (cassie in example-robot-data) and every malformed case."""
from __future__ import annotations

import glob
import os

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import oracles as O
import torch_cmtm as tc
from torch_cmtm.loaders.urdf import read_urdf

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RTOL = 1e-10
T = lambda *xs: tuple(torch.as_tensor(x, dtype=torch.float64) for x in xs)


def _f(v):
    return " ".join(repr(float(x)) for x in np.ravel(v))


def _rpy(R):
    return Rotation.from_matrix(R).as_euler("xyz")  # extrinsic x-y-z: R = Rz(yaw) Ry(pitch) Rx(roll)


def _quat_xyzw(R):
    return Rotation.from_matrix(R).as_quat()


def _inertial(L):
    I = np.asarray(L["inertia"], dtype=float).tolist()
    L = dict(L, mass=float(L["mass"]))
    return (f"<inertial><pose>{_f(L['com'])} 0 0 0</pose><mass>{L['mass']!r}</mass><inertia>"
            f"<ixx>{I[0][0]!r}</ixx><ixy>{I[0][1]!r}</ixy><ixz>{I[0][2]!r}</ixz><iyy>{I[1][1]!r}</iyy>"
            f"<iyz>{I[1][2]!r}</iyz><izz>{I[2][2]!r}</izz></inertia></inertial>")


def _limit(j):
    parts = [f"<{k}>{float(j[k])!r}</{k}>" for k in ("lower", "upper", "effort", "velocity") if np.isfinite(j[k])]
    return f"<limit>{''.join(parts)}</limit>" if parts else ""


def sdf_twin(urdf_path, style):
    """The URDF as SDF. ``relative``: SDF 1.9, each link posed relative_to its parent link by the joint
    origin (quaternions), joint frame = child frame, axes in the joint frame. ``model``: SDF 1.6, link
    poses in the model frame (the URDF's link poses at q = 0), every other axis in the model frame
    (use_parent_model_frame)."""
    name, links, joints, _ = read_urdf(urdf_path)
    m = tc.load_urdf(urdf_path)
    fk = tc.forward_kinematics(m, torch.zeros(m.nq, dtype=torch.float64))
    parent = {j["child"]: j for j in joints}
    out = [f'<sdf version="{"1.9" if style == "relative" else "1.6"}"><model name="{name}">']
    for L in links:
        n = L["name"]
        if style == "relative" and n in parent:
            j = parent[n]
            pose = f'<pose relative_to="{j["parent"]}" rotation_format="quat_xyzw">{_f(j["p"])} {_f(_quat_xyzw(j["R"]))}</pose>'
        elif style == "relative":
            pose = ""
        else:
            li = m.link(n)
            pose = f"<pose>{_f(fk.p[li])} {_f(_rpy(fk.R[li].numpy()))}</pose>"
        out.append(f'<link name="{n}">{pose}{_inertial(L)}<visual name="v"><geometry><box><size>1 1 1</size></box>'
                   f'</geometry></visual></link>')
    for k, j in enumerate(joints):
        jt = {"revolute": "revolute", "continuous": "continuous", "prismatic": "prismatic", "fixed": "fixed"}[j["jtype"]]
        axis = ""
        if jt != "fixed":
            a, upmf = j["axis"] / np.linalg.norm(j["axis"]), ""
            if style == "model" and k % 2:
                a = fk.R[m.link(j["child"])].numpy() @ a  # joint frame = child frame at q = 0
                upmf = "<use_parent_model_frame>1</use_parent_model_frame>"
            axis = f"<axis><xyz>{_f(a)}</xyz>{upmf}{_limit(j) if jt != 'continuous' else ''}</axis>"
        out.append(f'<joint name="{j["name"]}" type="{jt}"><parent>{j["parent"]}</parent><child>{j["child"]}</child>'
                   f"{axis}</joint>")
    out.append("</model></sdf>")
    return "\n".join(out)


def _compare(a, b, n_states, seed, links=None):
    """Same physics of two models of one robot: link poses/twists/accelerations and torques by name."""
    assert set(a.joint_names) == set(b.joint_names)
    q, qd, qdd = O.random_state(b, n_states, seed=seed)
    qa, qda, qdda = np.zeros((n_states, a.nq)), np.zeros((n_states, a.nv)), np.zeros((n_states, a.nv))
    for n in b.joint_names:
        sa, sb = a.q_slice(n), b.q_slice(n)
        qa[:, sa], qda[:, sa], qdda[:, sa] = q[:, sb], qd[:, sb], qdd[:, sb]
    fa, fb = tc.forward_kinematics(a, *T(qa, qda, qdda)), tc.forward_kinematics(b, *T(q, qd, qdd))
    links = b.link_names if links is None else links
    ia, ib = [a.link(n) for n in links], [b.link(n) for n in links]
    for k in ("R", "p", "v", "w", "dv", "dw"):
        assert O.rel_err(getattr(fa, k)[:, ia], getattr(fb, k)[:, ib]) < RTOL, k
    ta, tb = tc.inverse_dynamics(a, *T(qa, qda, qdda)), tc.inverse_dynamics(b, *T(q, qd, qdd))
    for n in b.joint_names:
        assert O.rel_err(ta[:, a.v_slice(n)], tb[:, b.v_slice(n)]) < RTOL, n
    assert O.rel_err(tc.external_wrench(a, *T(qa, qda, qdda)), tc.external_wrench(b, *T(q, qd, qdd))) < RTOL


@pytest.mark.parametrize("style", ["relative", "model"])
@pytest.mark.parametrize("robot,floating", [("panda", False), ("talos", True), ("talos", False)])
def test_sdf_twin_of_urdf(robot, floating, style):
    path = O.erd_path(O.ROBOTS[robot][0])
    ref = tc.load_urdf(path, floating_base=floating)
    m = tc.load_sdf(sdf_twin(path, style), floating_base=floating)
    assert ("world" in m.link_names) == (not floating) and m.nv == ref.nv
    assert set(m.link_names) - {"world"} == set(ref.link_names)
    for n in ref.joint_names:
        sa, sb = m.q_slice(n), ref.q_slice(n)
        for k in ("lower", "upper", "effort_limit", "velocity_limit"):
            assert torch.equal(getattr(m, k)[sa], getattr(ref, k)[sb]), (n, k)
    _compare(m, ref, 3, seed=1)


def _mjcf_twin(mj):
    """The compiled MJCF (one ball or hinge joint per body, anchors at jnt_pos) as SDF 1.9: links posed
    relative to their parent link, joint frames at the anchors (relative to the child link)."""
    import mujoco

    name = lambda i: "world" if i == 0 else mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, i)
    out = ['<sdf version="1.9"><model name="arm">']
    for i in range(1, mj.nbody):
        R = tc.so3.quat_to_matrix(torch.as_tensor(mj.body_quat[i])).numpy()
        Ri = tc.so3.quat_to_matrix(torch.as_tensor(mj.body_iquat[i])).numpy()
        I = Ri @ np.diag(mj.body_inertia[i]) @ Ri.T
        par = int(mj.body_parentid[i])
        rel = f' relative_to="{name(par)}"' if par else ""
        out.append(f'<link name="{name(i)}"><pose{rel}>{_f(mj.body_pos[i])} {_f(_rpy(R))}</pose>'
                   + _inertial(dict(com=mj.body_ipos[i], mass=float(mj.body_mass[i]), inertia=I)) + "</link>")
        for j in range(mj.body_jntadr[i], mj.body_jntadr[i] + mj.body_jntnum[i]):
            jn = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, j)
            jt = {int(mujoco.mjtJoint.mjJNT_BALL): "ball", int(mujoco.mjtJoint.mjJNT_HINGE): "revolute"}[int(mj.jnt_type[j])]
            axis = f"<axis><xyz>{_f(mj.jnt_axis[j])}</xyz></axis>" if jt == "revolute" else ""
            parent = name(par) if par else "world"
            out.append(f'<joint name="{jn}" type="{jt}"><pose>{_f(mj.jnt_pos[j])} 0 0 0</pose><parent>{parent}</parent>'
                       f"<child>{name(i)}</child>{axis}</joint>")
    out.append("</model></sdf>")
    return "\n".join(out)


def test_sdf_twin_of_mjcf_ball_joints_and_joint_frames():
    """The seed paper's spherical arm (ball joints) as SDF, joint frames at MuJoCo's anchors: the same
    physics as load_mjcf (links and sites compared by name), fixed to the world by its first joint."""
    import mujoco
    path = os.path.join(ROOT, "models", "spherical_arm.xml")
    mj = mujoco.MjModel.from_xml_path(path)
    ref = tc.load_mjcf(mj)
    xml = _mjcf_twin(mj)
    m = tc.load_sdf(xml, gravity=(0.3, -1.0, -9.81))
    ref.gravity = (0.3, -1.0, -9.81)
    assert m.joint_types == ref.joint_types == ["spherical"] * 5
    bodies = [n for n in ref.link_names if n in m.link_names]
    assert len(bodies) == mj.nbody
    _compare(m, ref, 4, seed=2, links=bodies)
    # the hinge version with an anchor offset: joint frames differ from the child frames
    hinge = mujoco.MjModel.from_xml_string(open(path).read().replace('type="ball"', 'type="hinge" axis="0.3 0.4 0.5" pos="0.01 0.02 0"'))
    ref_h = tc.load_mjcf(hinge)
    assert ref_h.joint_types == ["revolute"] * 5 and float(ref_h.gravity.abs().max()) == 0.0
    ref_h.gravity = (0.0, 0.5, -9.81)
    _compare(tc.load_sdf(_mjcf_twin(hinge), gravity=(0.0, 0.5, -9.81)), ref_h, 3, seed=3,
             links=[n for n in ref_h.link_names if n in bodies])


# ---------------------------------------------------------------------------------------------- frame semantics
FRAMES = """<sdf version="1.7"><model name="frames">
  <link name="P"><pose>1 0 0 0 0 0</pose></link>
  <link name="C"><pose>2 0 0 0 1.5707963267948966 0</pose></link>
  <joint name="J" type="fixed"><pose>0 3 0 0 -1.5707963267948966 0</pose><parent>P</parent><child>C</child></joint>
  <frame name="F1"><pose relative_to="P">0 0 1 0 0 0</pose></frame>
  <frame name="F2"><pose relative_to="C">0 0 2 0 0 0</pose></frame>
  <frame name="F3"><pose relative_to="J">0 0 3 0 1.5707963267948966 0</pose></frame>
  <frame name="F4"><pose relative_to="F3">0 0 4 0 -1.5707963267948966 0</pose></frame>
  <frame name="F5" attached_to="C"><pose>0.5 0 0 0 0 0</pose></frame>
</model></sdf>"""


def test_frame_semantics_of_sdformat():
    """Poses as libsdformat resolves them (its test model model_frame_relative_to_joint.sdf): P (1,0,0);
    C (2,0,0) pitched pi/2; J (2,3,0) unrotated; F1 (1,0,1); F2 (4,0,0) pitched pi/2; F3 (2,3,3) pitched
    pi/2; F4 (6,3,3) unrotated; F5 attached to C (its pose relative to C by default)."""
    m = tc.load_sdf(FRAMES)
    fk = tc.forward_kinematics(m, torch.zeros(0, dtype=torch.float64))
    Ry = lambda a: Rotation.from_euler("y", a).as_matrix()
    want = {"P": ((1, 0, 0), np.eye(3)), "C": ((2, 0, 0), Ry(np.pi / 2)), "F1": ((1, 0, 1), np.eye(3)),
            "F2": ((4, 0, 0), Ry(np.pi / 2)), "F3": ((2, 3, 3), Ry(np.pi / 2)), "F4": ((6, 3, 3), np.eye(3)),
            "F5": ((2, 0, -0.5), Ry(np.pi / 2))}
    for n, (p, R) in want.items():
        assert np.abs(fk.p[m.link(n)].numpy() - p).max() < 1e-12, n
        assert np.abs(fk.R[m.link(n)].numpy() - R).max() < 1e-12, n
    # the frames are fixed to the links they are attached to (F3, F4 to C through J)
    assert len({m.link_body[m.link(n)] for n in ("C", "F2", "F3", "F4", "F5", "P", "F1")}) == 1  # all fixed


AXES = """<sdf version="{v}"><model name="axes">
  <link name="P1"><pose>1 0 0 0 1.5707963267948966 0</pose></link>
  <link name="C1"><pose>2 0 0 0 -1.5707963267948966 0</pose></link>
  <joint name="J1" type="revolute"><pose>0 0 1 0 0 0</pose><parent>P1</parent><child>C1</child>
    <axis><xyz>0 0 1</xyz>{upmf}</axis></joint>
  <link name="P2"><pose>3 0 0 0 1.5707963267948966 0</pose></link>
  <joint name="J2" type="revolute"><pose relative_to="P2">0 0 2 0 0 0</pose><parent>P2</parent><child>C2</child>
    <axis><xyz expressed_in="__model__">0 0 1</xyz></axis></joint>
  <link name="C2"><pose relative_to="J2">4 0 0 0 0 0</pose></link>
  <joint name="W" type="fixed"><parent>world</parent><child>P1</child></joint>
  <joint name="W2" type="fixed"><parent>P1</parent><child>P2</child></joint>
</model></sdf>"""


@pytest.mark.parametrize("version,upmf,axis1", [("1.7", "", (-1, 0, 0)), ("1.6", "", (-1, 0, 0)),
                                                ("1.6", "<use_parent_model_frame>true</use_parent_model_frame>", (0, 0, 1)),
                                                ("1.4", "", (0, 0, 1))])
def test_joint_axis_expressed_in(version, upmf, axis1):
    """libsdformat's model_joint_axis_expressed_in.sdf: J1's axis (0 0 1) is in the joint frame (pitched
    -pi/2: (-1, 0, 0) in the model) unless use_parent_model_frame or SDF 1.4 put it in the model frame;
    J2's axis is expressed in the model frame. The world angular velocity of the child at unit joint rate is
    the axis in the model frame, and the joint origin (J1 at (1, 0, 0), J2 at (5, 0, 0)) does not move."""
    xml = AXES.format(v=version, upmf=upmf)
    if version == "1.4":
        xml = xml.replace(' relative_to="P2"', "").replace(' relative_to="J2"', "").replace(' expressed_in="__model__"', "")
    m = tc.load_sdf(xml)
    for jn, child, axis in (("J1", "C1", axis1), ("J2", "C2", (0, 0, 1))):
        qd = torch.zeros(m.nv, dtype=torch.float64)
        qd[m.v_slice(jn)] = 1.0
        fk = tc.forward_kinematics(m, torch.zeros(m.nq, dtype=torch.float64), qd)
        w = fk.R[m.link(child)] @ fk.w[m.link(child)]
        assert np.abs(w.numpy() - axis).max() < 1e-12, (jn, w)
        if version != "1.4":
            # the child moves about the joint frame's origin: the joint point has no velocity
            jp = {"J1": (1.0, 0.0, 0.0), "J2": (5.0, 0.0, 0.0)}[jn]  # J1: C1 + R(C1) (0 0 1); J2: P2 + R(P2) (0 0 2)
            v = fk.R[m.link(child)] @ fk.v[m.link(child)] + torch.linalg.cross(w, torch.as_tensor(jp).double() - fk.p[m.link(child)])
            assert float(v.abs().max()) < 1e-12, jn


def test_pose_formats_and_model_pose():
    """Degrees and quat_xyzw poses (SDF 1.9) equal radians/rpy; the model's pose places a fixed base in
    the world and does not enter a floating base."""
    base = ('<sdf version="1.9"><model name="m">{mp}<link name="a"><pose{attr}>{pose}</pose><inertial><mass>2</mass>'
            '</inertial></link><link name="b"><pose relative_to="a">0 0 1 0 0 0</pose></link>'
            '<joint name="j" type="revolute"><parent>a</parent><child>b</child><axis><xyz>1 0 0</xyz></axis></joint>'
            "</model></sdf>")
    rpy = np.array([0.3, -0.2, 0.5])
    forms = [("", f"0.1 0.2 0.3 {_f(rpy)}"), (' degrees="true"', f"0.1 0.2 0.3 {_f(np.degrees(rpy))}"),
             (' rotation_format="quat_xyzw"', f"0.1 0.2 0.3 {_f(_quat_xyzw(Rotation.from_euler('xyz', rpy).as_matrix()))}")]
    models = [tc.load_sdf(base.format(mp="", attr=a, pose=p)) for a, p in forms]
    for mm in models[1:]:
        for k in ("R0", "p0", "M", "link_R", "link_p"):
            assert torch.allclose(getattr(mm, k), getattr(models[0], k), rtol=0, atol=1e-12), k
    placed = tc.load_sdf(base.format(mp="<pose>1 2 3 0 0 1.5707963267948966</pose>", attr="", pose=forms[0][1]))
    q = torch.tensor([0.4], dtype=torch.float64)
    fk0, fk1 = tc.forward_kinematics(models[0], q), tc.forward_kinematics(placed, q)
    Rz = Rotation.from_euler("z", np.pi / 2).as_matrix()
    for n in ("a", "b"):
        assert np.abs(fk1.p[placed.link(n)].numpy() - (Rz @ fk0.p[models[0].link(n)].numpy() + [1, 2, 3])).max() < 1e-12
        assert np.abs(fk1.R[placed.link(n)].numpy() - Rz @ fk0.R[models[0].link(n)].numpy()).max() < 1e-12
    fl0 = tc.load_sdf(base.format(mp="", attr="", pose=forms[0][1]), floating_base=True)
    fl1 = tc.load_sdf(base.format(mp="<pose>1 2 3 0 0 1</pose>", attr="", pose=forms[0][1]), floating_base=True)
    for k in ("R0", "p0", "M", "link_R", "link_p"):
        assert torch.equal(getattr(fl0, k), getattr(fl1, k))
    assert fl0.joint_types == ["free", "revolute"] and "world" not in fl0.link_names


def test_default_inertial_and_types():
    """No <inertial>: SDFormat's default mass 1 and unit inertia; continuous without limits; ball."""
    xml = ('<sdf version="1.7"><model name="m"><link name="a"/><link name="b"><inertial><mass>0.5</mass></inertial></link>'
           '<link name="c"/><joint name="j1" type="continuous"><parent>a</parent><child>b</child>'
           '<axis><xyz>0 1 0</xyz><limit><lower>-1</lower><upper>1</upper><effort>-1</effort></limit></axis></joint>'
           '<joint name="j2" type="ball"><parent>b</parent><child>c</child></joint></model></sdf>')
    m = tc.load_sdf(xml)
    assert m.joint_types == ["revolute", "spherical"]
    assert abs(m.total_mass - 2.5) < 1e-15
    torch.testing.assert_close(m.M[m.link_body[m.link("c")]], torch.eye(6, dtype=torch.float64))
    s = m.q_slice("j1")
    assert torch.isinf(m.lower[s]).all() and torch.isinf(m.upper[s]).all() and torch.isinf(m.effort_limit[s]).all()


# ---------------------------------------------------------------------------------------------- errors
def _cassie():
    return sorted(glob.glob(os.path.join(os.path.dirname(O.erd_path("cassie_description/robots/cassie.sdf")), "*.sdf")))


@pytest.mark.parametrize("path", _cassie(), ids=os.path.basename)
def test_cassie_closed_loops_are_a_clear_error(path):
    with pytest.raises(tc.ModelError, match=rf"load_sdf: '{path}': link '[a-z-]+' has two parent joints "
                                            r"\('[a-z-]+' and '[a-z-]+'\): closed kinematic loops are not supported"):
        tc.load_sdf(path)


GOOD = ('<sdf version="1.7"><model name="m"><link name="a"><inertial><mass>1</mass></inertial></link><link name="b"/>'
        '<joint name="j" type="revolute"><parent>a</parent><child>b</child><axis><xyz>1 0 0</xyz></axis></joint>'
        "</model></sdf>")
SDF_BAD = [
    ("world file", '<sdf version="1.7"><world name="w"/></sdf>', r"a <world> file"),
    ("two models", '<sdf version="1.7"><model name="a"><link name="x"/></model><model name="b"/></sdf>', r"expected exactly one <model> in <sdf>, found 2"),
    ("include", GOOD.replace("</model>", "<include><uri>x</uri></include></model>"), r"<include> inside a model is not supported"),
    ("nested", GOOD.replace("</model>", '<model name="n"/></model>'), r"<model> inside a model is not supported"),
    ("universal", GOOD.replace('type="revolute"', 'type="universal"'), r"joint 'j' has unsupported type 'universal'"),
    ("unknown type", GOOD.replace('type="revolute"', 'type="hinge"'), r"joint 'j' has unknown type 'hinge'"),
    ("NaN mass", GOOD.replace("<mass>1</mass>", "<mass>nan</mass>"), r"link 'a' <mass>: non-finite value 'nan'"),
    ("negative mass", GOOD.replace("<mass>1</mass>", "<mass>-2</mass>"), r"link 'a': negative mass -2.0"),
    ("bad pose", GOOD.replace('<link name="b"/>', '<link name="b"><pose>1 2 3</pose></link>'), r"link 'b' <pose>: expected 6 numbers"),
    ("inf pose", GOOD.replace('<link name="b"/>', '<link name="b"><pose>1 2 3 0 inf 0</pose></link>'), r"link 'b' <pose>: non-finite"),
    ("unknown relative_to", GOOD.replace('<link name="b"/>', '<link name="b"><pose relative_to="ghost">0 0 0 0 0 0</pose></link>'),
     r"link 'b': <pose relative_to='ghost'> names an unknown frame"),
    ("pose cycle", GOOD.replace('<link name="b"/>', '<link name="b"><pose relative_to="f">0 0 0 0 0 0</pose></link>'
                                '<frame name="f"><pose relative_to="b">0 0 0 0 0 0</pose></frame>'), r"defined in a cycle"),
    ("zero axis", GOOD.replace("<xyz>1 0 0</xyz>", "<xyz>0 0 0</xyz>"), r"joint 'j': zero axis"),
    ("NaN axis", GOOD.replace("<xyz>1 0 0</xyz>", "<xyz>0 nan 0</xyz>"), r"joint 'j' <axis><xyz>: non-finite"),
    ("unknown expressed_in", GOOD.replace("<xyz>1 0 0</xyz>", '<xyz expressed_in="nope">1 0 0</xyz>'), r"expressed_in='nope'>: unknown frame"),
    ("unknown child", GOOD.replace("<child>b</child>", "<child>ghost</child>"), r"joint 'j': its child 'ghost' is not a link or frame of the model"),
    ("no parent", GOOD.replace("<parent>a</parent>", ""), r"joint 'j': no <parent>"),
    ("duplicate name", GOOD.replace('<link name="b"/>', '<link name="b"/><frame name="a"/>'), r"frame 'a': the name is already used"),
    ("two trees", GOOD.replace('<link name="b"/>', '<link name="b"/><link name="z"/>'), r"2 separate trees"),
    ("world joint with floating base", GOOD.replace("</model>", '<link name="w"/><joint name="jw" type="fixed"><parent>world</parent>'
                                                    "<child>a</child></joint></model>"), r"floating_base=True, but joint\(s\) \['jw'\]"),
    ("urdf", '<robot name="r"><link name="a"/></robot>', r"no <sdf> element found \(the root element is <robot>\) \(a URDF file"),
    ("malformed", GOOD[:40], r"malformed XML in XML text"),
    ("no links", '<sdf version="1.7"><model name="m"/></sdf>', r"model 'm' has no <link>"),
]


@pytest.mark.parametrize("what,xml,msg", SDF_BAD, ids=[b[0] for b in SDF_BAD])
def test_malformed_sdf_raise_model_error(what, xml, msg):
    with pytest.raises(tc.ModelError, match=msg) as e:
        tc.load_sdf(xml, floating_base=what.endswith("floating base"))
    assert str(e.value).startswith(("load_sdf: XML text", "load_sdf: malformed XML in XML text"))
    assert len(str(e.value)) < 400
