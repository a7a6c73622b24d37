"""MJCF loader against MuJoCo (mj_kinematics, mj_objectVelocity/Acceleration, mj_inverse) and Pinocchio.

Oracles: MuJoCo's own compiled model and its recursions; Pinocchio's ``buildModelFromMJCF`` + ``rnea``
for the spherical arm of the seed paper (section 3.1). float64, tolerances relative to max(1, scale) set
from the measured errors (TOL_* below).
"""
from __future__ import annotations

import os

import mujoco
import numpy as np
import pinocchio as pin
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm.loaders.mjcf import MujocoStateMap, load_mjcf
from torch_cmtm.model import ModelError

from mjcf_gen import random_mjcf_tree
from oracles import assert_rel, mj_inverse

torch.set_num_threads(1)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARM = os.path.join(ROOT, "models", "spherical_arm.xml")
N_STATES = 20
# relative to max(1, scale), ~100x above the worst errors measured with `pytest tests/test_mjcf.py
# --oracle-errors`: torques against mj_inverse / pin.rnea 2.5e-15, poses 1.4e-15, twists and accelerations
# 2.7e-15, state-map round trips and batched vs one-by-one FK 7.6e-16
TOL_TAU = 3e-13
TOL_POSE = 2e-13
TOL_VEL = 3e-13
TOL_MAP = 1e-13
# (seed, n_bodies, floating, joint_types)
TREES = [(s, 6 + s % 7, False, ("ball", "hinge", "slide")) for s in range(8)] + \
        [(100 + s, 5 + s % 6, True, ("ball", "hinge", "slide")) for s in range(6)] + \
        [(200, 9, False, ("hinge",)), (201, 9, True, ("ball",)), (202, 7, True, ("slide", "hinge"))]


def _mj(xml_or_path):
    """Compiled MuJoCo model with constraints disabled, checked to be pure rigid-body dynamics."""
    m = mujoco.MjModel.from_xml_path(xml_or_path) if not xml_or_path.lstrip().startswith("<") \
        else mujoco.MjModel.from_xml_string(xml_or_path)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    for name in ("dof_armature", "dof_damping", "dof_frictionloss", "jnt_stiffness"):
        assert np.all(getattr(m, name) == 0), name
    assert m.nu == 0 and m.neq == 0 and m.ntendon == 0
    return m


def _states(model, n, seed):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, model.nq, generator=g, dtype=torch.float64)
    for name, t in zip(model.joint_names, model.joint_types):
        if t in ("spherical", "free"):  # rotation vectors up to and beyond pi
            s = model.q_slice(name)
            r = q[:, s][:, -3:]
            q[:, s.stop - 3:s.stop] = r * 1.5
    qd = torch.randn(n, model.nv, generator=g, dtype=torch.float64) * 2
    qdd = torch.randn(n, model.nv, generator=g, dtype=torch.float64) * 3
    return q, qd, qdd


def _body_name(mj, i):
    return "world" if i == 0 else (mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}")


def _check_tau(tau, ref, what):
    """``max |tau - tau_ref| <= TOL_TAU * max(1, max |tau_ref|)``."""
    assert_rel(tau, ref, TOL_TAU, what, floor=1.0)


