"""Forward dynamics against MuJoCo's ``mj_forward`` ``qacc``: every MJCF model gymnasium ships and random
MJCF trees (tests/mjcf_gen.py), with springs, dampers, friction loss, contacts, limits, equality
constraints and actuation disabled, armature, density, viscosity and gravity compensation zero (then
``mj_forward`` is rigid-body forward dynamics). External wrenches enter as MuJoCo's ``xfrc_applied``
(a world-frame force at a body's centre of mass) through :func:`torch_cmtm.contact_wrench`.
Relative tolerance 1e-11 of the largest |qacc|.
"""
from __future__ import annotations

import glob
import os

import numpy as np
import pytest
import torch

import torch_cmtm as tc
from torch_cmtm.loaders.mjcf import MujocoStateMap
from mjcf_gen import random_mjcf_tree

import mujoco
import gymnasium

ASSETS = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets")
GYM = sorted(glob.glob(os.path.join(ASSETS, "*.xml")))
TREES = [(s, 6 + s % 5, False) for s in range(300, 306)] + [(s, 5 + s % 4, True) for s in (310, 311, 312, 314, 315)]
DISABLE = ("mjDSBL_CONSTRAINT", "mjDSBL_SPRING", "mjDSBL_DAMPER", "mjDSBL_ACTUATION", "mjDSBL_CONTACT",
           "mjDSBL_FRICTIONLOSS", "mjDSBL_LIMIT", "mjDSBL_EQUALITY")


@pytest.fixture(autouse=True)
def _mujoco_log_elsewhere(tmp_path, monkeypatch):
    """MuJoCo appends its warnings (deprecated attributes of some gymnasium files) to MUJOCO_LOG.TXT in the
    working directory: keep it out of the checkout."""
    monkeypatch.chdir(tmp_path)


def rigid(mj):
    """The MjModel reduced to rigid-body dynamics (in place), constants recomputed."""
    for flag in DISABLE:
        mj.opt.disableflags |= int(getattr(mujoco.mjtDisableBit, flag))
    mj.dof_armature[:] = 0
    mj.opt.density = 0
    mj.opt.viscosity = 0
    mj.body_gravcomp[:] = 0
    mujoco.mj_setConst(mj, mujoco.MjData(mj))  # armature is cached in dof_M0
    return mj


def random_state(model, n, seed, scale=0.6):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, model.nq, generator=g, dtype=torch.float64) * scale
    qd = torch.randn(n, model.nv, generator=g, dtype=torch.float64)
    tau = torch.randn(n, model.nv, generator=g, dtype=torch.float64)
    return q, qd, tau


def mj_qacc(mj, sm, q, qd, tau, xfrc=None):
    """MuJoCo's qacc of our states, converted back to our qdd."""
    qpos, qvel, _ = sm.mujoco_state(q, qd)
    qf = sm.qfrc(q, tau)
    d = mujoco.MjData(mj)
    out = np.zeros((q.shape[0], mj.nv))
    for i in range(q.shape[0]):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = qpos[i].numpy(), qvel[i].numpy(), qf[i].numpy()
        d.xfrc_applied[:] = 0 if xfrc is None else xfrc[i]
        mujoco.mj_forward(mj, d)
        out[i] = d.qacc
    return sm.velocities(qpos, qvel, torch.as_tensor(out))[2]


def check(ours, ref, tol=1e-11):
    err = float((ours - ref).abs().max())
    scale = float(ref.abs().max())
    assert err <= tol * scale, f"max |qdd - qacc| = {err:.3e}, scale {scale:.3e}"


@pytest.mark.parametrize("path", GYM, ids=[os.path.basename(p) for p in GYM])
def test_gymnasium_models(path):
    mj = rigid(mujoco.MjModel.from_xml_path(path))
    model = tc.load_mjcf(path)
    sm = MujocoStateMap(model, mj)
    q, qd, tau = random_state(model, 8, 7)
    check(tc.forward_dynamics(model, q, qd, tau), mj_qacc(mj, sm, q, qd, tau))


@pytest.mark.parametrize("seed,n,floating", TREES)
def test_random_trees_with_applied_forces(seed, n, floating):
    xml = random_mjcf_tree(seed, n, floating=floating)
    mj = rigid(mujoco.MjModel.from_xml_string(xml))
    model = tc.load_mjcf(xml)
    sm = MujocoStateMap(model, mj)
    q, qd, tau = random_state(model, 6, seed)
    check(tc.forward_dynamics(model, q, qd, tau), mj_qacc(mj, sm, q, qd, tau))
    # a world-frame force at the centre of mass of one body: MuJoCo's xfrc_applied, our contact_wrench
    rng = np.random.default_rng(seed)
    body = int(rng.integers(1, mj.nbody))
    name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, body)
    force = rng.normal(size=(q.shape[0], 3)) * 20
    xfrc = np.zeros((q.shape[0], mj.nbody, 6))
    xfrc[:, body, :3] = force
    d = mujoco.MjData(mj)
    qpos = sm.mujoco_state(q)[0]
    com = []
    for i in range(q.shape[0]):
        d.qpos[:] = qpos[i].numpy()
        mujoco.mj_kinematics(mj, d)
        com.append(d.xipos[body].copy())
    fe = tc.contact_wrench(model, q, name, torch.as_tensor(force), point_world=torch.as_tensor(np.stack(com)))
    check(tc.forward_dynamics(model, q, qd, tau, f_ext=fe), mj_qacc(mj, sm, q, qd, tau, xfrc))


def test_redundant_joint_is_reported():
    """Tree 313 has a hinge followed by a ball joint at the same point (one body, as MuJoCo allows): the
    hinge adds no motion the ball lacks, so M is singular (MuJoCo warns "Inertia matrix is too close to
    singular ... at DOF 12"); we raise naming the hinge."""
    model = tc.load_mjcf(random_mjcf_tree(313, 6, floating=True))
    q, qd, tau = random_state(model, 2, 313)
    with pytest.raises(ValueError, match=r"singular: the articulated inertia along joint 'j6_0' \(moving 'b6'"):
        tc.forward_dynamics(model, q, qd, tau)
