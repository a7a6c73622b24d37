"""Robot models: a tree of rigid bodies joined by revolute, prismatic, spherical, planar, free or fixed joints.

A model is built from a *link graph* (links with inertia, joints with parent/child links, origin and
axis: the URDF picture) by :class:`ModelBuilder`, which

- checks the graph (one root, no closed loops, known names),
- re-roots it at ``root_link`` if asked (revolute/prismatic joints on the path are reversed),
- adds a free joint for a floating base,
- merges links joined by fixed joints into one *body* (combined inertia; each link stays a frame),
- orders the bodies depth-first, so a parent always comes before its children.

Each body ``b`` has one joint to its parent body ``parent[b]`` (``-1``: the world); the pose of the body
in its parent is ``A(p0[b], R0[b]) exp(K_b q_b)`` (Eq. 22's ``K``: the joint axes in the body frame).
Coordinates and velocities follow the conventions page (docs/conventions.md): spherical joints use
rotation vectors and local angular velocities, free joints ``[p_world, rotation vector]`` and
``[R^T p_dot, w_local]``. A planar joint with plane normal ``n`` (the URDF axis) has ``q = [x, y, theta]``:
it moves the child by ``p = x u1 + y u2``, ``R = exp(theta n)`` in the joint frame, with the in-plane axes
``(u1, u2) = planar_basis(n)`` (``(e_x, e_y)`` for ``n = e_z``, Pinocchio's ``JointModelPlanar``); its
velocity ``qd = [vx, vy, omega]`` is the child's linear velocity along its own ``u1, u2`` and the angular
rate about ``n`` (``[vx, vy] = R2(theta)^T [x_dot, y_dot]``), so ``K = [u1 u2 0; 0 0 n]`` is constant.

Derived data (the per-dtype casts of :func:`torch_cmtm.validation.model_for`, the C++ packings, ``K``,
the base acceleration from ``gravity``) lives in one cache, :meth:`Model._cached`, stamped with the
identity and version counter of the tensors it was built from: assigning a parameter
(``model.gravity = ...``) or editing it in place (``model.gravity[2] = -1.62``) is seen by the next call.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ._compat import is_functorch_wrapped, tensor_version

__all__ = ["FIXED", "REVOLUTE", "PRISMATIC", "SPHERICAL", "FREE", "PLANAR", "JOINT_TYPES", "Model",
           "ModelBuilder", "ModelError", "planar_basis"]

#: Joint type codes, as stored in ``Model.jtype`` (one per body; ``TYPE_NAMES`` maps them to names).
FIXED, REVOLUTE, PRISMATIC, SPHERICAL, FREE, PLANAR = 0, 1, 2, 3, 4, 5
#: The joint type names ``ModelBuilder.add_joint`` accepts (URDF and MJCF spellings), mapped to the codes.
JOINT_TYPES = {"fixed": FIXED, "revolute": REVOLUTE, "continuous": REVOLUTE, "prismatic": PRISMATIC,
               "spherical": SPHERICAL, "ball": SPHERICAL, "free": FREE, "floating": FREE, "planar": PLANAR}
TYPE_NAMES = {FIXED: "fixed", REVOLUTE: "revolute", PRISMATIC: "prismatic", SPHERICAL: "spherical", FREE: "free",
              PLANAR: "planar"}
NQ = {FIXED: 0, REVOLUTE: 1, PRISMATIC: 1, SPHERICAL: 3, FREE: 6, PLANAR: 3}
_AXIS_TYPES = (REVOLUTE, PRISMATIC, PLANAR)  # joints whose axis (a unit vector) means something

# Parameters a user may set or edit in place (shape checked, cast to the model's dtype/device), and the
# structure, which is fixed once a model is built (build a new model to change it).
_PARAMS = ("R0", "p0", "axis", "M", "link_R", "link_p", "gravity", "lower", "upper", "velocity_limit",
           "effort_limit")
_GEOMETRY = ("R0", "p0", "axis", "M", "link_R", "link_p")  # what the recursions read
_STRUCTURE = frozenset(("parent", "jtype", "nqj", "q_start", "v_start", "nq", "nv", "nb", "link_body",
                        "link_names", "joint_names", "joint_types", "body_joint_names", "children", "depth",
                        "ancestors", "dof_body", "dof_ancestor_mask", "link_index", "hidden_link_names",
                        "frames_all", "root_link", "floating_base", "K", "body_names"))


class ModelError(ValueError):
    """A malformed model description (file or builder)."""


def planar_basis(n: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """In-plane axes ``(u1, u2)`` of a planar joint with unit normal ``n``: ``u1 = e_y x n / |e_y x n|``
    (``n x e_z / |n x e_z|`` when ``n`` is within about 25 degrees of ``+-e_y``), ``u2 = n x u1``, so
    ``(u1, u2, n)`` is right-handed and ``n = e_z`` gives ``(e_x, e_y)``. csrc/recursion.h::planar_basis
    is the same rule."""
    n = np.asarray(n, dtype=np.float64)
    a = np.array([n[2], 0.0, -n[0]])  # e_y x n
    if a @ a < 0.19:
        a = np.array([n[1], -n[0], 0.0])  # n x e_z
    u1 = a / np.linalg.norm(a)
    return u1, np.cross(n, u1)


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

    ``add_link`` and ``add_joint`` return the builder, so calls chain:

    >>> b = ModelBuilder()
    >>> b = b.add_link("base").add_link("l1", mass=1.0, com=(0, 0, 0.1), inertia=np.eye(3) * 1e-2)
    >>> b = b.add_joint("j1", "revolute", "base", "l1", xyz=(0, 0, 0.2), axis=(0, 0, 1))
    >>> model = b.build()
    >>> model
    Model('robot': 2 bodies, 2 links, nq=1, nv=1, joints: 1 revolute)
    >>> model.joint_names, model.link_names
    (['j1'], ['base', 'l1'])
    """

    def __init__(self, gravity: Sequence[float] = (0.0, 0.0, -9.81), name: str = "robot"):
        self.links: Dict[str, _Link] = {}
        self.joints: Dict[str, _Joint] = {}
        self.gravity = tuple(float(g) for g in gravity)
        if len(self.gravity) != 3 or not np.all(np.isfinite(self.gravity)):
            raise ModelError(f"gravity must be 3 finite numbers, got {gravity}")
        self.name = name

    def add_link(self, name: str, mass: float = 0.0, com=(0.0, 0.0, 0.0), inertia=None, hidden: bool = False):
        """A link with mass, centre of mass and inertia about the CoM, all in the link frame."""
        if name in self.links:
            raise ModelError(f"duplicate link name {name!r}")
        try:
            Ic = np.zeros((3, 3)) if inertia is None else np.asarray(inertia, dtype=np.float64).reshape(3, 3)
            c = np.asarray(com, dtype=np.float64).reshape(3)
            mass = float(mass)
        except (TypeError, ValueError) as e:
            raise ModelError(f"link {name!r}: invalid inertial data: {e}") from e
        if not np.isfinite(mass) or mass < 0:
            raise ModelError(f"link {name!r}: mass must be finite and >= 0, got {mass}")
        if not np.all(np.isfinite(Ic)) or not np.all(np.isfinite(c)):
            raise ModelError(f"link {name!r}: non-finite centre of mass or inertia")
        self.links[name] = _Link(name, _inertia_np(mass, c, Ic), hidden)
        return self

    def add_joint(self, name: str, jtype: str, parent: str, child: str, xyz=(0.0, 0.0, 0.0), rot=None,
                  axis=(0.0, 0.0, 1.0), lower=-np.inf, upper=np.inf, velocity=np.inf, effort=np.inf, mimic=None):
        """A joint from ``parent`` to ``child``; ``rot`` is a 3x3 matrix (default identity).

        ``axis`` is the rotation/translation axis of a revolute/prismatic joint and the plane normal of a
        planar one (normalised here), in the joint frame (= the child link frame at ``q = 0``).
        """
        if name in self.joints:
            raise ModelError(f"duplicate joint name {name!r}")
        if jtype not in JOINT_TYPES:
            raise ModelError(f"joint {name!r}: unknown joint type {jtype!r} "
                             f"(known: {', '.join(sorted(JOINT_TYPES))})")
        ax = np.asarray(axis, dtype=np.float64).reshape(3)
        t = JOINT_TYPES[jtype]
        if t in _AXIS_TYPES:
            n = np.linalg.norm(ax)
            if not np.isfinite(n) or n < 1e-12:
                raise ModelError(f"joint {name!r}: zero or invalid axis {axis}")
            ax = ax / n
        R = np.eye(3) if rot is None else np.asarray(rot, dtype=np.float64).reshape(3, 3)
        p = np.asarray(xyz, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(p))):
            raise ModelError(f"joint {name!r}: non-finite origin")
        if abs(np.linalg.det(R) - 1.0) > 1e-6 or np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
            raise ModelError(f"joint {name!r}: rot is not a rotation matrix")
        for what, v in (("lower", lower), ("upper", upper), ("velocity", velocity), ("effort", effort)):
            if np.isnan(float(v)):
                raise ModelError(f"joint {name!r}: {what} limit is NaN")
        self.joints[name] = _Joint(name, t, parent, child, R, p, ax, float(lower), float(upper),
                                   float(velocity), float(effort), mimic)
        return self

    # ------------------------------------------------------------------------------------------------
    def build(self, floating_base: bool = False, root_link: Optional[str] = None,
              dtype: torch.dtype = torch.float64) -> "Model":
        """The :class:`Model` of the link graph built so far (the builder is left unchanged).

        Args:
            floating_base: add a free joint (``"root_joint"``, 6 coordinates ``[p_world, rotation
                vector]``) between the world and the root link.
            root_link: re-root the tree at this link (the revolute/prismatic/fixed joints on the path
                from the old root are reversed); default: the graph's own root.
            dtype: dtype of the model's tensors.

        Raises:
            ModelError: unknown link names, several roots, closed kinematic loops, or a re-rooting path
                through a spherical or free joint.
        """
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
    """A rigid-body tree in the CMTM form. Build with :class:`ModelBuilder`, ``load_urdf``, ``load_sdf`` or
    ``load_mjcf``.

    Structure (fixed once built; bodies in depth-first order, ``nb`` bodies): ``parent``, ``jtype``,
    ``q_start`` / ``v_start`` / ``nqj`` (lists), ``link_names``, ``link_body`` (list), ``joint_names`` (moving
    joints in q order), ``joint_types``, ``nq``, ``nv``, ``K`` (Eq. 22's joint axes, derived from ``axis``).

    Parameters (may be assigned, or edited in place with torch ops; every cache follows): ``R0`` (nb,3,3),
    ``p0`` (nb,3), ``axis`` (nb,3), ``M`` (nb,6,6): the Eq. 16 inertia of each body in its frame (fixed
    children merged); ``link_R`` (L,3,3), ``link_p`` (L,3): each link as a frame of its body;
    ``gravity`` (3,); ``lower``, ``upper``, ``velocity_limit``, ``effort_limit`` (nv,). An assigned value is
    cast to the model's dtype and device and must keep the shape. Plain data: ``name``, ``mimic`` (dict).
    ``body_names`` (list[str]): the link whose frame is each body's frame (its joint's child link; body 0:
    the root link; on a path reversed by ``root_link`` the body frame is the reversed joint's frame, offset
    from that link by its ``link_R``/``link_p``).
    """

    def __init__(self):
        self.__dict__["_derived"] = {}
        self.name = "robot"

    # ---- parameters and derived data ----------------------------------------------------------------
    def __setattr__(self, name, value):
        d = self.__dict__
        if d.get("_built"):
            if name in _STRUCTURE:
                raise AttributeError(f"Model.{name} is part of the structure of model {self.name!r} and cannot "
                                     "be set; build a new model (ModelBuilder, load_urdf, ...)")
            if name in _PARAMS:
                value = self._coerce(name, value)
        object.__setattr__(self, name, value)

    def _coerce(self, name: str, value) -> torch.Tensor:
        """A new value for parameter ``name``: same shape, the model's dtype and device, finite (limits may
        be infinite, not NaN)."""
        old = self.__dict__[name]
        try:
            t = torch.as_tensor(value, dtype=old.dtype, device=old.device)
        except (TypeError, ValueError, RuntimeError) as e:
            raise TypeError(f"Model.{name}: expected a tensor of shape {tuple(old.shape)}, got "
                            f"{type(value).__name__}") from e
        if t.shape != old.shape:
            raise ValueError(f"Model.{name}: expected shape {tuple(old.shape)}, got {tuple(t.shape)}")
        if not is_functorch_wrapped(t):
            x = t.detach()
            bad = torch.isnan(x) if name in ("lower", "upper", "velocity_limit", "effort_limit") \
                else ~torch.isfinite(x)
            if bool(bad.any()):
                raise ValueError(f"Model.{name}: contains non-finite values")
        return t

    def _cached(self, key, sources: Sequence[str], build):
        """``build()``, cached under ``key`` until a tensor named in ``sources`` is replaced or edited in
        place (its identity or its version counter changes). The one cache of a model: every derived copy
        (dtype casts, C++ packings, ``K``, the gravity base acceleration) goes through here."""
        d = self.__dict__
        ent = d["_derived"].get(key)
        if ent is not None and self._current(ent[0], sources):
            return ent[1]
        val = build()
        d["_derived"][key] = (tuple((d[s], tensor_version(d[s])) for s in sources), val)
        return val

    def _current(self, stamp, sources) -> bool:
        """Whether every source tensor is still the one (identity, version counter) in ``stamp``."""
        d = self.__dict__
        for (t, v), s in zip(stamp, sources):
            if d[s] is not t or tensor_version(t) != v:
                return False
        return True

    def _clear_derived(self) -> None:
        """Drop every cached derived value (they are rebuilt on demand)."""
        self.__dict__["_derived"] = {}

    @property
    def K(self) -> List[torch.Tensor]:
        """``K_b`` of Eq. (22)/(23) for every body: the 6 x n_b joint axes in the body frame (from ``axis``)."""
        return self._cached("K", ("axis",), self._joint_axes)

    @property
    def _cpp(self):
        """The C++ packing of this model when one is cached and current, else None (``torch_cmtm._cpp``)."""
        ent = self.__dict__["_derived"].get("cpp_flat")
        return ent[1] if ent is not None and self._current(ent[0], _GEOMETRY) else None

    @_cpp.setter
    def _cpp(self, value):
        if value is not None:
            raise AttributeError("Model._cpp is derived; only None (drop the cached packing) may be assigned")
        self.__dict__["_derived"].pop("cpp_flat", None)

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
        for b, Mb in enumerate(M):  # merging huge (finite) inertias can still overflow
            if not np.all(np.isfinite(Mb)):
                raise ModelError(f"body {b} ({jnames[b] or root!r}): the merged inertia is not finite")
        for f in frames:
            if not (np.all(np.isfinite(f[2])) and np.all(np.isfinite(f[3]))):
                raise ModelError(f"link {f[0]!r}: its frame in its body is not finite")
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
        """Derived index structures (pure Python, shared by every algorithm); freezes the structure."""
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
        self.__dict__["_derived"] = {}
        self.__dict__["_built"] = True

    def _joint_axes(self) -> List[torch.Tensor]:
        """``K_b`` of Eq. (22)/(23): the 6 x n_b selection of joint axes in the body frame."""
        out = []
        dt, dev = self.axis.dtype, self.axis.device
        z3 = torch.zeros(3, dtype=dt, device=dev)
        for b in range(self.nb):
            t, ax = self.jtype[b], self.axis[b].detach()
            if t == REVOLUTE:
                K = torch.cat((z3, ax))[:, None]
            elif t == PRISMATIC:
                K = torch.cat((ax, z3))[:, None]
            elif t == SPHERICAL:
                K = torch.cat((torch.zeros(3, 3, dtype=dt, device=dev), torch.eye(3, dtype=dt, device=dev)))
            elif t == FREE:
                K = torch.eye(6, dtype=dt, device=dev)
            elif t == PLANAR:  # [u1 u2 0; 0 0 n], the in-plane axes from planar_basis(n)
                u1, u2 = planar_basis(ax.tolist())  # tolist: also inside torch.func transforms
                K = torch.zeros(6, 3, dtype=dt, device=dev)
                K[:3, 0] = torch.as_tensor(u1, dtype=dt)
                K[:3, 1] = torch.as_tensor(u2, dtype=dt)
                K[3:, 2] = ax
            else:
                K = torch.zeros(6, 0, dtype=dt, device=dev)
            out.append(K)
        return out

    # ---- public helpers -----------------------------------------------------------------------------
    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the model's tensors (``M``, ``R0``, ...); change it with :meth:`to`."""
        return self.M.dtype

    @property
    def device(self) -> torch.device:
        """The device of the model's tensors; change it with :meth:`to`."""
        return self.M.device

    @property
    def total_mass(self) -> float:
        """The sum of the masses of every body (fixed-base root included)."""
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
        """A copy with every parameter tensor moved to ``dtype`` / ``device`` (and empty caches). The copy's
        tensors are its own (cloned when nothing moves), so editing one model never changes the other."""
        new = Model.__new__(Model)
        new.__dict__.update(self.__dict__)
        for k in _PARAMS:
            t = getattr(self, k)
            moved = t.to(dtype=dtype, device=device)
            new.__dict__[k] = moved.clone() if moved is t else moved
        new.__dict__["dof_ancestor_mask"] = self.dof_ancestor_mask.to(device=device)
        new.__dict__["mimic"] = dict(self.mimic)
        new.__dict__["_derived"] = {}
        return new

    def __repr__(self) -> str:
        kinds = ", ".join(f"{self.joint_types.count(t)} {t}" for t in dict.fromkeys(self.joint_types))
        return (f"Model({self.name!r}: {self.nb} bodies, {len(self.link_names)} links, nq={self.nq}, "
                f"nv={self.nv}, joints: {kinds or 'none'}{', floating base' if self.floating_base else ''})")