# ---------------------------------------------------------------------------------------------- generator
def test_generator_covers_the_features():
    """The random trees really contain what the loader must handle (else the oracle tests prove less)."""
    feats = dict(multi=0, welded=0, anchor=0, ref=0, ball=0, hinge=0, slide=0, free=0, site=0, branch=0)
    for seed, n, fl, jt in TREES:
        mj = mujoco.MjModel.from_xml_string(random_mjcf_tree(seed, n, jt, floating=fl))
        num = mj.body_jntnum[1:]
        feats["multi"] += int(np.sum(num > 1))
        feats["welded"] += int(np.sum(num == 0))
        feats["anchor"] += int(np.sum(np.abs(mj.jnt_pos).sum(1) > 0))
        feats["ref"] += int(np.sum(mj.qpos0[mj.jnt_qposadr[mj.jnt_type >= 2]] != 0))
        for k, t in (("free", 0), ("ball", 1), ("slide", 2), ("hinge", 3)):
            feats[k] += int(np.sum(mj.jnt_type == t))
        feats["site"] += mj.nsite
        feats["branch"] += int(len(set(mj.body_parentid[1:])) < mj.nbody - 1)
        assert np.linalg.norm(mj.opt.gravity) > 1.0
    assert all(v > 0 for v in feats.values()), feats
    assert random_mjcf_tree(3, 5) == random_mjcf_tree(3, 5)  # deterministic in the seed


# ---------------------------------------------------------------------------------------------- random trees
@pytest.mark.parametrize("seed,n,floating,jt", TREES)
def test_inverse_dynamics_random_trees(seed, n, floating, jt):
    xml = random_mjcf_tree(seed, n, jt, floating=floating)
    mj = _mj(xml)
    model = load_mjcf(xml)
    # quaternions (ball, free) have one coordinate more in MuJoCo than our rotation vectors
    assert model.nv == mj.nv and model.nq == mj.nq - int(np.sum(mj.jnt_type <= 1))
    assert np.allclose(model.gravity.numpy(), mj.opt.gravity)
    sm = MujocoStateMap(model, mj)
    q, qd, qdd = _states(model, N_STATES, seed)
    _check_tau(tc.inverse_dynamics(model, q, qd, qdd), mj_inverse(mj, sm, q, qd, qdd), "random tree tau vs mj_inverse")
    # another gravity, passed per call to us and set in MuJoCo
    g = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    _check_tau(tc.inverse_dynamics(model, q, qd, qdd, gravity=g), mj_inverse(mj, sm, q, qd, qdd, g.numpy()),
               "random tree tau vs mj_inverse")


@pytest.mark.parametrize("seed,n,floating,jt", TREES[::2])
def test_kinematics_random_trees(seed, n, floating, jt):
    """Body and site poses (xpos/xmat), body twists (mj_objectVelocity, local, on mjOBJ_XBODY: the body
    frame; mjOBJ_BODY would be the inertial frame) and accelerations (mj_objectAcceleration after
    mj_rnePostConstraint, zero gravity) for every MJCF body."""
    xml = random_mjcf_tree(seed, n, jt, floating=floating)
    mj = _mj(xml)
    mj.opt.gravity[:] = 0
    model = load_mjcf(xml)
    sm = MujocoStateMap(model, mj)
    q, qd, qdd = _states(model, 6, seed + 1)
    fk = tc.forward_kinematics(model, q, qd, qdd)  # batched (6 states)
    qpos, qvel, qacc = (x.numpy() for x in sm.mujoco_state(q, qd, qdd))
    d = mujoco.MjData(mj)
    res = np.zeros(6)
    bodies = [model.link(_body_name(mj, i)) for i in range(mj.nbody)]
    sites = [model.link(mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_SITE, s)) for s in range(mj.nsite)]
    ref = {k: [] for k in ("p", "R", "v", "w", "a", "dw", "site_p", "site_R")}
    for k in range(q.shape[0]):
        d.qpos[:], d.qvel[:] = qpos[k], qvel[k]
        mujoco.mj_forward(mj, d)
        d.qacc[:] = qacc[k]
        mujoco.mj_rnePostConstraint(mj, d)
        ref["p"].append(d.xpos.copy())
        ref["R"].append(d.xmat.reshape(-1, 3, 3).copy())
        ref["site_p"].append(d.site_xpos.copy())
        ref["site_R"].append(d.site_xmat.reshape(-1, 3, 3).copy())
        vel, acc = [], []
        for i in range(mj.nbody):
            mujoco.mj_objectVelocity(mj, d, mujoco.mjtObj.mjOBJ_XBODY, i, res, 1)
            vel.append(res.copy())
            mujoco.mj_objectAcceleration(mj, d, mujoco.mjtObj.mjOBJ_XBODY, i, res, 1)
            acc.append(res.copy())
        vel, acc = np.array(vel), np.array(acc)
        ref["v"].append(vel[:, 3:]); ref["w"].append(vel[:, :3])
        ref["a"].append(acc[:, 3:]); ref["dw"].append(acc[:, :3])
    ref = {k: np.array(v) for k, v in ref.items()}
    assert_rel(fk.p[:, bodies], ref["p"], TOL_POSE, "body positions vs xpos", floor=1.0)
    assert_rel(fk.R[:, bodies], ref["R"], TOL_POSE, "body rotations vs xmat", floor=1.0)
    assert_rel(fk.v[:, bodies], ref["v"], TOL_VEL, "body linear velocity vs mj_objectVelocity", floor=1.0)
    assert_rel(fk.w[:, bodies], ref["w"], TOL_VEL, "body angular velocity vs mj_objectVelocity", floor=1.0)
    # MuJoCo gives the classical acceleration R^T p_ddot = dv + w x v
    cls = fk.dv[:, bodies] + torch.cross(fk.w[:, bodies], fk.v[:, bodies], dim=-1)
    assert_rel(cls, ref["a"], TOL_VEL, "body linear acceleration vs mj_objectAcceleration", floor=1.0)
    assert_rel(fk.dw[:, bodies], ref["dw"], TOL_VEL, "body angular acceleration vs mj_objectAcceleration",
               floor=1.0)
    assert_rel(fk.p[:, sites], ref["site_p"], TOL_POSE, "site positions vs site_xpos", floor=1.0)
    assert_rel(fk.R[:, sites], ref["site_R"], TOL_POSE, "site rotations vs site_xmat", floor=1.0)


