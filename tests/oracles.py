"""Shared helpers for the oracle tests: example-robot-data paths, Pinocchio state conversion."""
from __future__ import annotations

import os

import numpy as np
import torch

import torch_cmtm as tc


def erd_path(rel: str) -> str:
    import pinocchio  # noqa: F401  (cmeel prefix lives beside it)
    import site

    for sp in site.getsitepackages() + [site.getusersitepackages()]:
        p = os.path.join(sp, "cmeel.prefix", "share", "example-robot-data", "robots", rel)
        if os.path.exists(p):
            return p
    raise FileNotFoundError(rel)


ROBOTS = {
    "panda": ("panda_description/urdf/panda.urdf", False),
    "talos": ("talos_data/robots/talos_reduced.urdf", True),
    "g1": ("g1_description/urdf/g1_29dof_rev_1_0.urdf", True),
}


def load_pair(name: str):
    """(torch_cmtm model, pinocchio model) for one of ROBOTS."""
    import pinocchio as pin

    rel, fb = ROBOTS[name]
    path = erd_path(rel)
    m = tc.load_urdf(path, floating_base=fb)
    pm = pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer()) if fb else pin.buildModelFromUrdf(path)
    return m, pm


def to_pin(model: "tc.Model", pm, q, qd=None, qdd=None):
    """Map our (q, qd, qdd) (numpy, 1 state) to Pinocchio's by joint name (quaternions for free joints)."""
    import pinocchio as pin

    qp = pin.neutral(pm)
    vp = np.zeros(pm.nv)
    ap = np.zeros(pm.nv)
    for name in model.joint_names:
        s = model.q_slice(name)
        pname = name
        jid = pm.getJointId(pname)
        j = pm.joints[jid]
        iq, iv = j.idx_q, j.idx_v
        if model.joint_types[model.joint_names.index(name)] == "free":
            p, r = q[s][:3], q[s][3:]
            quat = tc.so3.rotvec_to_quat(torch.as_tensor(r)).numpy()  # w x y z
            qp[iq:iq + 3] = p
            qp[iq + 3:iq + 7] = [quat[1], quat[2], quat[3], quat[0]]
        else:
            qp[iq:iq + j.nq] = q[s]
        if qd is not None:
            vp[iv:iv + j.nv] = qd[s]
        if qdd is not None:
            ap[iv:iv + j.nv] = qdd[s]
    return qp, vp, ap


def v_perm(model: "tc.Model", pm) -> np.ndarray:
    """Index array P with ours[i] == pinocchio[P[i]] for velocity-space vectors."""
    P = []
    for name in model.joint_names:
        j = pm.joints[pm.getJointId(name)]
        P.extend(range(j.idx_v, j.idx_v + j.nv))
    return np.asarray(P)
