"""SDF loader (single-model SDFormat files): a reader of the dynamics elements, built by :class:`ModelBuilder`.

No maintained Python SDFormat parser serves here: pytorch_kinematics' bundled one is the xml-reflection
parser that rejects unknown content and ignores the frame semantics (``relative_to``, ``expressed_in``,
joint poses), ``python-sdformat`` (2022) binds elements without resolving poses, and the
``sdformat14-py-bindings`` wheel ships without the libsdformat it links to. So the document is parsed
by the standard library (:mod:`torch_cmtm.loaders._xml`, as the URDF loader) and the frame semantics of
the SDFormat specification (sdformat.org, "Pose frame semantics") are applied here:

- ``<sdf><model>`` with ``<link>``, ``<joint>`` and ``<frame>`` children (one model; no ``<world>``,
  ``<include>`` or nested models);
- ``<pose>`` (``x y z roll pitch yaw``, ``R = Rz(yaw) Ry(pitch) Rx(roll)``; SDF 1.9's ``degrees="true"``
  and ``rotation_format="quat_xyzw"``) with ``relative_to`` (or the ``frame`` attribute of SDF 1.5/1.6):
  by default a link is relative to the model frame, a joint to its child link, a frame to the frame it
  is attached to; ``__model__`` names the model frame;
- the model's ``<pose>`` places a fixed-base model in the world (the root is fixed to a link ``"world"``),
  ``<parent>world</parent>`` fixes a link to it; with ``floating_base=True`` the root's free joint is the
  root link's world pose (the model pose does not enter);
- ``<inertial>``: ``<pose>`` in the link frame, ``<mass>`` (default 1), ``<inertia>`` (default
  ``ixx = iyy = izz = 1``); a link without ``<inertial>`` has SDFormat's default (mass 1, unit inertia);
- joints ``revolute``, ``continuous``, ``prismatic``, ``ball`` (spherical), ``fixed``; ``<axis><xyz>``
  (default ``0 0 1``) in the joint frame, or in the model frame for ``expressed_in="__model__"``,
  ``<use_parent_model_frame>true`` (SDF 1.5/1.6) and SDF 1.4 and older, or in any named frame;
  ``<axis><limit>``: ``lower``/``upper`` (absent or beyond 1e16: unlimited), ``effort``/``velocity``
  (absent or negative: unlimited). A joint frame that is not the child link's frame is modelled by a
  hidden massless link at the joint frame and a fixed joint to the child, so every link keeps its frame;
- explicit ``<frame>`` elements become links (massless frames fixed to the link they are attached to).

Ignored: visuals, collisions, sensors, plugins, materials, ``<static>``, ``<self_collide>``, joint
dynamics, ``<gravity>`` flags. Closed kinematic loops (e.g. cassie's four-bar linkages and gearbox
couplings) and the other joint types (universal, revolute2, screw, gearbox) are a :class:`ModelError`
naming the file, the element and the problem, as is every malformed or non-finite value.
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Tuple

import numpy as np
import torch

from ..model import Model, ModelBuilder, ModelError
from ._xml import Numbers, children, first, local_name, parse_root, read_source, rpy_to_matrix

__all__ = ["load_sdf"]

_WHO = "load_sdf"
_TYPES = {"revolute": "revolute", "continuous": "continuous", "prismatic": "prismatic", "ball": "spherical",
          "fixed": "fixed"}
_UNSUPPORTED = ("universal", "revolute2", "screw", "gearbox")
_MODEL = "__model__"
_TRUE = ("true", "1")


def _quat_xyzw_to_matrix(x, y, z, w) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class _Reader:
    def __init__(self, label: str, version: Tuple[int, int]):
        self.num = Numbers(_WHO, label)
        self.label = label
        self.version = version

    def err(self, msg: str) -> ModelError:
        """The ModelError ``"load_sdf: <source>: <msg>"``."""
        return ModelError(f"{_WHO}: {self.label}: {msg}")

    def pose(self, el, where: str):
        """(R, p, relative_to) of the ``<pose>`` child of ``el`` (identity, '' when absent)."""
        pe = first(el, "pose")
        if pe is None:
            return np.eye(3), np.zeros(3), ""
        rel = pe.get("relative_to")
        if rel is None:
            rel = pe.get("frame", "")  # SDF 1.5/1.6
        fmt = pe.get("rotation_format", "euler_rpy")
        text = (pe.text or "").strip() or "0 0 0 0 0 0"
        if fmt == "euler_rpy":
            v = self.num.vector(text, 6, f"{where} <pose>")
            rpy = v[3:] * (math.pi / 180 if (pe.get("degrees") or "").lower() in _TRUE else 1.0)
            R = rpy_to_matrix(rpy)
        elif fmt == "quat_xyzw":
            v = self.num.vector(text, 7, f"{where} <pose> (quat_xyzw)")
            if not np.linalg.norm(v[3:]) > 1e-12:
                raise self.num.error(f"{where} <pose>", "zero quaternion")
            R = _quat_xyzw_to_matrix(*v[3:])
        else:
            raise self.num.error(f"{where} <pose>", f"unknown rotation_format {fmt!r}")
        return R, v[:3], rel.strip()

    def number(self, el, tag: str, where: str, default: float, allow_inf: bool = False) -> float:
        """The number in the text of ``el``'s child ``tag`` (``default`` when absent or empty)."""
        c = None if el is None else first(el, tag)
        if c is None or c.text is None or not c.text.strip():
            return default
        return self.num.scalar(c.text.strip(), f"{where} <{tag}>", allow_inf=allow_inf)

    def text(self, el, tag: str) -> Optional[str]:
        """The stripped text of ``el``'s child ``tag`` (None when absent)."""
        c = first(el, tag)
        return None if c is None or c.text is None else c.text.strip()


