"""MJCF loader: compiled by MuJoCo itself, then built by :class:`~torch_cmtm.model.ModelBuilder`.

Whatever ``mujoco.MjModel.from_xml_path`` / ``from_xml_string`` accepts (includes, defaults, euler angles,
``axisangle``, inertia inferred from geoms, ...) loads the same here, because only the *compiled* arrays
are read: ``body_parentid``, ``body_pos``/``body_quat``, ``body_ipos``/``body_iquat``/``body_mass``/
``body_inertia``, ``jnt_type``/``jnt_bodyid``/``jnt_pos``/``jnt_axis``/``jnt_range``, ``opt.gravity``.

How a MuJoCo body becomes links and joints (Eq. 22's ``A(p0, R0) exp(K q)`` per joint):

- MuJoCo places body ``b`` at ``T_parent T(body_pos, body_quat) J_1(q_1) ... J_k(q_k)`` where each joint
  of the body acts in order in the body-local frame, ``J_i = Trans(a_i) Rot_i(q_i) Trans(-a_i)`` with the
  anchor ``a_i = jnt_pos`` (a slide joint is a pure translation along its axis, where the anchor cancels).
  This is a chain of joints ``T(body_pos, body_quat) Trans(a_1)``, ``Trans(a_2 - a_1)``, ...,
  ``Trans(a_k - a_{k-1})`` through hidden massless links, then a fixed joint ``Trans(-a_k)`` to the
  body's own link (omitted when ``a_k = 0``). The builder merges the fixed joint, so every MJCF body is
  a link whose frame is exactly MuJoCo's ``xpos``/``xmat``.
- A body with no joint is welded: a fixed joint (merged into its parent's body).
- A free joint (MuJoCo allows it only on a top-level body) is a joint from the ``"world"`` link (the
  world body, id 0, is the root link) with identity origin: MuJoCo's qpos is the body's world pose.
- Joint types: hinge -> revolute, slide -> prismatic, ball -> spherical, free -> free.
- Inertia (Eq. 16): mass ``body_mass``, CoM ``body_ipos``, ``I_c = R(iquat) diag(body_inertia) R^T``
  in the body frame.
- Named sites become links too (massless frames fixed to their body at ``site_pos``/``site_quat``),
  named as the site, or ``"site:<name>"`` when a body has the same name. Unnamed bodies are called
  ``"body<id>"``, unnamed joints ``"joint<id>"``.

Coordinates follow the conventions page (docs/conventions.md), so a MuJoCo state must be converted (:class:`MujocoStateMap`): ball qpos is
a quaternion (w, x, y, z), ours a rotation vector (qvel = local angular velocity in both); hinge/slide
``q = qpos - qpos0`` (``qpos0`` is the joint's ``ref``); free qpos ``[p, quat]`` vs ours
``[p, rotation vector]``, qvel ``[R v_body, w_body]`` vs ``[v_body, w_body]``, qacc
``[R (dv_body + w x v_body), dw_body]``, generalised force ``[world force, body moment]`` vs our body wrench.

Ignored (not part of rigid-body inverse dynamics, Eq. 36): armature, damping, stiffness, spring
reference, friction loss, contacts and all constraints (equality, joint/tendon limits as constraints),
tendons, actuators. Joint ranges are kept as ``model.lower/upper`` (shifted by ``ref``) for hinge and
slide joints; a ball joint's cone limit has no per-coordinate form and is dropped. ``actuatorfrcrange``
becomes the effort limit. Mocap bodies are treated as welded at their ``body_pos``.
"""
from __future__ import annotations

import os
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from .. import so3
from ..model import Model, ModelBuilder, ModelError

__all__ = ["load_mjcf", "MujocoStateMap", "compile_mjcf"]

def _mujoco():
    try:
        import mujoco
    except ImportError as e:  # pragma: no cover - mujoco is a test dependency here
        raise ImportError("load_mjcf needs the `mujoco` package (pip install mujoco)") from e
    return mujoco


def _joint_types(mujoco) -> Dict[int, str]:
    J = mujoco.mjtJoint
    return {int(J.mjJNT_FREE): "free", int(J.mjJNT_BALL): "spherical", int(J.mjJNT_SLIDE): "prismatic",
            int(J.mjJNT_HINGE): "revolute"}