@pytest.mark.parametrize("backend", ["torch", "auto"])
@pytest.mark.parametrize("seed,n,floating,jt", TREES[1::3])
def test_batched_fk_equals_one_by_one(seed, n, floating, jt, backend):
    """Batched forward kinematics on MJCF models ((B,) and (B, T) batches, both backends) equals one call
    per state (it once failed in the pure-torch path: link offsets did not broadcast over the batch)."""
    model = load_mjcf(random_mjcf_tree(seed, n, jt, floating=floating))
    q, qd, qdd = _states(model, 6, seed + 2)
    with tc.use_backend(backend):
        fk = tc.forward_kinematics(model, q, qd, qdd)
        fk2 = tc.forward_kinematics(model, q.reshape(2, 3, -1), qd.reshape(2, 3, -1), qdd.reshape(2, 3, -1))
        per = [tc.forward_kinematics(model, q[k], qd[k], qdd[k]) for k in range(6)]
    L = len(model.link_names)
    for name, a, b in zip(("R", "p", "v", "w", "dv", "dw"), fk, fk2):
        one = torch.stack([getattr(f, name) for f in per])
        assert a.shape == one.shape and one.shape[:2] == (6, L)
        assert b.shape == (2, 3) + one.shape[1:]
        assert_rel(a, one, TOL_MAP, f"batched FK vs one by one [{backend}]", floor=1.0)
        assert_rel(b.reshape(one.shape), one, TOL_MAP, f"(B, T) FK vs one by one [{backend}]", floor=1.0)


