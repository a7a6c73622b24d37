"""URDF loader: a small reader of what rigid-body dynamics needs, built by :class:`ModelBuilder`.

The document is parsed by the standard library's XML parser (:mod:`torch_cmtm.loaders._xml`: paths,
XML text with or without a declaration or BOM, bytes). Only these parts of ``<robot>`` are read, with the
defaults of urdfdom (the parser behind Pinocchio's ``buildModelFromUrdf``):

- ``<robot name>`` (default ``"robot"``);
- each ``<link name>``'s first ``<inertial>``: ``<origin xyz rpy>`` (default identity), ``<mass value>``
  and ``<inertia ixx ixy ixz iyy iyz izz>`` (both required inside an ``<inertial>``, as in urdfdom); a link
  without ``<inertial>`` is massless;
- each ``<joint name type>``: ``<parent link>``, ``<child link>``, ``<origin xyz rpy>`` (default identity),
  ``<axis xyz>`` (default ``(1, 0, 0)``), ``<limit lower upper effort velocity>`` (``lower``/``upper``
  default 0 when ``<limit>`` is there, ``effort``/``velocity`` default unlimited; no ``<limit>``: unlimited)
  and ``<mimic joint multiplier offset>`` (defaults 1 and 0). Types: ``fixed``, ``revolute``,
  ``continuous`` (revolute without position limits), ``prismatic``, ``planar`` (plane normal = axis, as
  the URDF specification says, ``q = [x, y, theta]``, see :mod:`torch_cmtm.model`; Pinocchio's parser
  ignores the axis and always takes the normal ``z``, so the two agree for ``<axis xyz="0 0 1"/>``) and
  ``floating`` (only from a massless root link: it becomes the free joint of a floating base).

Everything else is ignored and can never reject a file: ``<visual>``, ``<collision>``, ``<material>``,
``<texture>``, ``<transmission>``, ``<gazebo>``, ``<sensor>``, ``<dynamics>``, ``<calibration>``,
``<safety_controller>``, comments, unknown elements and attributes, the ``version`` attribute. Each number
is checked where it is read (malformed, non-finite or negative mass, non-finite inertia/origin/axis, zero
axis, NaN limits; infinite limits are allowed) and each reference (unknown parent/child link, duplicate
names): a :class:`ModelError` naming the file (or "XML text"), the link or joint and the problem.
"""
from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np
import torch

from ..model import Model, ModelBuilder, ModelError
from ._xml import Numbers, children, first, local_name, parse_root, read_source, rpy_to_matrix

__all__ = ["load_urdf", "rpy_to_matrix", "URDF_JOINT_TYPES"]

#: URDF joint types that load_urdf reads (urdfdom's, plus the two ball-joint spellings some exporters write).
URDF_JOINT_TYPES = ("fixed", "revolute", "continuous", "prismatic", "planar", "floating", "spherical", "ball")
_WHO = "load_urdf"
_INERTIA = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")


def _origin(num: Numbers, el, where: str):
    """(R, p) of an ``<origin xyz rpy>`` child of ``el`` (identity when absent)."""
    o = None if el is None else first(el, "origin")
    if o is None:
        return np.eye(3), np.zeros(3)
    p = num.vector(o.get("xyz"), 3, f"{where} <origin xyz>", default=(0.0, 0.0, 0.0))
    rpy = num.vector(o.get("rpy"), 3, f"{where} <origin rpy>", default=(0.0, 0.0, 0.0))
    return rpy_to_matrix(rpy), p


def _read_link(num: Numbers, el, i: int) -> dict:
    name = el.get("name")
    if not name:
        raise num.error(f"link #{i + 1}", "<link> without a name")
    where = f"link {name!r}"
    inr = first(el, "inertial")
    if inr is None:
        return dict(name=name, mass=0.0, com=np.zeros(3), inertia=np.zeros((3, 3)))
    R, c = _origin(num, inr, f"{where} <inertial>")
    m_el = first(inr, "mass")
    if m_el is None:
        raise num.error(where, "<inertial> has no <mass>")
    mass = num.scalar(m_el.get("value"), f"{where} <mass value>")
    if mass < 0:
        raise num.error(where, f"negative mass {mass}")
    i_el = first(inr, "inertia")
    if i_el is None:
        raise num.error(where, "<inertial> has no <inertia>")
    ixx, ixy, ixz, iyy, iyz, izz = (num.scalar(i_el.get(k), f"{where} <inertia {k}>") for k in _INERTIA)
    I = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    return dict(name=name, mass=mass, com=c, inertia=R @ I @ R.T)