def compile_mjcf(path_or_xml):
    """``mujoco.MjModel`` from a path, an XML string (or bytes) or an ``MjModel`` (returned as is).

    Raises FileNotFoundError for a missing path and :class:`ModelError` when MuJoCo refuses the model.
    """
    mujoco = _mujoco()
    if isinstance(path_or_xml, mujoco.MjModel):
        return path_or_xml
    if isinstance(path_or_xml, (bytes, bytearray)):  # the document (MuJoCo reads UTF-8)
        try:
            path_or_xml = bytes(path_or_xml).decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise ModelError(f"load_mjcf: the MJCF bytes are not UTF-8: {e}") from None
        if not path_or_xml.lstrip().startswith("<"):
            raise ModelError("load_mjcf: the MJCF bytes are not an XML document")
    if not isinstance(path_or_xml, (str, os.PathLike)):
        raise TypeError(f"load_mjcf: expected a path, MJCF XML text or mujoco.MjModel (or the XML as bytes), got "
                        f"{type(path_or_xml).__name__}")
    s = os.fspath(path_or_xml)
    is_xml = s.lstrip().startswith("<")
    if not is_xml and not os.path.exists(s):
        raise FileNotFoundError(f"load_mjcf: no such file {s!r} (pass a path or the XML text)")
    try:
        return mujoco.MjModel.from_xml_string(s) if is_xml else mujoco.MjModel.from_xml_path(s)
    except ValueError as e:
        src = "the MJCF string" if is_xml else repr(s)
        raise ModelError(f"load_mjcf: MuJoCo could not compile {src}: {e}") from e


def _quat_np(qt) -> np.ndarray:
    return so3.quat_to_matrix(torch.as_tensor(np.asarray(qt, dtype=np.float64))).numpy()


def _names(mujoco, mj) -> Tuple[List[str], List[str], List[Optional[str]]]:
    """Link names of bodies, moving-joint names and site link names (None: unnamed site, skipped)."""
    def name(obj, i):
        n = mujoco.mj_id2name(mj, obj, i)
        return n if n else None

    bodies = []
    for i in range(mj.nbody):
        n = "world" if i == 0 else name(mujoco.mjtObj.mjOBJ_BODY, i)
        bodies.append(n if n is not None else f"body{i}")
    if len(set(bodies)) != len(bodies):
        dup = sorted({b for b in bodies if bodies.count(b) > 1})
        raise ModelError(f"load_mjcf: body names clash with the generated ones: {dup} "
                         "(rename the bodies; unnamed bodies are called 'body<id>', body 0 is 'world')")
    joints = []
    for j in range(mj.njnt):
        n = name(mujoco.mjtObj.mjOBJ_JOINT, j)
        joints.append(n if n is not None else f"joint{j}")
    if len(set(joints)) != len(joints):
        dup = sorted({b for b in joints if joints.count(b) > 1})
        raise ModelError(f"load_mjcf: joint names clash with the generated ones: {dup} "
                         "(unnamed joints are called 'joint<id>')")
    body_set = set(bodies)
    sites = []
    for s in range(mj.nsite):
        n = name(mujoco.mjtObj.mjOBJ_SITE, s)
        sites.append(None if n is None else (f"site:{n}" if n in body_set else n))
    return bodies, joints, sites


def _fresh(base: str, used: set) -> str:
    n, k = base, 1
    while n in used:
        n, k = f"{base}_{k}", k + 1
    used.add(n)
    return n


def _gravity(mujoco, mj) -> Tuple[float, float, float]:
    if mj.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY):
        return (0.0, 0.0, 0.0)
    return tuple(float(g) for g in mj.opt.gravity)