def test_state_map_round_trip_and_float32(gen):
    xml = random_mjcf_tree(101, 7, floating=True)
    model, mj = load_mjcf(xml), _mj(xml)
    sm = MujocoStateMap(model, mj)
    q, qd, qdd = _states(model, 5, 7)
    for name, t in zip(model.joint_names, model.joint_types):  # angles < pi: the map is one-to-one
        if t in ("spherical", "free"):
            s = model.q_slice(name)
            r = q[:, s.stop - 3:s.stop]
            q[:, s.stop - 3:s.stop] = r / torch.clamp(r.norm(dim=-1, keepdim=True) / 3.0, min=1.0)
    qpos, qvel, qacc = sm.mujoco_state(q, qd, qdd)
    q2, qd2, qdd2 = sm.velocities(qpos, qvel, qacc)
    for a, b in ((q, q2), (qd, qd2), (qdd, qdd2)):
        assert_rel(b, a, TOL_MAP, "state map round trip", floor=1.0)
    tau = torch.randn(5, model.nv, generator=gen, dtype=torch.float64)
    assert_rel(sm.tau(qpos, sm.qfrc(q, tau)), tau, TOL_MAP, "state map round trip", floor=1.0)
    # float32 model and inputs against MuJoCo (float64)
    m32 = load_mjcf(xml, dtype=torch.float32)
    assert m32.dtype == torch.float32
    ref = mj_inverse(mj, sm, q, qd, qdd)
    tau32 = tc.inverse_dynamics(m32, q.float(), qd.float(), qdd.float())
    assert tau32.dtype == torch.float32
    assert float((tau32.double() - ref).abs().max()) < 1e-4 * max(1.0, float(ref.abs().max()))
    with pytest.raises(ValueError, match="qpos must have last dimension"):
        sm.q(torch.zeros(3))


# ---------------------------------------------------------------------------------------------- the paper's arm
def test_spherical_arm_structure():
    model = load_mjcf(ARM)
    assert (model.nq, model.nv) == (15, 15)
    assert model.joint_names == [f"joint{i}" for i in range(1, 6)]
    assert model.joint_types == ["spherical"] * 5
    for i in range(1, 6):
        assert f"link{i}" in model.link_names
    assert "ee" in model.link_names
    assert torch.all(model.gravity == 0)
    # Eq. (16) from the paper's numbers: m = 3, c = (0, 0, 0.1), I_c = diag(11.2, 11.2, 2.4)e-3
    M = tc.spatial.inertia_matrix(torch.tensor(3.0, dtype=torch.float64),
                                  torch.tensor([0, 0, 0.1], dtype=torch.float64),
                                  torch.diag(torch.tensor([11.2e-3, 11.2e-3, 2.4e-3], dtype=torch.float64)))
    for i in range(1, 6):
        torch.testing.assert_close(model.M[model.link_body[model.link(f"link{i}")]], M, atol=1e-15, rtol=0)
    fk = tc.forward_kinematics(model, torch.zeros(15, dtype=torch.float64))
    for i in range(1, 6):  # joint i at 0.2 (i - 1) m along z, the tip at 1.0 m
        torch.testing.assert_close(fk.p[model.link(f"link{i}")],
                                   torch.tensor([0, 0, 0.2 * (i - 1)], dtype=torch.float64), atol=1e-15, rtol=0)
    torch.testing.assert_close(fk.p[model.link("ee")], torch.tensor([0, 0, 1.0], dtype=torch.float64),
                               atol=1e-15, rtol=0)


def test_spherical_arm_vs_mujoco():
    model, mj = load_mjcf(ARM), _mj(ARM)
    sm = MujocoStateMap(model, mj)
    q, qd, qdd = _states(model, 50, 3)
    _check_tau(tc.inverse_dynamics(model, q, qd, qdd), mj_inverse(mj, sm, q, qd, qdd), "arm tau vs mj_inverse")
    g = torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64)
    _check_tau(tc.inverse_dynamics(model, q, qd, qdd, gravity=g), mj_inverse(mj, sm, q, qd, qdd, g.numpy()),
               "arm tau vs mj_inverse")