def _read_joint(num: Numbers, el, i: int) -> dict:
    name = el.get("name")
    if not name:
        raise num.error(f"joint #{i + 1}", "<joint> without a name")
    where = f"joint {name!r}"
    jt = el.get("type")
    if jt is None:
        raise num.error(where, "no type attribute")
    if jt not in URDF_JOINT_TYPES:
        raise num.error(f"{where} has unknown type {jt!r}", f"supported: {', '.join(URDF_JOINT_TYPES)}")
    sides = {}
    for side in ("parent", "child"):
        s = first(el, side)
        link = None if s is None else s.get("link")
        if not link:
            raise num.error(where, f"no <{side} link=...>")
        sides[side] = link
    R, p = _origin(num, el, where)
    axis = np.array([1.0, 0.0, 0.0])
    if jt not in ("fixed", "floating", "spherical", "ball"):
        a = first(el, "axis")
        if a is not None:
            axis = num.vector(a.get("xyz"), 3, f"{where} <axis xyz>", default=(1.0, 0.0, 0.0))
        if not np.linalg.norm(axis) > 1e-12:
            raise num.error(where, f"zero axis {tuple(axis)}")
    kw = dict(lower=-np.inf, upper=np.inf, velocity=np.inf, effort=np.inf)
    lim = first(el, "limit")
    if lim is not None:
        f = lambda k, d: num.scalar(lim.get(k), f"{where} <limit {k}>", default=d, allow_inf=True)
        if jt in ("revolute", "prismatic"):
            kw["lower"], kw["upper"] = f("lower", 0.0), f("upper", 0.0)
        else:  # parsed (so malformed numbers are reported as urdfdom does), not used as position limits
            f("lower", 0.0), f("upper", 0.0)
        kw["velocity"], kw["effort"] = f("velocity", np.inf), f("effort", np.inf)
    mimic = None
    mi = first(el, "mimic")
    if mi is not None:
        target = mi.get("joint")
        if not target:
            raise num.error(where, "<mimic> without a joint attribute")
        mimic = (target, num.scalar(mi.get("multiplier"), f"{where} <mimic multiplier>", default=1.0),
                 num.scalar(mi.get("offset"), f"{where} <mimic offset>", default=0.0))
    return dict(name=name, jtype=jt, parent=sides["parent"], child=sides["child"], R=R, p=p, axis=axis,
                mimic=mimic, **kw)


def _root_hint(tag: str) -> str:
    return {"sdf": " (an SDF file: use torch_cmtm.load_sdf)", "mujoco": " (an MJCF file: use torch_cmtm.load_mjcf)"
            }.get(tag, "")


def read_urdf(path_or_xml):
    """``(name, links, joints, source label)`` as read from a URDF (plain dicts, numpy arrays)."""
    src = read_source(path_or_xml, _WHO)
    root = parse_root(src, _WHO)
    tag = local_name(root.tag)
    if tag != "robot":
        raise ModelError(f"{_WHO}: {src.label}: no <robot> element found (the root element is <{tag}>)"
                         f"{_root_hint(tag)}")
    num = Numbers(_WHO, src.label)
    links = [_read_link(num, el, i) for i, el in enumerate(children(root, "link"))]
    joints = [_read_joint(num, el, i) for i, el in enumerate(children(root, "joint"))]
    if not links:
        raise ModelError(f"{_WHO}: {src.label}: <robot> has no <link>")
    return root.get("name") or "robot", links, joints, src.label


def load_urdf(path_or_xml, floating_base: bool = False, root_link: Optional[str] = None,
              dtype: torch.dtype = torch.float64, gravity=(0.0, 0.0, -9.81)) -> Model:
    """Load a URDF (a path, XML text or bytes) as a :class:`Model`.

    ``floating_base`` adds a free joint at the root; ``root_link`` re-roots the tree at another link
    (revolute/prismatic joints on the way are reversed). Fixed joints are merged (their links stay
    available as frames). ``<mimic>`` joints load as independent joints; the relation is kept in
    ``model.mimic[name] = (joint, multiplier, offset)``. A ``floating`` joint from a massless root link is
    the model's free joint (``floating_base`` must then be False). See the module docstring for what is
    read and what is ignored.

    Raises:
      FileNotFoundError: a path that does not exist.
      ModelError: malformed XML or values, unknown links, loops, unsupported joints (naming the file or
        "XML text", the element and the problem).
    """
    name, links, joints, label = read_urdf(path_or_xml)
    err = lambda msg: ModelError(f"{_WHO}: {label}: {msg}")
    b = ModelBuilder(gravity=gravity, name=name)
    mass: Dict[str, float] = {}
    for L in links:
        if L["name"] in b.links:
            raise err(f"duplicate link name {L['name']!r}")
        mass[L["name"]] = L["mass"]
        b.add_link(L["name"], mass=L["mass"], com=L["com"], inertia=L["inertia"])
    children_of = {j["child"] for j in joints}
    floating: List[str] = []
    for j in joints:
        if j["name"] in b.joints:
            raise err(f"duplicate joint name {j['name']!r}")
        for side in ("parent", "child"):
            if j[side] not in b.links:
                raise err(f"joint {j['name']!r} names unknown {side} link {j[side]!r}")
        if j["jtype"] == "floating":
            par = j["parent"]
            if par in children_of or mass[par] != 0.0:
                raise err(f"floating joint {j['name']!r} ({par!r} -> {j['child']!r}): a floating joint is "
                          "supported only as a child of the root link when that link is massless (it is then "
                          "the free joint of a floating base)")
            floating.append(j["name"])
        try:
            b.add_joint(j["name"], j["jtype"], j["parent"], j["child"], xyz=j["p"], rot=j["R"], axis=j["axis"],
                        lower=j["lower"], upper=j["upper"], velocity=j["velocity"], effort=j["effort"],
                        mimic=j["mimic"])
        except ModelError as e:
            raise err(str(e)) from None
    if floating and floating_base:
        raise err(f"floating_base=True, but the file already has floating joint(s) {floating} from its root: "
                  "load it with floating_base=False")
    try:
        return b.build(floating_base=floating_base, root_link=root_link, dtype=dtype)
    except ModelError as e:
        raise err(str(e)) from None

