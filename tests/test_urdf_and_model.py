"""URDF loading and model building: against Pinocchio's own URDF parser and a hand-built Pinocchio model;
re-rooting; clear errors for descriptions we cannot represent."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

import torch_cmtm as tc
import oracles as O

# relative to the quantity's scale over the states compared: ~100x above the worst error measured with
# `pytest tests/test_urdf_and_model.py --oracle-errors` against Pinocchio (1.2e-15, the re-rooted Talos)
RTOL = 2e-13

assert_rel = O.assert_rel  # max |ours - ref| <= rtol * max |ref| (the quantity's scale)


def T(*xs):
    return tuple(torch.as_tensor(x, dtype=torch.float64) for x in xs)


def pin_frames(m, pm, qp, vp=None, ap=None):
    """World poses and LOCAL velocities/accelerations of our links, from Pinocchio."""
    pd = pm.createData()
    vp = np.zeros(pm.nv) if vp is None else vp
    ap = np.zeros(pm.nv) if ap is None else ap
    pin.forwardKinematics(pm, pd, qp, vp, ap)
    pin.updateFramePlacements(pm, pd)
    out = {k: [] for k in ("R", "p", "v", "w", "dv", "dw")}
    for n in m.link_names:
        f = pm.getFrameId(n, pin.BODY)
        V, A = pin.getFrameVelocity(pm, pd, f, pin.LOCAL), pin.getFrameAcceleration(pm, pd, f, pin.LOCAL)
        for k, x in zip(out, (pd.oMf[f].rotation, pd.oMf[f].translation, V.linear, V.angular, A.linear, A.angular)):
            out[k].append(x.copy())
    return {k: np.stack(v) for k, v in out.items()}, pd


def check_fk(m, pm, q, qd, qdd, what):
    qp, vp, ap = O.to_pin(m, pm, q, qd, qdd)
    ref, _ = pin_frames(m, pm, qp, vp, ap)
    fk = tc.forward_kinematics(m, *T(q, qd, qdd))
    for k in ref:
        assert_rel(getattr(fk, k), ref[k], RTOL, f"{what} {k}")


# ---- loading ------------------------------------------------------------------------------------------
def test_load_from_path_and_from_xml_string_agree():
    path = O.erd_path(O.ROBOTS["panda"][0])
    a = tc.load_urdf(path)
    with open(path) as fh:
        b = tc.load_urdf(fh.read())
    assert a.link_names == b.link_names and a.joint_names == b.joint_names and a.parent == b.parent
    for k in ("R0", "p0", "axis", "M", "link_R", "link_p"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    q, qd, qdd = O.random_state(a, 3, seed=1)
    assert torch.equal(tc.inverse_dynamics(a, *T(q, qd, qdd)), tc.inverse_dynamics(b, *T(q, qd, qdd)))


def test_fixed_joints_merged_and_frames_correct():
    """Panda: fixed joints (link0 to the world, link7 -> link8 -> hand) are merged into bodies, but every
    link stays a frame whose pose, velocity and acceleration equal Pinocchio's."""
    m, pm = O.load_pair("panda")
    assert m.nb == 1 + len(m.joint_names)  # one body per moving joint plus the fixed root
    assert len(m.link_names) > m.nb
    for n in ("panda_link8", "panda_hand", "panda_link0"):
        assert n in m.link_names
    assert m.link_body[m.link("panda_hand")] == m.link_body[m.link("panda_link7")]
    assert m.link_body[m.link("panda_link0")] == 0
    # total mass conserved by merging
    from pytorch_kinematics.urdf_parser_py.urdf import URDF
    robot = URDF.from_xml_file(O.erd_path(O.ROBOTS["panda"][0]))
    mass = sum(l.inertial.mass for l in robot.links if l.inertial is not None)
    assert abs(m.total_mass - mass) < 1e-12
    q, qd, qdd = O.random_state(m, 4, seed=2)
    for i in range(4):
        check_fk(m, pm, q[i], qd[i], qdd[i], "panda")