def _resolve(rd: _Reader, entries: Dict[str, tuple], kinds: Dict[str, str]):
    """Poses of every frame in the model frame; ``entries[name] = (R, p, relative_to, default relative_to)``.
    Unknown references and cycles are errors naming the element."""
    out = {_MODEL: (np.eye(3), np.zeros(3))}
    visiting = set()

    def get(name: str):
        if name in out:
            return out[name]
        R, p, rel, default = entries[name]
        ref = rel or default
        who = f"{kinds.get(name, 'frame')} {name!r}"
        if ref not in entries and ref != _MODEL:
            if rel:
                raise rd.err(f"{who}: <pose relative_to={ref!r}> names an unknown frame")
            what = "child" if kinds.get(name) == "joint" else "attached_to"
            raise rd.err(f"{who}: its {what} {ref!r} is not a link or frame of the model")
        if name in visiting:
            raise rd.err(f"{who}: the poses are defined in a cycle (relative_to)")
        visiting.add(name)
        Rb, pb = get(ref)
        visiting.discard(name)
        out[name] = (Rb @ R, Rb @ p + pb)
        return out[name]

    for n in entries:
        get(n)
    return out


def read_sdf(path_or_xml):
    """The model of a single-model SDF as plain data (see :func:`load_sdf`)."""
    src = read_source(path_or_xml, _WHO)
    root = parse_root(src, _WHO)
    tag = local_name(root.tag)
    if tag != "sdf":
        hint = " (a URDF file: use torch_cmtm.load_urdf)" if tag == "robot" else (
            " (an MJCF file: use torch_cmtm.load_mjcf)" if tag == "mujoco" else "")
        raise ModelError(f"{_WHO}: {src.label}: no <sdf> element found (the root element is <{tag}>){hint}")
    try:
        version = tuple(int(x) for x in (root.get("version") or "1.7").split(".")[:2])
    except ValueError:
        raise ModelError(f"{_WHO}: {src.label}: malformed <sdf version={root.get('version')!r}>") from None
    rd = _Reader(src.label, version)
    if children(root, "world"):
        raise rd.err("a <world> file: load_sdf reads single-model files (<sdf><model>)")
    models = children(root, "model")
    if len(models) != 1:
        raise rd.err(f"expected exactly one <model> in <sdf>, found {len(models)}")
    mel = models[0]
    mname = mel.get("name") or "model"
    for bad in ("include", "model"):
        if children(mel, bad):
            raise rd.err(f"model {mname!r}: <{bad}> inside a model is not supported (flatten the model first)")
    if mel.get("placement_frame"):
        raise rd.err(f"model {mname!r}: placement_frame is not supported")

    entries: Dict[str, tuple] = {}  # name -> (R, p, relative_to, default relative_to)
    kinds: Dict[str, str] = {}
    links, joints, frames = [], [], []

    def declare(name, kind, where):
        if not name:
            raise rd.err(f"{where}: <{kind}> without a name")
        if name in kinds or name in (_MODEL, "world"):
            raise rd.err(f"{kind} {name!r}: the name is already used in model {mname!r} "
                         "(links, joints and frames share one namespace)")
        kinds[name] = kind

    for i, el in enumerate(children(mel, "link")):
        name = el.get("name")
        declare(name, "link", f"link #{i + 1}")
        where = f"link {name!r}"
        R, p, rel = rd.pose(el, where)
        entries[name] = (R, p, rel, _MODEL)
        inr = first(el, "inertial")
        mass, com, Ic = 1.0, np.zeros(3), np.eye(3)
        if inr is not None:
            if (inr.get("auto") or "").lower() in _TRUE:
                raise rd.err(f"{where}: <inertial auto=\"true\"> (inertia from collision geometry) is not supported")
            Ri, com, irel = rd.pose(inr, f"{where} <inertial>")
            if irel not in ("", name):
                raise rd.err(f"{where}: <inertial><pose relative_to={irel!r}> is not supported")
            mass = rd.number(inr, "mass", where, 1.0)
            if mass < 0:
                raise rd.err(f"{where}: negative mass {mass}")
            ie = first(inr, "inertia")
            d = {k: rd.number(ie, k, f"{where} <inertia>", 1.0 if k in ("ixx", "iyy", "izz") else 0.0)
                 for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
            I = np.array([[d["ixx"], d["ixy"], d["ixz"]], [d["ixy"], d["iyy"], d["iyz"]], [d["ixz"], d["iyz"], d["izz"]]])
            Ic = Ri @ I @ Ri.T
        links.append(dict(name=name, mass=mass, com=com, inertia=Ic))
    if not links:
        raise rd.err(f"model {mname!r} has no <link>")
    canonical = mel.get("canonical_link") or links[0]["name"]

    for i, el in enumerate(children(mel, "joint")):
        name = el.get("name")
        declare(name, "joint", f"joint #{i + 1}")
        where = f"joint {name!r}"
        jt = el.get("type")
        if not jt:
            raise rd.err(f"{where}: no type attribute")
        parent, child = rd.text(el, "parent"), rd.text(el, "child")
        for side, v in (("parent", parent), ("child", child)):
            if not v:
                raise rd.err(f"{where}: no <{side}>")
        R, p, rel = rd.pose(el, where)
        entries[name] = (R, p, rel, child)
        ax = first(el, "axis")
        axis, expressed, lim = np.array([0.0, 0.0, 1.0]), "", {}
        if ax is not None:
            xe = first(ax, "xyz")
            if xe is not None and xe.text and xe.text.strip():
                axis = rd.num.vector(xe.text.strip(), 3, f"{where} <axis><xyz>")
                expressed = (xe.get("expressed_in") or "").strip()
            upmf = (rd.text(ax, "use_parent_model_frame") or "").lower()
            if upmf in _TRUE or rd.version < (1, 5):
                expressed = expressed or _MODEL
            le = first(ax, "limit")
            if le is not None:
                lim = dict(lower=rd.number(le, "lower", where + " <limit>", -np.inf, allow_inf=True),
                           upper=rd.number(le, "upper", where + " <limit>", np.inf, allow_inf=True),
                           effort=rd.number(le, "effort", where + " <limit>", np.inf, allow_inf=True),
                           velocity=rd.number(le, "velocity", where + " <limit>", np.inf, allow_inf=True))
        joints.append(dict(name=name, jtype=jt, parent=parent, child=child, axis=axis, expressed=expressed, lim=lim))

    for i, el in enumerate(children(mel, "frame")):
        name = el.get("name")
        declare(name, "frame", f"frame #{i + 1}")
        att = (el.get("attached_to") or "").strip()
        R, p, rel = rd.pose(el, f"frame {name!r}")
        entries[name] = (R, p, rel, att or _MODEL)
        frames.append(dict(name=name, attached_to=att))

    R, p, _ = rd.pose(mel, f"model {mname!r}")
    model_pose = (R, p)
    # "world" (a joint parent) seen from the model frame: the inverse of the model's pose
    entries["world"] = (R.T, -R.T @ p, _MODEL, _MODEL)
    poses = _resolve(rd, entries, kinds)

    def link_of(name: str, who: str, seen=()):
        """The link a frame is rigidly attached to (frames: attached_to; joints: their child; the model
        frame: the canonical link)."""
        if name == _MODEL:
            name = canonical
        if name in seen:
            raise rd.err(f"{who}: attached_to forms a cycle through {name!r}")
        kind = kinds.get(name)
        if kind == "link" or name == "world":
            return name
        if kind == "joint":
            j = next(j for j in joints if j["name"] == name)
            return link_of(j["child"], who, seen + (name,))
        if kind == "frame":
            f = next(f for f in frames if f["name"] == name)
            return link_of(f["attached_to"] or _MODEL, who, seen + (name,))
        raise rd.err(f"{who}: unknown frame or link {name!r}")

    return dict(name=mname, links=links, joints=joints, frames=frames, poses=poses, link_of=link_of,
                model_pose=model_pose, label=src.label, rd=rd)


def _rel(poses, a: str, b: str):
    """Pose of frame b in frame a."""
    Ra, pa = poses[a]
    Rb, pb = poses[b]
    return Ra.T @ Rb, Ra.T @ (pb - pa)


def load_sdf(path_or_xml, floating_base: bool = False, root_link: Optional[str] = None,
             dtype: torch.dtype = torch.float64, gravity=(0.0, 0.0, -9.81)) -> Model:
    """Load a single-model SDF file (a path, XML text or bytes) as a :class:`Model`.

    Links keep their SDF names and frames (explicit ``<frame>`` elements become links too); joints keep their
    names and their SDF types (continuous = revolute without limits, ball = spherical). A fixed-base model
    (``floating_base=False``) hangs from a massless link ``"world"`` placed by the model's ``<pose>``;
    ``floating_base=True`` adds a free joint at the root link instead. ``root_link`` re-roots the tree as
    in :func:`~torch_cmtm.load_urdf`. The module docstring lists what is read and the frame semantics.

    Raises:
      FileNotFoundError: a path that does not exist.
      ModelError: malformed XML or values, unknown or cyclic frames, closed kinematic loops, unsupported
        joint types or SDF features (naming the file or "XML text", the element and the problem).
    """
    d = read_sdf(path_or_xml)
    rd, poses, link_of = d["rd"], d["poses"], d["link_of"]
    err = rd.err
    # structure first, so a closed-loop file (e.g. cassie) reports its loop rather than a joint type
    parent_of: Dict[str, str] = {}
    for j in d["joints"]:
        c = link_of(j["child"], f"joint {j['name']!r} <child>")
        if c == "world":
            raise err(f"joint {j['name']!r}: the world cannot be a child")
        if c in parent_of:
            raise err(f"link {c!r} has two parent joints ({parent_of[c]!r} and {j['name']!r}): closed kinematic "
                      "loops are not supported (cut the loop, e.g. remove one joint of each four-bar linkage or "
                      "gearbox coupling)")
        parent_of[c] = j["name"]
    world_joints = [j["name"] for j in d["joints"] if link_of(j["parent"], f"joint {j['name']!r} <parent>") == "world"]
    if floating_base and world_joints:
        raise err(f"floating_base=True, but joint(s) {world_joints} attach the model to the world")
    b = ModelBuilder(gravity=gravity, name=d["name"])
    names = {L["name"] for L in d["links"]}
    for L in d["links"]:
        b.add_link(L["name"], mass=L["mass"], com=L["com"], inertia=L["inertia"])
    used_links = set(names) | {f["name"] for f in d["frames"]}
    need_world = not floating_base
    if need_world:
        if "world" in used_links:
            raise err("a link or frame is called 'world', the name of the fixed-base root: rename it")
        b.add_link("world")
    for j in d["joints"]:
        where = f"joint {j['name']!r}"
        if j["jtype"] in _UNSUPPORTED:
            raise err(f"{where} has unsupported type {j['jtype']!r} (supported: {', '.join(_TYPES)})")
        if j["jtype"] not in _TYPES:
            raise err(f"{where} has unknown type {j['jtype']!r} (supported: {', '.join(_TYPES)})")
        P = link_of(j["parent"], f"{where} <parent>")
        C = link_of(j["child"], f"{where} <child>")
        if P == "world" and not need_world:
            raise err(f"{where}: parent 'world' needs a fixed base")
        Rj, pj = _rel(poses, P, j["name"])  # joint frame in the parent link frame
        kind = _TYPES[j["jtype"]]
        axis = j["axis"]
        if kind in ("revolute", "continuous", "prismatic"):
            E = j["expressed"] or j["name"]
            if E not in poses:
                raise err(f"{where} <axis><xyz expressed_in={E!r}>: unknown frame")
            axis = _rel(poses, j["name"], E)[0] @ axis
            if not np.linalg.norm(axis) > 1e-12:
                raise err(f"{where}: zero axis")
        lim = dict(j["lim"])
        for k in ("lower", "upper"):
            if k in lim and abs(lim[k]) >= 1e16:
                lim[k] = math.copysign(np.inf, lim[k])
        for k in ("effort", "velocity"):
            if k in lim and lim[k] < 0:
                lim[k] = np.inf
        if kind == "continuous":
            lim.pop("lower", None), lim.pop("upper", None)
        Rc, pc = _rel(poses, j["name"], C)  # child link frame in the joint frame
        offset = not (np.allclose(Rc, np.eye(3), rtol=0, atol=1e-15) and np.allclose(pc, 0, rtol=0, atol=1e-15))
        to = C
        if offset:
            to = f"{C}__{j['name']}_frame"
            while to in used_links:
                to += "_"
            used_links.add(to)
            b.add_link(to, hidden=True)
        try:
            b.add_joint(j["name"], kind, P, to, xyz=pj, rot=Rj, axis=axis if kind != "spherical" else (0, 0, 1), **lim)
            if offset:
                b.add_joint(f"{j['name']}__to_{C}", "fixed", to, C, xyz=pc, rot=Rc)
        except ModelError as e:
            raise err(str(e)) from None
    for f in d["frames"]:
        L = link_of(f["attached_to"] or _MODEL, f"frame {f['name']!r}")
        if L == "world" and not need_world:
            continue
        Rf, pf = _rel(poses, L, f["name"])
        b.add_link(f["name"])
        b.add_joint(f"{f['name']}__frame", "fixed", L, f["name"], xyz=pf, rot=Rf)
    roots = [L["name"] for L in d["links"] if L["name"] not in parent_of]
    if len(roots) > 1:
        raise err(f"the links form {len(roots)} separate trees (roots {roots}): one tree expected")
    if need_world and roots:
        Rr, pr = _rel(poses, "world", roots[0])
        b.add_joint(f"world_to_{roots[0]}", "fixed", "world", roots[0], xyz=pr, rot=Rr)
    try:
        return b.build(floating_base=floating_base, root_link=root_link, dtype=dtype)
    except ModelError as e:
        raise err(str(e)) from None
