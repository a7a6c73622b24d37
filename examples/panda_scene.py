"""The Franka Panda of example-robot-data, as the Panda examples use it.

* :func:`load_panda`: ``panda_description/urdf/panda.urdf`` through :func:`torch_cmtm.load_urdf`, a fixed-base
  7-joint arm: the two finger joints are locked (turned into fixed joints of the XML text, fingers closed),
  so ``q`` is the seven arm joints and the URDF effort / velocity limits are ``model.effort_limit`` /
  ``model.velocity_limit`` (87 Nm / 2.175 rad/s for joints 1-4, 12 Nm / 2.61 rad/s for joints 5-7).
* :func:`collision_capsules`, :func:`link_spheres`: the arm's collision shapes. example-robot-data ships a
  second description, ``panda_collision.urdf`` (the same kinematics and inertials, checked in the tests),
  whose collision elements are capsules (a cylinder closed by two spheres). ``link_spheres`` fills each
  capsule with spheres of its radius along its axis, the ``(link, offset, radius)`` form that
  :class:`torch_cmtm.costs.ObstacleDistance` takes.
* :func:`urdf_text`: the URDF text with the fingers locked and, on request, visual/collision elements removed
  (MuJoCo's URDF reader must otherwise find every mesh file).

Nothing here is specific to one example; ``learn_from_demonstration.py`` and ``mpc.py`` import it.
"""
from __future__ import annotations

import math
import os
import site
import xml.etree.ElementTree as ET
from typing import List, Sequence, Tuple

import numpy as np
import torch

import torch_cmtm as tc
from torch_cmtm.loaders.urdf import rpy_to_matrix

PANDA_URDF = "panda_description/urdf/panda.urdf"
PANDA_COLLISION_URDF = "panda_description/urdf/panda_collision.urdf"
EE_LINK = "panda_hand"
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
#: the usual "ready" posture: hand 0.59 m above the floor, 0.31 m in front of the base, pointing down
Q_HOME = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)


def robots_dir() -> str:
    """example-robot-data's ``robots`` folder (installed by the ``example-robot-data`` wheel beside
    Pinocchio); ``EXAMPLE_ROBOT_DATA_ROBOTS`` overrides it."""
    env = os.environ.get("EXAMPLE_ROBOT_DATA_ROBOTS")
    if env:
        return env
    cands = site.getsitepackages() + [site.getusersitepackages()]
    for sp in cands:
        p = os.path.join(sp, "cmeel.prefix", "share", "example-robot-data", "robots")
        if os.path.isdir(p):
            return p
    raise FileNotFoundError("example-robot-data's robots folder not found (pip install example-robot-data, or set "
                            "EXAMPLE_ROBOT_DATA_ROBOTS to the folder that holds panda_description/)")


def urdf_text(rel: str = PANDA_URDF, lock_fingers: bool = True, strip: Sequence[str] = ()) -> str:
    """The URDF ``rel`` (relative to :func:`robots_dir`) as XML text, finger joints made fixed, the child
    elements named in ``strip`` (e.g. ``("visual", "collision")``) and every ``<dynamics>`` removed from it."""
    root = ET.parse(os.path.join(robots_dir(), rel)).getroot()
    for j in root.iter("joint"):
        if lock_fingers and j.get("name") in FINGER_JOINTS:
            j.set("type", "fixed")
            for tag in ("limit", "axis", "dynamics", "mimic", "safety_controller"):
                for e in j.findall(tag):
                    j.remove(e)
        for e in j.findall("dynamics"):
            j.remove(e)
    for link in root.iter("link"):
        for tag in strip:
            for e in link.findall(tag):
                link.remove(e)
    return ET.tostring(root, encoding="unicode")


def load_panda(dtype: torch.dtype = torch.float64) -> tc.Model:
    """The 7-joint Panda (fingers locked) as a :class:`torch_cmtm.Model`."""
    return tc.load_urdf(urdf_text(PANDA_URDF), dtype=dtype)


def collision_capsules() -> List[Tuple[str, np.ndarray, np.ndarray, float]]:
    """The capsules of ``panda_collision.urdf``: ``(link, p0, p1, radius)`` with the end points in the link
    frame (each collision cylinder of that file is closed by a sphere at either end)."""
    root = ET.parse(os.path.join(robots_dir(), PANDA_COLLISION_URDF)).getroot()
    out = []
    for link in root.iter("link"):
        for c in link.findall("collision"):
            g = c.find("geometry")
            cyl = None if g is None else g.find("cylinder")
            if cyl is None:
                continue
            o = c.find("origin")
            xyz = np.zeros(3) if o is None else np.array([float(x) for x in o.get("xyz", "0 0 0").split()])
            rpy = np.zeros(3) if o is None else np.array([float(x) for x in o.get("rpy", "0 0 0").split()])
            axis = rpy_to_matrix(rpy)[:, 2]
            half = 0.5 * float(cyl.get("length"))
            out.append((link.get("name"), xyz - half * axis, xyz + half * axis, float(cyl.get("radius"))))
    return out


def link_spheres(links: Sequence[str] = None,
                 spacing: float = 1.0) -> List[Tuple[str, Tuple[float, float, float], float]]:
    """Spheres ``(link, offset, radius)`` filling the collision capsules of ``links`` (default: every link but
    the base ``panda_link0``): centres evenly along each capsule's axis, end points included, at most
    ``spacing * radius`` apart (the union then lies inside the capsule and misses at most
    ``r (1 - sqrt(1 - spacing^2 / 4))`` of its surface between two spheres: 13 % of r for spacing 1)."""
    out = []
    for name, p0, p1, r in collision_capsules():
        if (links is None and name == "panda_link0") or (links is not None and name not in links):
            continue
        n = max(1, math.ceil(float(np.linalg.norm(p1 - p0)) / (spacing * r))) + 1
        for s in np.linspace(0.0, 1.0, n):
            out.append((name, tuple(float(x) for x in (1 - s) * p0 + s * p1), r))
    return out