def test_mimic_joints_load_as_independent_joints():
    m, pm = O.load_pair("panda")
    assert "panda_finger_joint2" in m.joint_names and m.nq == pm.nq == 9
    assert m.mimic == {"panda_finger_joint2": ("panda_finger_joint1", 1.0, 0.0)}
    xml = """<robot name="mim">
      <link name="a"/><link name="b"><inertial><mass value="1"/><inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>
      <link name="c"><inertial><mass value="1"/><inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j2" type="prismatic"><parent link="b"/><child link="c"/><axis xyz="1 0 0"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/><mimic joint="j1" multiplier="-2.5" offset="0.1"/></joint>
    </robot>"""
    m2 = tc.load_urdf(xml)
    assert m2.joint_names == ["j1", "j2"] and m2.nq == 2
    assert m2.mimic == {"j2": ("j1", -2.5, 0.1)}
    # independent: moving j2 alone moves c and not b
    fk = tc.forward_kinematics(m2, torch.tensor([0.0, 0.3], dtype=torch.float64))
    assert torch.allclose(fk.p[m2.link("c")], torch.tensor([0.3, 0, 0], dtype=torch.float64))
    assert torch.allclose(fk.p[m2.link("b")], torch.zeros(3, dtype=torch.float64))


def test_q_slice_and_v_slice():
    m, pm = O.load_pair("talos")
    assert m.q_slice("root_joint") == slice(0, 6) and m.v_slice("root_joint") == slice(0, 6)
    covered = []
    for n in m.joint_names:
        s = m.q_slice(n)
        assert m.v_slice(n) == s
        covered.extend(range(s.start, s.stop))
        if n != "root_joint":
            assert s.stop - s.start == 1
    assert sorted(covered) == list(range(m.nq))  # a partition of q
    # the slice picks the torque Pinocchio puts on that joint (by name)
    q, qd, qdd = O.random_state(m, 1, seed=4)
    tau = tc.inverse_dynamics(m, *T(q[0], qd[0], qdd[0])).numpy()
    qp, vp, ap = O.to_pin(m, pm, q[0], qd[0], qdd[0])
    tp = pin.rnea(pm, pm.createData(), qp, vp, ap)
    for n in ("leg_left_4_joint", "arm_right_2_joint", "head_1_joint"):
        j = pm.joints[pm.getJointId(n)]
        assert_rel(tau[m.v_slice(n)][0], tp[j.idx_v], RTOL, "torque by joint name", floor=np.abs(tp).max())
    with pytest.raises(KeyError, match="unknown joint 'nope'"):
        m.q_slice("nope")
    with pytest.raises(KeyError, match="unknown link 'nope'"):
        m.link("nope")


# ---- ModelBuilder vs a Pinocchio model built by hand ----------------------------------------------------
def _rot(rv):
    return tc.so3.exp(torch.as_tensor(rv, dtype=torch.float64)).numpy()


LINKS = {  # name: mass, com, inertia about the com (link frame)
    "base": (2.0, (0.01, -0.02, 0.05), np.diag([0.03, 0.04, 0.05])),
    "l1": (1.2, (0.0, 0.1, 0.02), np.array([[0.02, 0.001, 0.0], [0.001, 0.01, 0.002], [0.0, 0.002, 0.015]])),
    "l2": (0.8, (0.05, 0.0, -0.03), np.diag([0.01, 0.012, 0.006])),
    "l3": (0.5, (0.0, 0.0, 0.1), np.diag([0.004, 0.004, 0.001])),
    "l4": (0.3, (0.02, 0.01, 0.0), np.diag([0.001, 0.002, 0.002])),  # fixed to l3
    "l5": (0.7, (0.1, 0.0, 0.0), np.diag([0.002, 0.006, 0.006])),
}
# name, type, parent, child, xyz, rotation vector, axis
JOINTS = [
    ("j1", "revolute", "base", "l1", (0.0, 0.0, 0.2), (0.1, -0.2, 0.3), (1.0, 2.0, 3.0)),
    ("j2", "prismatic", "l1", "l2", (0.0, 0.3, 0.0), (0.0, 0.4, 0.0), (0.0, 1.0, 1.0)),
    ("j3", "spherical", "l2", "l3", (0.1, 0.0, 0.1), (0.2, 0.0, -0.1), (0.0, 0.0, 1.0)),
    ("j4", "fixed", "l3", "l4", (0.0, 0.05, 0.2), (0.3, 0.3, 0.0), (0.0, 0.0, 1.0)),
    ("j5", "revolute", "l1", "l5", (0.0, -0.1, 0.1), (0.0, 0.0, 0.5), (1.0, 0.0, 0.0)),
]