def load_mjcf(path_or_xml, dtype: torch.dtype = torch.float64, sites: bool = True) -> Model:
    """A :class:`Model` from MJCF (a path, the XML text as str or bytes, or a compiled ``mujoco.MjModel``).

    The world body is the root link ``"world"``; each MJCF body is a link (``model.link_names``) whose
    frame is MuJoCo's ``xpos``/``xmat``; joints keep their MJCF names (see the module docstring for
    the mapping, the state conventions and what is ignored). ``sites=True`` adds named sites as links.
    Gravity comes from ``<option gravity>`` (zero when ``<flag gravity="disable"/>``).

    Raises FileNotFoundError (missing path), :class:`ModelError` (XML or compile error reported by
    MuJoCo, name clashes, unsupported joints).
    """
    mj = compile_mjcf(path_or_xml)
    try:
        return _build(mj, dtype, sites)
    except ModelError as e:
        src = "the MJCF string" if isinstance(path_or_xml, str) and path_or_xml.lstrip().startswith("<") else (
            "the MjModel" if not isinstance(path_or_xml, (str, os.PathLike)) else repr(os.fspath(path_or_xml)))
        msg = str(e)
        raise ModelError(msg if msg.startswith("load_mjcf") else f"load_mjcf: {src}: {msg}") from None


def _build(mj, dtype, sites) -> Model:
    mujoco = _mujoco()
    types = _joint_types(mujoco)
    bnames, jnames, snames = _names(mujoco, mj)
    model_name = bytes(mj.names).split(b"\0", 1)[0].decode() or "mjcf"  # the model name is names[0]
    b = ModelBuilder(gravity=_gravity(mujoco, mj), name=model_name)
    used_links = set(bnames) | {s for s in snames if s is not None}
    used_joints = set(jnames)
    for i in range(mj.nbody):
        Ri = _quat_np(mj.body_iquat[i])
        Ic = Ri @ np.diag(np.asarray(mj.body_inertia[i], dtype=np.float64)) @ Ri.T
        b.add_link(bnames[i], mass=float(mj.body_mass[i]), com=np.asarray(mj.body_ipos[i], dtype=np.float64),
                   inertia=Ic)
    for i in range(1, mj.nbody):
        parent, child = bnames[int(mj.body_parentid[i])], bnames[i]
        R0, p0 = _quat_np(mj.body_quat[i]), np.asarray(mj.body_pos[i], dtype=np.float64)
        adr, num = int(mj.body_jntadr[i]), int(mj.body_jntnum[i])
        if num == 0:
            b.add_joint(_fresh(f"{child}_weld", used_joints), "fixed", parent, child, xyz=p0, rot=R0)
            continue
        prev_link, prev_anchor = parent, None
        for k, j in enumerate(range(adr, adr + num)):
            t = int(mj.jnt_type[j])
            if t not in types:
                raise ModelError(f"load_mjcf: joint {jnames[j]!r} has unsupported MuJoCo type {t}")
            kind = types[t]
            if kind == "free":
                if num != 1 or int(mj.body_parentid[i]) != 0:
                    raise ModelError(f"load_mjcf: free joint {jnames[j]!r} must be the only joint of a "
                                     "top-level body")
                b.add_joint(jnames[j], "free", parent, child)
                prev_link, prev_anchor = child, np.zeros(3)
                break
            a = np.asarray(mj.jnt_pos[j], dtype=np.float64) if kind != "prismatic" else np.zeros(3)
            if prev_anchor is None:  # first joint: body offset, then the anchor in the body frame
                xyz, rot = p0 + R0 @ a, R0
            else:
                xyz, rot = a - prev_anchor, None
            last = k == num - 1
            to = child if (last and not np.any(a)) else _fresh(f"{child}__{jnames[j]}", used_links)
            if to != child:
                b.add_link(to, hidden=True)
            lo, hi = -np.inf, np.inf
            if kind in ("revolute", "prismatic") and bool(mj.jnt_limited[j]):
                q0 = float(mj.qpos0[int(mj.jnt_qposadr[j])])
                lo, hi = float(mj.jnt_range[j, 0]) - q0, float(mj.jnt_range[j, 1]) - q0
            eff = np.inf
            if bool(mj.jnt_actfrclimited[j]):
                eff = float(np.max(np.abs(mj.jnt_actfrcrange[j])))
            b.add_joint(jnames[j], kind, prev_link, to, xyz=xyz, rot=rot,
                        axis=np.asarray(mj.jnt_axis[j], dtype=np.float64), lower=lo, upper=hi, effort=eff)
            prev_link, prev_anchor = to, a
        if prev_link != child:
            b.add_joint(_fresh(f"{child}_anchor", used_joints), "fixed", prev_link, child, xyz=-prev_anchor)
    if sites:
        for s in range(mj.nsite):
            if snames[s] is None:
                continue
            body = bnames[int(mj.site_bodyid[s])]
            b.add_joint(_fresh(f"{snames[s]}_site", used_joints), "fixed", body, snames[s],
                        xyz=np.asarray(mj.site_pos[s], dtype=np.float64), rot=_quat_np(mj.site_quat[s]))
            b.add_link(snames[s])
    return b.build(dtype=dtype)


