"""Shared helpers of the benchmarks: best-of-N timing, random states, Pinocchio models and state mapping.

Run the scripts from the repository root (``python benchmarks/bench_inverse_dynamics.py``); they put the
checkout on ``sys.path`` themselves.
"""
from __future__ import annotations

import os
import site
import sys
import time
from typing import Callable, Tuple

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import torch_cmtm as tc  # noqa: E402

ROBOTS = {
    "panda": ("panda_description/urdf/panda.urdf", False),
    "talos": ("talos_data/robots/talos_reduced.urdf", True),
    "g1": ("g1_description/urdf/g1_29dof_rev_1_0.urdf", True),
}


def best_of(fn: Callable[[], object], repeat: int = 5, number: int = 1) -> float:
    """Best (minimum) over ``repeat`` runs of the mean time of ``number`` calls of ``fn``, in seconds.
    One untimed warm-up call first."""
    fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def erd_path(rel: str) -> str:
    """Path of an example-robot-data file (installed beside Pinocchio under cmeel.prefix)."""
    for sp in site.getsitepackages() + [site.getusersitepackages()]:
        p = os.path.join(sp, "cmeel.prefix", "share", "example-robot-data", "robots", rel)
        if os.path.exists(p):
            return p
    raise FileNotFoundError(f"example-robot-data file {rel!r} not found (pip install example-robot-data)")


def load_pair(name: str):
    """(torch_cmtm model, pinocchio model) of one of ROBOTS, floating base where the robot has one."""
    import pinocchio as pin

    rel, fb = ROBOTS[name]
    path = erd_path(rel)
    m = tc.load_urdf(path, floating_base=fb)
    pm = pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer()) if fb else pin.buildModelFromUrdf(path)
    return m, pm


def random_states(model: "tc.Model", n: int, seed: int = 0, dtype=torch.float64) -> Tuple[torch.Tensor, ...]:
    """``n`` random (q, qd, qdd): joints uniform in [-pi, pi] clipped to finite limits, free joints with
    a position in [-1, 1]^3 and a rotation vector of angle < pi, Gaussian velocities and accelerations."""
    rng = np.random.default_rng(seed)
    q = np.zeros((n, model.nq))
    lo, hi = model.lower.double().numpy(), model.upper.double().numpy()
    for name, jt in zip(model.joint_names, model.joint_types):
        s = model.q_slice(name)
        if jt in ("free", "spherical"):
            k = s.start + (3 if jt == "free" else 0)
            if jt == "free":
                q[:, s.start:k] = rng.uniform(-1, 1, (n, 3))
            ax = rng.standard_normal((n, 3))
            q[:, k:s.stop] = ax / np.linalg.norm(ax, axis=1, keepdims=True) * rng.uniform(0, np.pi - 1e-3, (n, 1))
        else:
            q[:, s.start] = rng.uniform(max(lo[s.start], -np.pi), min(hi[s.start], np.pi), n)
    qd, qdd = rng.standard_normal((n, model.nv)), rng.standard_normal((n, model.nv))
    return tuple(torch.as_tensor(x, dtype=dtype) for x in (q, qd, qdd))


def to_pinocchio(model: "tc.Model", pm, q, qd, qdd):
    """Our states (torch, (n, nq)/(n, nv)) as Pinocchio arrays (n, pm.nq)/(n, pm.nv), mapped by joint name
    (quaternions x y z w for free/spherical joints, (cos, sin) for unbounded revolute joints)."""
    import pinocchio as pin

    q, qd, qdd = (x.detach().double().cpu().numpy() for x in (q, qd, qdd))
    n = q.shape[0]
    qp = np.tile(pin.neutral(pm), (n, 1))
    vp, ap = np.zeros((n, pm.nv)), np.zeros((n, pm.nv))
    for name, jt in zip(model.joint_names, model.joint_types):
        s = model.q_slice(name)
        j = pm.joints[pm.getJointId(name)]
        iq, iv = j.idx_q, j.idx_v
        if jt in ("free", "spherical"):
            k = 3 if jt == "free" else 0
            qp[:, iq:iq + k] = q[:, s.start:s.start + k]
            wxyz = tc.so3.rotvec_to_quat(torch.as_tensor(q[:, s.start + k:s.stop])).numpy()
            qp[:, iq + k:iq + k + 4] = wxyz[:, [1, 2, 3, 0]]
        elif j.nq == 2:
            qp[:, iq], qp[:, iq + 1] = np.cos(q[:, s.start]), np.sin(q[:, s.start])
        else:
            qp[:, iq:iq + j.nq] = q[:, s]
        vp[:, iv:iv + j.nv] = qd[:, s]
        ap[:, iv:iv + j.nv] = qdd[:, s]
    return qp, vp, ap


def v_perm(model: "tc.Model", pm) -> np.ndarray:
    """Index array P with ours[i] == pinocchio[P[i]] for velocity-space vectors."""
    P = []
    for name in model.joint_names:
        j = pm.joints[pm.getJointId(name)]
        P.extend(range(j.idx_v, j.idx_v + j.nv))
    return np.asarray(P)


def backend_name(like: torch.Tensor = None) -> str:
    """Which implementation torch_cmtm runs: whether the C++ extension loaded (``_cpp.available()``)
    and, when the dispatcher can say so, which path inputs like ``like`` take."""
    from torch_cmtm import _cpp, backend

    if _cpp.available():
        s = "C++ extension loaded (torch_cmtm._C)"
    else:
        why = _cpp.load_error()
        s = "C++ extension not available" + (f" ({type(why).__name__}: {why})" if why is not None else " (forced off)")
    if hasattr(backend, "get_backend"):
        s += f"; set_backend({backend.get_backend()!r})"
    uses = getattr(backend, "uses_cpp", None)
    if like is not None and uses is not None:
        try:
            s += "; dispatch for these inputs: " + ("C++" if uses(like) else "pure torch")
        except Exception:  # noqa: BLE001 - the dispatcher's signature may change
            pass
    return s