def build_ours(floating):
    b = tc.ModelBuilder(name="hand")
    for n, (mass, c, I) in LINKS.items():
        b.add_link(n, mass=mass, com=c, inertia=I)
    for n, t, par, ch, xyz, rv, ax in JOINTS:
        b.add_joint(n, t, par, ch, xyz=xyz, rot=_rot(rv), axis=ax)
    return b.build(floating_base=floating)


def build_pin(floating):
    pm = pin.Model()
    inert = {n: pin.Inertia(mass, np.array(c), I) for n, (mass, c, I) in LINKS.items()}
    link_joint = {}  # link -> (pinocchio joint id, placement of the link frame in that joint's frame)
    if floating:
        jid = pm.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root_joint")
        pm.appendBodyToJoint(jid, inert["base"], pin.SE3.Identity())
        link_joint["base"] = (jid, pin.SE3.Identity())
    else:
        pm.appendBodyToJoint(0, inert["base"], pin.SE3.Identity())
        link_joint["base"] = (0, pin.SE3.Identity())
    for n, t, par, ch, xyz, rv, ax in JOINTS:
        pj, pM = link_joint[par]
        placement = pM * pin.SE3(_rot(rv), np.array(xyz))
        ax = np.asarray(ax) / np.linalg.norm(ax)
        if t == "fixed":
            pm.appendBodyToJoint(pj, inert[ch], placement)
            link_joint[ch] = (pj, placement)
            continue
        jm = {"revolute": lambda: pin.JointModelRevoluteUnaligned(ax),
              "prismatic": lambda: pin.JointModelPrismaticUnaligned(ax),
              "spherical": pin.JointModelSpherical}[t]()
        jid = pm.addJoint(pj, jm, placement, n)
        pm.appendBodyToJoint(jid, inert[ch], pin.SE3.Identity())
        link_joint[ch] = (jid, pin.SE3.Identity())
    for n, (jid, M) in link_joint.items():
        pm.addFrame(pin.Frame(n, jid, M, pin.FrameType.BODY))
    return pm


@pytest.mark.parametrize("floating", [False, True])
def test_builder_matches_hand_built_pinocchio(floating):
    m, pm = build_ours(floating), build_pin(floating)
    assert m.joint_types == (["free"] if floating else []) + ["revolute", "prismatic", "spherical", "revolute"]
    assert m.nv == pm.nv and set(m.link_names) == set(LINKS)
    assert abs(m.total_mass - sum(v[0] for v in LINKS.values())) < 1e-12
    q, qd, qdd = O.random_state(m, 6, seed=7 + floating)
    P = O.v_perm(m, pm)
    for i in range(6):
        check_fk(m, pm, q[i], qd[i], qdd[i], "builder")
        qp, vp, ap = O.to_pin(m, pm, q[i], qd[i], qdd[i])
        pd = pm.createData()
        tau_ref = pin.rnea(pm, pd, qp, vp, ap)[P]
        Fex_ref = O.pin_external_wrench(pm, pd)
        H = pin.crba(pm, pd, qp)
        H = (np.triu(H) + np.triu(H, 1).T)[np.ix_(P, P)]
        tq = T(q[i], qd[i], qdd[i])
        assert_rel(tc.inverse_dynamics(m, *tq), tau_ref, RTOL, "builder tau")
        assert_rel(tc.external_wrench(m, *tq), Fex_ref, RTOL, "builder F_ex")
        assert_rel(tc.mass_matrix(m, tq[0]), H, RTOL, "builder mass matrix")
        c, vc, ac = O.pin_com_with_universe(pm, pd, qp, vp, ap)
        ours = tc.center_of_mass(m, *tq)
        for x, r, k in zip(ours, (c, vc, ac), ("com", "vcom", "acom")):
            assert_rel(x, r, RTOL, f"builder {k}")


