"""Robot models: a tree of rigid bodies joined by revolute, prismatic, spherical, free or fixed joints.

A model is built from a *link graph* (links with inertia, joints with parent/child links, origin and
axis: the URDF picture) by :class:`ModelBuilder`, which
  - checks the graph (one root, no closed loops, known names),
  - re-roots it at ``root_link`` if asked (revolute/prismatic joints on the path are reversed),
  - adds a free joint for a floating base,
  - merges links joined by fixed joints into one *body* (combined inertia; each link stays a frame),
  - orders the bodies depth-first, so a parent always comes before its children.

Each body ``b`` has one joint to its parent body ``parent[b]`` (``-1``: the world); the pose of the body
in its parent is ``A(p0[b], R0[b]) exp(K_b q_b)`` (Eq. 22's ``K``: the joint axes in the body frame).
Coordinates and velocities follow DESIGN.md: spherical joints use rotation vectors and local angular
velocities, free joints ``[p_world, rotation vector]`` and ``[R^T p_dot, w_local]``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

__all__ = ["FIXED", "REVOLUTE", "PRISMATIC", "SPHERICAL", "FREE", "JOINT_TYPES", "Model", "ModelBuilder"]

FIXED, REVOLUTE, PRISMATIC, SPHERICAL, FREE = 0, 1, 2, 3, 4
JOINT_TYPES = {"fixed": FIXED, "revolute": REVOLUTE, "continuous": REVOLUTE, "prismatic": PRISMATIC,
               "spherical": SPHERICAL, "ball": SPHERICAL, "free": FREE, "floating": FREE}
TYPE_NAMES = {FIXED: "fixed", REVOLUTE: "revolute", PRISMATIC: "prismatic", SPHERICAL: "spherical", FREE: "free"}
NQ = {FIXED: 0, REVOLUTE: 1, PRISMATIC: 1, SPHERICAL: 3, FREE: 6}


class ModelError(ValueError):
    """A malformed model description (file or builder)."""


def _skew_np(x):
    return np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]], dtype=np.float64)


def _inertia_np(m: float, c, Ic) -> np.ndarray:
    """Eq. (16) in numpy (float64)."""
    C = _skew_np(np.asarray(c, dtype=np.float64))
    M = np.zeros((6, 6))
    M[:3, :3] = m * np.eye(3)
    M[:3, 3:] = m * C.T
    M[3:, :3] = m * C
    M[3:, 3:] = np.asarray(Ic, dtype=np.float64) + m * C @ C.T
    return M


def _adjoint_np(R, p) -> np.ndarray:
    """A(p, R) of Eq. (6) in numpy."""
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = _skew_np(p) @ R
    Ad[3:, 3:] = R
    return Ad


def _transform_inertia_np(M, R, p):
    """Inertia of a body given in frame F, expressed in frame G where F = (p, R) in G: B^T M B, B = A^-1."""
    B = np.linalg.inv(_adjoint_np(R, p))
    return B.T @ M @ B


@dataclass
class _Link:
    name: str
    M: np.ndarray  # 6x6 spatial inertia about the link frame
    hidden: bool = False


@dataclass
class _Joint:
    name: str
    jtype: int
    parent: str
    child: str
    R: np.ndarray  # origin of the joint frame (= child link frame at q = 0) in the parent link frame
    p: np.ndarray
    axis: np.ndarray
    lower: float = -np.inf
    upper: float = np.inf
    velocity: float = np.inf
    effort: float = np.inf
    mimic: Optional[Tuple[str, float, float]] = None  # (joint, multiplier, offset)


class ModelBuilder:
    """Programmatic construction of a :class:`Model` from links and joints (the URDF picture).

    >>> b = ModelBuilder()
    >>> b.add_link("base")
    >>> b.add_link("l1", mass=1.0, com=(0, 0, 0.1), inertia=np.eye(3) * 1e-2)
    >>> b.add_joint("j1", "revolute", "base", "l1", xyz=(0, 0, 0.2), axis=(0, 0, 1))
    >>> model = b.build()
    """

    def __init__(self, gravity: Sequence[float] = (0.0, 0.0, -9.81), name: str = "robot"):
        self.links: Dict[str, _Link] = {}
        self.joints: Dict[str, _Joint] = {}
        self.gravity = tuple(float(g) for g in gravity)
        self.name = name

    def add_link(self, name: str, mass: float = 0.0, com=(0.0, 0.0, 0.0), inertia=None, hidden: bool = False):
        """A link with mass, centre of mass and inertia about the CoM, all in the link frame."""
        if name in self.links:
            raise ModelError(f"duplicate link name {name!r}")
        Ic = np.zeros((3, 3)) if inertia is None else np.asarray(inertia, dtype=np.float64).reshape(3, 3)
        if mass < 0 or not np.all(np.isfinite(Ic)) or not np.all(np.isfinite(com)):
            raise ModelError(f"link {name!r}: invalid inertial data (mass {mass})")
        self.links[name] = _Link(name, _inertia_np(float(mass), com, Ic), hidden)
        return self

    def add_joint(self, name: str, jtype: str, parent: str, child: str, xyz=(0.0, 0.0, 0.0), rot=None,
                  axis=(0.0, 0.0, 1.0), lower=-np.inf, upper=np.inf, velocity=np.inf, effort=np.inf, mimic=None):
        """A joint from ``parent`` to ``child``; ``rot`` is a 3x3 matrix (default identity)."""
        if name in self.joints:
            raise ModelError(f"duplicate joint name {name!r}")
        if jtype not in JOINT_TYPES:
            raise ModelError(f"joint {name!r}: unknown joint type {jtype!r} "
                             f"(known: {', '.join(sorted(JOINT_TYPES))})")
        ax = np.asarray(axis, dtype=np.float64).reshape(3)
        t = JOINT_TYPES[jtype]
        if t in (REVOLUTE, PRISMATIC):
            n = np.linalg.norm(ax)
            if not np.isfinite(n) or n < 1e-12:
                raise ModelError(f"joint {name!r}: zero or invalid axis {axis}")
            ax = ax / n
        R = np.eye(3) if rot is None else np.asarray(rot, dtype=np.float64).reshape(3, 3)
        p = np.asarray(xyz, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(p))):
            raise ModelError(f"joint {name!r}: non-finite origin")
        self.joints[name] = _Joint(name, t, parent, child, R, p, ax, float(lower), float(upper),
                                   float(velocity), float(effort), mimic)
        return self

    # ------------------------------------------------------------------------------------------------
    def build(self, floating_base: bool = False, root_link: Optional[str] = None,
              dtype: torch.dtype = torch.float64) -> "Model":
        links, joints = dict(self.links), {k: _Joint(**vars(j)) for k, j in self.joints.items()}
        for j in joints.values():
            for side in (j.parent, j.child):
                if side not in links:
                    raise ModelError(f"joint {j.name!r} names unknown link {side!r}")
        parent_joint: Dict[str, _Joint] = {}
        for j in joints.values():
            if j.child in parent_joint:
                raise ModelError(f"link {j.child!r} has two parent joints ({parent_joint[j.child].name!r} and "
                                 f"{j.name!r}): closed kinematic loops are not supported")
            parent_joint[j.child] = j
        roots = [n for n in links if n not in parent_joint]
        if len(roots) != 1:
            raise ModelError(f"the link graph must have exactly one root, found {len(roots)}: {roots}")
        children: Dict[str, List[_Joint]] = {n: [] for n in links}
        for j in joints.values():
            children[j.parent].append(j)
        seen, stack = set(), [roots[0]]
        while stack:
            n = stack.pop()
            seen.add(n)
            stack.extend(j.child for j in children[n])
        if len(seen) != len(links):
            raise ModelError(f"closed kinematic loop: links {sorted(set(links) - seen)} are not reachable from "
                             f"root {roots[0]!r}")
        root = roots[0]
        # link-frame offsets of links relative to the frame their joint moves (identity unless re-rooted)
        link_off = {n: (np.eye(3), np.zeros(3)) for n in links}
        if root_link is not None and root_link != root:
            if root_link not in links:
                raise ModelError(f"unknown root_link {root_link!r} (links: {', '.join(links)})")
            root = self._reroot(links, joints, parent_joint, link_off, root_link)
            children = {n: [] for n in links}
            for j in joints.values():
                children[j.parent].append(j)
        elif root_link is not None and root_link not in links:
            raise ModelError(f"unknown root_link {root_link!r}")
        return Model._from_graph(self.name, links, joints, children, root, link_off, floating_base,
                                 self.gravity, dtype)

    @staticmethod
    def _reroot(links, joints, parent_joint, link_off, new_root):
        """Reverse the joints on the path from the old root to ``new_root``.

        A joint ``T0 J(q)`` from p to c reversed is ``J(q)^-1 T0^-1``; for revolute/prismatic joints
        ``J(q)^-1`` is ``J`` about the negated axis, with the same coordinate. The reversed child p keeps
        its own link frame as an offset ``T0^-1`` from the frame the reversed joint moves.
        """
        path = []
        n = new_root
        while n in parent_joint:
            j = parent_joint[n]
            path.append(j)
            n = j.parent
        for j in path:
            if j.jtype not in (REVOLUTE, PRISMATIC, FIXED):
                raise ModelError(f"cannot re-root across {TYPE_NAMES[j.jtype]} joint {j.name!r}")
        # process from the new root upwards; each reversed joint's origin is expressed in the moving frame
        for j in path:
            c, p = j.child, j.parent
            R0, p0 = j.R, j.p
            j.parent, j.child = c, p
            j.R, j.p = np.eye(3), np.zeros(3)
            if j.jtype != FIXED:
                j.axis = -j.axis
            # the frame the reversed joint moves sits at the old joint frame; p's link frame is T0^-1 there
            link_off[p] = (R0.T, -R0.T @ p0)
        return new_root


class Model:
    """A rigid-body tree in the CMTM form. Build with :class:`ModelBuilder`, ``load_urdf`` or ``load_mjcf``.

    Attributes (bodies in depth-first order; ``nb`` bodies):
      parent (list[int]), jtype (list[int]), q_start / v_start / nqj (lists), R0 (nb,3,3), p0 (nb,3),
      axis (nb,3), M (nb,6,6): Eq. 16 inertia of each body in its frame (fixed children merged);
      link_names, link_body (list[int]), link_R (L,3,3), link_p (L,3): each link as a frame of a body;
      body_names (list[str]): the link whose frame is each body's frame (its joint's child link; body 0:
      the root link; on a path reversed by ``root_link`` the body frame is the reversed joint's frame,
      offset from that link by its ``link_R``/``link_p``);
      joint_names (moving joints in q order), joint_types, nq, nv, gravity (3,), mimic (dict).
    """

    def __init__(self):
        self.name = "robot"

    # ---- construction -------------------------------------------------------------------------------
    @classmethod
    def _from_graph(cls, name, links, joints, children, root, link_off, floating_base, gravity, dtype):
        self = cls()
        self.name = name
        parent, jtype, R0, p0, axis, M, jnames, body_of_link = [], [], [], [], [], [], [], {}
        lower, upper, vel, eff, mimic = [], [], [], [], {}
        frames = []  # (link name, body index, R, p) with the link frame in the body frame
        # world -> root
        if floating_base:
            parent.append(-1); jtype.append(FREE); jnames.append("root_joint")
            lower += [-np.inf] * 6; upper += [np.inf] * 6; vel += [np.inf] * 6; eff += [np.inf] * 6
        else:
            parent.append(-1); jtype.append(FIXED); jnames.append(None)
        R0.append(np.eye(3)); p0.append(np.zeros(3)); axis.append(np.zeros(3))
        M.append(np.zeros((6, 6)))

        def attach(link, body, Rb, pb):
            """Link ``link`` is rigidly a frame (Rb, pb) of ``body``: merge its inertia and recurse."""
            Ro, po = link_off[link]
            # the link frame inside the body's frame
            Rl, pl = Rb @ Ro, Rb @ po + pb
            frames.append((link, body, Rl, pl, links[link].hidden))
            M[body] = M[body] + _transform_inertia_np(links[link].M, Rl, pl)
            for j in sorted(children[link], key=lambda j: list(joints).index(j.name)):
                # joint origin expressed in the body frame
                Rj, pj = Rl @ j.R, Rl @ j.p + pl
                if j.jtype == FIXED:
                    attach(j.child, body, Rj, pj)
                    continue
                b = len(parent)
                parent.append(body); jtype.append(j.jtype); jnames.append(j.name)
                R0.append(Rj); p0.append(pj); axis.append(j.axis.copy()); M.append(np.zeros((6, 6)))
                n = NQ[j.jtype]
                lower.extend([j.lower] * n); upper.extend([j.upper] * n)
                vel.extend([j.velocity] * n); eff.extend([j.effort] * n)
                if j.mimic is not None:
                    mimic[j.name] = j.mimic
                attach(j.child, b, np.eye(3), np.zeros(3))

        attach(root, 0, np.eye(3), np.zeros(3))
        nb = len(parent)
        self.parent = parent
        self.jtype = jtype
        self.nqj = [NQ[t] for t in jtype]
        self.q_start = list(np.cumsum([0] + self.nqj[:-1]).astype(int))
        self.v_start = list(self.q_start)
        self.nq = self.nv = int(sum(self.nqj))
        self.body_joint_names = jnames
        self.joint_names = [n for n, t in zip(jnames, jtype) if t != FIXED]
        self.joint_types = [TYPE_NAMES[t] for t in jtype if t != FIXED]
        self._joint_body = {n: b for b, n in enumerate(jnames) if n is not None}
        self.link_names = [f[0] for f in frames if not f[4]]
        self.hidden_link_names = [f[0] for f in frames if f[4]]
        self.frames_all = [f[0] for f in frames]
        self.link_body = [f[1] for f in frames if not f[4]]
        self.root_link = root
        self.floating_base = bool(floating_base)
        self.gravity = torch.tensor(gravity, dtype=dtype)
        self.mimic = mimic
        self.lower = torch.tensor(lower, dtype=dtype)
        self.upper = torch.tensor(upper, dtype=dtype)
        self.velocity_limit = torch.tensor(vel, dtype=dtype)
        self.effort_limit = torch.tensor(eff, dtype=dtype)
        t = lambda a: torch.tensor(np.asarray(a), dtype=dtype)
        self.R0, self.p0, self.axis, self.M = t(R0), t(p0), t(axis), t(M)
        keep = [f for f in frames if not f[4]]
        self.link_R = t([f[2] for f in keep]).reshape(len(keep), 3, 3)
        self.link_p = t([f[3] for f in keep]).reshape(len(keep), 3)
        self.nb = nb
        # the frame of body b is the frame of the first link attached to it: its joint's child link
        self.body_names = [next(f[0] for f in frames if f[1] == b) for b in range(nb)]
        self._finish()
        return self

    @classmethod
    def _from_fields(cls, fields: dict) -> "Model":
        """A model from its primary fields (what :meth:`_from_graph` sets before ``_finish``); the derived
        index structures are rebuilt and no cache of another model is carried over."""
        self = cls()
        self.__dict__.update(fields)
        self._finish()
        return self

    def _fields(self) -> dict:
        """The primary fields: every public attribute and the joint-name index (no derived structure of
        ``_finish`` is needed, none of the caches is kept)."""
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_") or k == "_joint_body"}

    def _with_inertia(self, M: torch.Tensor) -> "Model":
        """The same tree with body inertias ``M`` (nb, 6, 6) (no checks: see :meth:`with_inertial_parameters`)."""
        fields = self._fields()
        fields["M"] = M
        return Model._from_fields(fields)

    def with_inertial_parameters(self, phi) -> "Model":
        """A new model with the standard inertial parameters ``phi`` (nb, 10) (this one is unchanged).

        Row b holds body b's ``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]`` (Pinocchio's
        ``Inertia.toDynamicParameters`` order): mass, first moment and the rotational inertia about the
        body frame's origin, in the body frame (bodies are the fixed-joint-merged links; body b's frame is
        the frame of link :attr:`body_names` ``[b]``). ``phi`` is cast to the model's dtype and device.

        ``phi`` may require grad: every public function of the returned model then differentiates with
        respect to it (tau, F_ex and the mass matrix exactly through the regressor, as they are linear in
        ``phi``). Rebuild the model after each optimiser step (its inertias are computed from ``phi`` here).
        Any finite ``phi`` is accepted; :func:`torch_cmtm.physical_consistency` says which bodies are not
        physically consistent.

        >>> import torch, torch_cmtm as tc
        >>> b = tc.ModelBuilder()
        >>> _ = b.add_link("base").add_link("arm", mass=2.0, com=(0.0, 0.0, 0.1), inertia=0.01 * torch.eye(3))
        >>> _ = b.add_joint("j", "revolute", "base", "arm", axis=(0, 1, 0))
        >>> model = b.build()
        >>> phi = tc.inertial_parameters(model)
        >>> heavier = model.with_inertial_parameters(2 * phi)
        >>> float(heavier.total_mass), float(model.total_mass)
        (4.0, 2.0)
        """
        from .algorithms.regressor import inertia_from_parameters
        from .identification.parameters import check_parameters
        return self._with_inertia(inertia_from_parameters(check_parameters(self, phi, "with_inertial_parameters")))

    def _finish(self):
        """Derived index structures (pure Python, shared by every algorithm)."""
        nb = self.nb
        self.children = [[c for c in range(nb) if self.parent[c] == b] for b in range(nb)]
        self.depth = []
        for b in range(nb):
            self.depth.append(0 if self.parent[b] < 0 else self.depth[self.parent[b]] + 1)
        # ancestors-or-self of every body, root first
        self.ancestors = []
        for b in range(nb):
            chain, a = [], b
            while a >= 0:
                chain.append(a)
                a = self.parent[a]
            self.ancestors.append(chain[::-1])
        self.dof_body = [b for b in range(nb) for _ in range(self.nqj[b])]
        # dof_ancestor_mask[i, j]: the body of dof j is an ancestor-or-self of the body of dof i
        anc_sets = [set(a) for a in self.ancestors]
        self.dof_ancestor_mask = torch.tensor([[bj in anc_sets[bi] for bj in self.dof_body] for bi in self.dof_body],
                                              dtype=torch.bool).reshape(len(self.dof_body), len(self.dof_body))
        self.link_index = {n: i for i, n in enumerate(self.link_names)}
        self.K = self._joint_axes()
        self._cpp = None  # flattened arrays for the C++ extension, built lazily

    def _joint_axes(self) -> List[torch.Tensor]:
        """``K_b`` of Eq. (22)/(23): the 6 x n_b selection of joint axes in the body frame."""
        out = []
        dt = self.M.dtype
        for b in range(self.nb):
            t, ax = self.jtype[b], self.axis[b]
            if t == REVOLUTE:
                K = torch.cat((torch.zeros(3, dtype=dt), ax))[:, None]
            elif t == PRISMATIC:
                K = torch.cat((ax, torch.zeros(3, dtype=dt)))[:, None]
            elif t == SPHERICAL:
                K = torch.cat((torch.zeros(3, 3, dtype=dt), torch.eye(3, dtype=dt)))
            elif t == FREE:
                K = torch.eye(6, dtype=dt)
            else:
                K = torch.zeros(6, 0, dtype=dt)
            out.append(K.to(self.M.device))
        return out

    # ---- public helpers -----------------------------------------------------------------------------
    @property
    def dtype(self) -> torch.dtype:
        return self.M.dtype

    @property
    def device(self) -> torch.device:
        return self.M.device

    @property
    def total_mass(self) -> float:
        return float(self.M[:, 0, 0].sum())

    def _body_of_joint(self, name: str) -> int:
        if name not in self._joint_body:
            raise KeyError(f"unknown joint {name!r}; joints of {self.name!r}: {', '.join(self.joint_names)}")
        return self._joint_body[name]

    def q_slice(self, name: str) -> slice:
        """Slice of ``q`` belonging to joint ``name``."""
        b = self._body_of_joint(name)
        return slice(self.q_start[b], self.q_start[b] + self.nqj[b])

    def v_slice(self, name: str) -> slice:
        """Slice of ``qd``/``qdd``/``tau`` belonging to joint ``name``."""
        return self.q_slice(name)

    def link(self, name: str) -> int:
        """Index of link ``name`` in :attr:`link_names` (the order of forward-kinematics outputs)."""
        if name not in self.link_index:
            raise KeyError(f"unknown link {name!r}; links of {self.name!r}: {', '.join(self.link_names)}")
        return self.link_index[name]

    def to(self, dtype: Optional[torch.dtype] = None, device=None) -> "Model":
        """A copy with every tensor moved to ``dtype`` / ``device``."""
        new = Model.__new__(Model)
        new.__dict__.update(self.__dict__)
        for k in ("R0", "p0", "axis", "M", "link_R", "link_p", "gravity", "lower", "upper",
                  "velocity_limit", "effort_limit"):
            setattr(new, k, getattr(self, k).to(dtype=dtype, device=device))
        new.K = [K.to(dtype=dtype, device=device) for K in self.K]
        new.dof_ancestor_mask = self.dof_ancestor_mask.to(device=device)
        new._cpp = None
        for cache in ("_casts", "_gravity_acc", "_cpp_deriv_flat"):  # derived from the old tensors
            new.__dict__.pop(cache, None)
        return new

    def __repr__(self) -> str:
        kinds = ", ".join(f"{self.joint_types.count(t)} {t}" for t in dict.fromkeys(self.joint_types))
        return (f"Model({self.name!r}: {self.nb} bodies, {len(self.link_names)} links, nq={self.nq}, "
                f"nv={self.nv}, joints: {kinds or 'none'})")
