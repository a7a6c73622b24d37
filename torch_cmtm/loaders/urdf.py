"""URDF loader: parsed by pytorch_kinematics' bundled urdf_parser_py, built by :class:`ModelBuilder`."""
from __future__ import annotations

import os
from typing import Optional

import numpy as np
import torch

from ..model import JOINT_TYPES, Model, ModelBuilder, ModelError

__all__ = ["load_urdf", "rpy_to_matrix"]


def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _origin(o):
    if o is None:
        return np.eye(3), np.zeros(3)
    xyz = np.zeros(3) if o.xyz is None else np.asarray(o.xyz, dtype=np.float64)
    rpy = np.zeros(3) if o.rpy is None else np.asarray(o.rpy, dtype=np.float64)
    return rpy_to_matrix(rpy), xyz


def _read(path_or_xml: str) -> str:
    s = str(path_or_xml)
    if s.lstrip().startswith("<"):
        return s
    if not os.path.exists(s):
        raise FileNotFoundError(f"load_urdf: no such file {s!r} (pass a path or the XML text)")
    with open(s, "r", encoding="utf-8") as fh:
        return fh.read()


def load_urdf(path_or_xml: str, floating_base: bool = False, root_link: Optional[str] = None,
              dtype: torch.dtype = torch.float64, gravity=(0.0, 0.0, -9.81)) -> Model:
    """Load a URDF file (or XML string) as a :class:`Model`.

    ``floating_base`` adds a free joint at the root; ``root_link`` re-roots the tree at another link
    (revolute/prismatic joints on the way are reversed). Fixed joints are merged (their links stay
    available as frames). ``<mimic>`` joints load as independent joints; the relation is kept in
    ``model.mimic[name] = (joint, multiplier, offset)``.
    """
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    xml = _read(path_or_xml)
    if "<robot" not in xml:
        raise ModelError("load_urdf: no <robot> element found (malformed URDF)")
    _check_joint_types(xml)
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core as xmlr_core

    saved, xmlr_core.on_error = xmlr_core.on_error, lambda msg: None  # unknown vendor tags are fine
    try:
        robot = URDF.from_xml_string(xml)
    except Exception as e:  # noqa: BLE001 - the parser raises assorted types
        raise ModelError(f"load_urdf: malformed URDF: {e}") from e
    finally:
        xmlr_core.on_error = saved
    b = ModelBuilder(gravity=gravity, name=robot.name or "robot")
    for link in robot.links:
        inr = link.inertial
        if inr is None or inr.mass is None:
            b.add_link(link.name)
            continue
        Ro, po = _origin(inr.origin)
        I = inr.inertia
        Iloc = np.zeros((3, 3)) if I is None else np.array(
            [[I.ixx, I.ixy, I.ixz], [I.ixy, I.iyy, I.iyz], [I.ixz, I.iyz, I.izz]], dtype=np.float64)
        b.add_link(link.name, mass=float(inr.mass), com=po, inertia=Ro @ Iloc @ Ro.T)
    for j in robot.joints:
        if j.type not in JOINT_TYPES:
            raise ModelError(f"load_urdf: joint {j.name!r} has unsupported type {j.type!r}")
        R, p = _origin(j.origin)
        axis = (1.0, 0.0, 0.0) if j.axis is None else tuple(j.axis)
        lim = j.limit
        kw = {}
        if lim is not None and j.type in ("revolute", "prismatic"):
            kw = dict(lower=lim.lower if lim.lower is not None else -np.inf,
                      upper=lim.upper if lim.upper is not None else np.inf)
        if lim is not None:
            if lim.velocity is not None:
                kw["velocity"] = lim.velocity
            if lim.effort is not None:
                kw["effort"] = lim.effort
        mimic = None
        if j.mimic is not None:
            mimic = (j.mimic.joint, float(j.mimic.multiplier if j.mimic.multiplier is not None else 1.0),
                     float(j.mimic.offset if j.mimic.offset is not None else 0.0))
        b.add_joint(j.name, j.type, j.parent, j.child, xyz=p, rot=R, axis=axis, mimic=mimic, **kw)
    return b.build(floating_base=floating_base, root_link=root_link, dtype=dtype)


def _check_joint_types(xml: str) -> None:
    """Name the joint whose type we do not know before the parser turns it into a generic error."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(xml)
    except ET.ParseError as e:
        raise ModelError(f"load_urdf: malformed XML: {e}") from e
    for j in root.iter("joint"):
        t = j.get("type")
        if t is not None and t not in JOINT_TYPES and j.find("parent") is not None:
            raise ModelError(f"load_urdf: joint {j.get('name')!r} has unknown type {t!r} "
                             f"(supported: {', '.join(sorted(JOINT_TYPES))})")