class MujocoStateMap:
    """Converts states between MuJoCo (qpos, qvel, qacc, qfrc) and torch_cmtm (q, qd, qdd, tau).

    Joints are matched by name (the names :func:`load_mjcf` gives). All methods are batched over
    leading dimensions, accept numpy arrays or tensors and return tensors in the model's dtype.
    Conventions (module docstring, docs/conventions.md): ball quaternion (w, x, y, z) <-> rotation vector;
    hinge/slide ``q = qpos - qpos0``; free ``qvel = [R v, w]``, ``qacc = [R (dv + w x v), dw]``,
    ``qfrc = [R f, n]`` with ``(v, w)``, ``(f, n)`` the body-frame twist and wrench.
    """

    def __init__(self, model: Model, mj_model):
        mujoco = _mujoco()
        mj = compile_mjcf(mj_model)
        types = _joint_types(mujoco)
        _, jnames, _ = _names(mujoco, mj)
        self.nq_mj, self.nv_mj, self.model = int(mj.nq), int(mj.nv), model
        self.joints = []  # (kind, qposadr, dofadr, our slice start, qpos0)
        for j, n in enumerate(jnames):
            if n not in model.joint_names:
                raise ModelError(f"MujocoStateMap: MuJoCo joint {n!r} is not a joint of model {model.name!r}")
            kind = types[int(mj.jnt_type[j])]
            if model.joint_types[model.joint_names.index(n)] != kind:
                raise ModelError(f"MujocoStateMap: joint {n!r} is {kind} in MuJoCo but "
                                 f"{model.joint_types[model.joint_names.index(n)]} in the model")
            qa = int(mj.jnt_qposadr[j])
            self.joints.append((kind, qa, int(mj.jnt_dofadr[j]), model.q_slice(n).start, float(mj.qpos0[qa])))
        if len(self.joints) != len(model.joint_names) or mj.nv != model.nv:
            raise ModelError(f"MujocoStateMap: the MuJoCo model has {mj.njnt} joints / nv={mj.nv}, the model "
                             f"{len(model.joint_names)} / nv={model.nv}")

    def _t(self, x, n, what):
        x = torch.as_tensor(x, dtype=self.model.dtype)
        if x.shape[-1:] != (n,):
            raise ValueError(f"MujocoStateMap: {what} must have last dimension {n}, got shape {tuple(x.shape)}")
        return x

    def q(self, qpos) -> torch.Tensor:
        """Our q (..., nq) from MuJoCo qpos (..., mj.nq)."""
        qpos = self._t(qpos, self.nq_mj, "qpos")
        out = qpos.new_zeros(qpos.shape[:-1] + (self.model.nq,))
        for kind, qa, _, s, q0 in self.joints:
            if kind == "free":
                out[..., s:s + 3] = qpos[..., qa:qa + 3]
                out[..., s + 3:s + 6] = so3.quat_to_rotvec(qpos[..., qa + 3:qa + 7])
            elif kind == "spherical":
                out[..., s:s + 3] = so3.quat_to_rotvec(qpos[..., qa:qa + 4])
            else:
                out[..., s] = qpos[..., qa] - q0
        return out

    def qpos(self, q) -> torch.Tensor:
        """MuJoCo qpos (..., mj.nq) from our q."""
        q = self._t(q, self.model.nq, "q")
        out = q.new_zeros(q.shape[:-1] + (self.nq_mj,))
        for kind, qa, _, s, q0 in self.joints:
            if kind == "free":
                out[..., qa:qa + 3] = q[..., s:s + 3]
                out[..., qa + 3:qa + 7] = so3.rotvec_to_quat(q[..., s + 3:s + 6])
            elif kind == "spherical":
                out[..., qa:qa + 4] = so3.rotvec_to_quat(q[..., s:s + 3])
            else:
                out[..., qa] = q[..., s] + q0
        return out

    def _free_R(self, q, s):
        return so3.exp(q[..., s + 3:s + 6])

    def _perm(self, x, src_is_mj: bool):
        """Reorder velocity-sized vectors (no per-joint change of coordinates)."""
        out = torch.zeros_like(x)
        for kind, _, da, s, _ in self.joints:
            n = {"free": 6, "spherical": 3}.get(kind, 1)
            if src_is_mj:
                out[..., s:s + n] = x[..., da:da + n]
            else:
                out[..., da:da + n] = x[..., s:s + n]
        return out

    def velocities(self, qpos, qvel=None, qacc=None):
        """(q, qd, qdd) from MuJoCo (qpos, qvel, qacc); missing qvel/qacc give None."""
        q = self.q(qpos)
        qd = None if qvel is None else self._perm(self._t(qvel, self.nv_mj, "qvel"), True)
        qdd = None if qacc is None else self._perm(self._t(qacc, self.nv_mj, "qacc"), True)
        for kind, _, _, s, _ in self.joints:
            if kind != "free":
                continue
            R = self._free_R(q, s)
            if qd is not None:
                v = (R.transpose(-1, -2) @ qd[..., s:s + 3, None])[..., 0]
                if qdd is not None:
                    w = qd[..., s + 3:s + 6]
                    qdd = qdd.clone()
                    qdd[..., s:s + 3] = (R.transpose(-1, -2) @ qdd[..., s:s + 3, None])[..., 0] - torch.cross(
                        w, v, dim=-1)
                qd = qd.clone()
                qd[..., s:s + 3] = v
            elif qdd is not None:
                raise ValueError("MujocoStateMap.velocities: qacc of a free joint needs qvel")
        return q, qd, qdd

    def mujoco_state(self, q, qd=None, qdd=None):
        """(qpos, qvel, qacc) for MuJoCo from our (q, qd, qdd); missing ones give None."""
        q = self._t(q, self.model.nq, "q")
        qpos = self.qpos(q)
        qd = None if qd is None else self._t(qd, self.model.nv, "qd").clone()
        qdd = None if qdd is None else self._t(qdd, self.model.nv, "qdd").clone()
        for kind, _, _, s, _ in self.joints:
            if kind != "free":
                continue
            if qdd is not None and qd is None:
                raise ValueError("MujocoStateMap.mujoco_state: qdd of a free joint needs qd")
            R = self._free_R(q, s)
            if qd is not None:
                v, w = qd[..., s:s + 3].clone(), qd[..., s + 3:s + 6]
                qd[..., s:s + 3] = (R @ v[..., None])[..., 0]
                if qdd is not None:
                    qdd[..., s:s + 3] = (R @ (qdd[..., s:s + 3] + torch.cross(w, v, dim=-1))[..., None])[..., 0]
        qvel = None if qd is None else self._perm(qd, False)
        qacc = None if qdd is None else self._perm(qdd, False)
        return qpos, qvel, qacc

    def tau(self, qpos, qfrc) -> torch.Tensor:
        """Our tau (..., nv) from a MuJoCo generalised force (e.g. ``qfrc_inverse``)."""
        q = self.q(qpos)
        tau = self._perm(self._t(qfrc, self.nv_mj, "qfrc"), True)
        for kind, _, _, s, _ in self.joints:
            if kind == "free":
                R = self._free_R(q, s)
                tau[..., s:s + 3] = (R.transpose(-1, -2) @ tau[..., s:s + 3, None])[..., 0]
        return tau

    def qfrc(self, q, tau) -> torch.Tensor:
        """MuJoCo generalised force (..., mj.nv) from our tau."""
        q = self._t(q, self.model.nq, "q")
        tau = self._t(tau, self.model.nv, "tau").clone()
        for kind, _, _, s, _ in self.joints:
            if kind == "free":
                tau[..., s:s + 3] = (self._free_R(q, s) @ tau[..., s:s + 3, None])[..., 0]
        return self._perm(tau, False)