# ---- re-rooting ------------------------------------------------------------------------------------------
def test_reroot_talos_at_left_sole_same_physics():
    """Talos re-rooted at ``left_sole_link`` (free joint on the foot; the leg's joints reversed).

    Take a pelvis-rooted state, give the foot's world pose, LOCAL twist and LOCAL acceleration (Pinocchio)
    to the new free joint, keep the actuated coordinates. Then (a) every link has the pose, velocity and
    acceleration of the pelvis-rooted Pinocchio model; (b) the world wrench on the tree now acts on the
    foot: Pinocchio's pelvis-rooted rnea with that wrench applied to the foot as an external force needs
    no base wrench and gives our actuated torques (same physical motion, same joint torques)."""
    path = O.erd_path(O.ROBOTS["talos"][0])
    m, pm = O.load_pair("talos")
    mr = tc.load_urdf(path, floating_base=True, root_link="left_sole_link")
    assert mr.root_link == "left_sole_link" and mr.nv == m.nv
    assert set(mr.link_names) == set(m.link_names) and set(mr.joint_names) == set(m.joint_names)
    assert abs(mr.total_mass - m.total_mass) < 1e-12
    fid = pm.getFrameId("left_sole_link", pin.BODY)
    jfoot = pm.frames[fid].parentJoint
    q, qd, qdd = O.random_state(m, 5, seed=11)
    Pr = O.v_perm(mr, pm)
    for i in range(5):
        qp, vp, ap = O.to_pin(m, pm, q[i], qd[i], qdd[i])
        ref, pd = pin_frames(mr, pm, qp, vp, ap)
        oMf = pd.oMf[fid]
        V, A = pin.getFrameVelocity(pm, pd, fid, pin.LOCAL), pin.getFrameAcceleration(pm, pd, fid, pin.LOCAL)
        qr, qdr, qddr = np.zeros(mr.nq), np.zeros(mr.nv), np.zeros(mr.nv)
        s = mr.q_slice("root_joint")
        qr[s] = np.r_[oMf.translation, tc.so3.log(torch.as_tensor(oMf.rotation)).numpy()]
        qdr[s], qddr[s] = V.vector, A.vector
        for n in mr.joint_names[1:]:
            a, b = m.q_slice(n), mr.q_slice(n)
            qr[b], qdr[b], qddr[b] = q[i][a], qd[i][a], qdd[i][a]
        tq = T(qr, qdr, qddr)
        fk = tc.forward_kinematics(mr, *tq)
        for k in ref:
            assert_rel(getattr(fk, k), ref[k], RTOL, f"re-rooted FK {k}")
        tau = tc.inverse_dynamics(mr, *tq).numpy()
        F = tc.external_wrench(mr, *tq).numpy()
        fext = [pin.Force.Zero() for _ in range(pm.njoints)]
        fext[jfoot] = pd.oMi[jfoot].actInv(pin.Force(F))
        tp = pin.rnea(pm, pm.createData(), qp, vp, ap, fext)
        scale = np.abs(tp).max()
        assert_rel(tp[:6], np.zeros(6), RTOL, "re-rooted pelvis wrench vanishes", floor=scale)
        assert_rel(tau[6:], tp[Pr][6:], RTOL, "re-rooted actuated torques")
        # our root wrench is that world wrench seen in the foot frame
        assert_rel(tau[:6], oMf.actInv(pin.Force(F)).vector, RTOL, "re-rooted base wrench")