def test_spherical_arm_vs_pinocchio():
    model = load_mjcf(ARM)
    pm = pin.buildModelFromMJCF(ARM)
    pd = pm.createData()
    assert (pm.nq, pm.nv) == (20, 15)
    q, qd, qdd = _states(model, 30, 5)
    ee = pm.getFrameId("ee")
    for g in (np.zeros(3), np.array([0.3, -1.0, -9.81])):
        pm.gravity.linear = g
        tau = tc.inverse_dynamics(model, q, qd, qdd, gravity=torch.as_tensor(g))
        fk = tc.forward_kinematics(model, q)
        ref = np.zeros((q.shape[0], 15))
        for k in range(q.shape[0]):
            qp, vp, ap = np.zeros(20), np.zeros(15), np.zeros(15)
            for name in model.joint_names:
                j = pm.joints[pm.getJointId(name)]
                s = model.q_slice(name)
                wxyz = tc.so3.rotvec_to_quat(q[k, s]).numpy()
                qp[j.idx_q:j.idx_q + 4] = [wxyz[1], wxyz[2], wxyz[3], wxyz[0]]  # Pinocchio: x y z w
                vp[j.idx_v:j.idx_v + 3] = qd[k, s].numpy()
                ap[j.idx_v:j.idx_v + 3] = qdd[k, s].numpy()
            t = pin.rnea(pm, pd, qp, vp, ap)
            for name in model.joint_names:
                j = pm.joints[pm.getJointId(name)]
                ref[k, model.q_slice(name)] = t[j.idx_v:j.idx_v + 3]
            pin.framesForwardKinematics(pm, pd, qp)
            assert_rel(fk.p[k, model.link("ee")], pd.oMf[ee].translation, TOL_POSE, "arm ee position vs Pinocchio",
                       floor=1.0)
            assert_rel(fk.R[k, model.link("ee")], pd.oMf[ee].rotation, TOL_POSE, "arm ee rotation vs Pinocchio",
                       floor=1.0)
        _check_tau(tau, torch.as_tensor(ref), "arm tau vs pin.rnea")


# ---------------------------------------------------------------------------------------------- details
def test_limits_ref_sites_gravity_flag():
    xml = """<mujoco model="small"><compiler angle="radian"/>
      <option gravity="0 0 -5"><flag gravity="disable"/></option>
      <worldbody><body name="a" pos="0 0 1">
        <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
        <joint name="h" type="hinge" axis="0 1 0" range="-1 2" limited="true" ref="0.5" actuatorfrcrange="-7 3"/>
        <site name="a"/>
        <body><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/><joint type="slide"/></body>
      </body></worldbody></mujoco>"""
    model = load_mjcf(xml)
    assert torch.all(model.gravity == 0)  # <flag gravity="disable"/>
    s = model.q_slice("h")
    assert model.lower[s].item() == pytest.approx(-1.5) and model.upper[s].item() == pytest.approx(1.5)
    assert model.effort_limit[s].item() == 7.0
    assert "site:a" in model.link_names and "body2" in model.link_names and "joint1" in model.joint_names
    assert "site:a" not in load_mjcf(xml, sites=False).link_names


def test_errors():
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_mjcf("/nonexistent/robot.xml")
    with pytest.raises(ModelError, match="XML parse error"):
        load_mjcf("<mujoco><worldbody><body></worldbody></mujoco>")
    with pytest.raises(ModelError, match="free joint can only be used on top level"):
        load_mjcf("""<mujoco><worldbody><body><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
            <joint type="hinge"/><body><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/><freejoint/>
            </body></body></worldbody></mujoco>""")
    with pytest.raises(ModelError, match="mass and inertia of moving bodies"):
        load_mjcf("<mujoco><worldbody><body><joint type='hinge'/></body></worldbody></mujoco>")
    with pytest.raises(TypeError, match="expected a path, MJCF XML text or mujoco.MjModel"):
        load_mjcf(42)
    arm = load_mjcf(ARM)
    with pytest.raises(ModelError, match="is not a joint of model"):
        MujocoStateMap(arm, _mj(random_mjcf_tree(0, 4)))