def test_reroot_fixed_base_keeps_relative_poses():
    """A fixed-base Panda re-rooted at the hand: relative link poses are those of the original."""
    path = O.erd_path(O.ROBOTS["panda"][0])
    m = tc.load_urdf(path)
    mr = tc.load_urdf(path, root_link="panda_hand")
    q, _, _ = O.random_state(m, 3, seed=12)
    qr = np.zeros_like(q)
    for n in m.joint_names:
        qr[:, mr.q_slice(n)] = q[:, m.q_slice(n)]
    a = tc.forward_kinematics(m, torch.as_tensor(q))
    b = tc.forward_kinematics(mr, torch.as_tensor(qr))
    ia = [m.link(n) for n in m.link_names]
    ib = [mr.link(n) for n in m.link_names]
    # relative pose of every link in the hand frame
    h_a, h_b = m.link("panda_hand"), mr.link("panda_hand")
    Ra = a.R[:, h_a, None].transpose(-1, -2) @ a.R[:, ia]
    pa = (a.R[:, h_a, None].transpose(-1, -2) @ (a.p[:, ia] - a.p[:, h_a, None])[..., None])[..., 0]
    Rb = b.R[:, h_b, None].transpose(-1, -2) @ b.R[:, ib]
    pb = (b.R[:, h_b, None].transpose(-1, -2) @ (b.p[:, ib] - b.p[:, h_b, None])[..., None])[..., 0]
    assert_rel(Rb, Ra.numpy(), RTOL, "relative R")
    assert_rel(pb, pa.numpy(), RTOL, "relative p")
    assert torch.allclose(b.p[:, h_b], torch.zeros(3, dtype=torch.float64), atol=1e-15)


# ---- errors ------------------------------------------------------------------------------------------------
def _urdf(body):
    return f'<robot name="bad">{body}</robot>'


L = '<link name="{}"/>'
J = '<joint name="{}" type="{}"><parent link="{}"/><child link="{}"/><axis xyz="0 0 1"/></joint>'


def test_error_closed_loop():
    xml = _urdf(L.format("a") + L.format("b") + L.format("c") + J.format("j1", "revolute", "a", "b")
                + J.format("j2", "revolute", "a", "c") + J.format("j3", "revolute", "b", "c"))
    with pytest.raises(tc.ModelError, match=r"link 'c' has two parent joints.*closed kinematic loops"):
        tc.load_urdf(xml)


def test_error_two_roots():
    xml = _urdf(L.format("a") + L.format("b") + L.format("c") + J.format("j1", "revolute", "a", "b"))
    with pytest.raises(tc.ModelError, match=r"exactly one root, found 2"):
        tc.load_urdf(xml)


@pytest.mark.parametrize("jtype", ["screw", "universal"])
def test_error_unknown_joint_type(jtype):
    xml = _urdf(L.format("a") + L.format("b") + J.format("jx", jtype, "a", "b"))
    with pytest.raises(tc.ModelError, match=rf"joint 'jx' has unknown type '{jtype}'"):
        tc.load_urdf(xml)
    b = tc.ModelBuilder()
    b.add_link("a").add_link("b")
    with pytest.raises(tc.ModelError, match=rf"unknown joint type '{jtype}'"):
        b.add_joint("jx", jtype, "a", "b")


def test_error_unknown_root_link():
    with pytest.raises(tc.ModelError, match=r"unknown root_link 'no_such_link'"):
        tc.load_urdf(O.erd_path(O.ROBOTS["panda"][0]), root_link="no_such_link")


def test_error_malformed_xml():
    with pytest.raises(tc.ModelError, match="malformed"):
        tc.load_urdf('<robot name="x"><link name="a"></robot>')
    with pytest.raises(tc.ModelError, match="no <robot> element"):
        tc.load_urdf("<notarobot/>")


def test_error_missing_file(tmp_path):
    missing = str(tmp_path / "nope.urdf")
    with pytest.raises(FileNotFoundError, match="no such file"):
        tc.load_urdf(missing)


def test_error_builder_unknown_link_and_bad_axis():
    b = tc.ModelBuilder()
    b.add_link("a")
    b.add_joint("j", "revolute", "a", "ghost")
    with pytest.raises(tc.ModelError, match="unknown link 'ghost'"):
        b.build()
    with pytest.raises(tc.ModelError, match="zero or invalid axis"):
        tc.ModelBuilder().add_link("a").add_link("b").add_joint("j", "revolute", "a", "b", axis=(0, 0, 0))
    with pytest.raises(tc.ModelError, match="duplicate link"):
        tc.ModelBuilder().add_link("a").add_link("a")
