"""Collision geometry of a robot file as link-frame shapes for the collision costs.

:func:`load_collision_geometry` reads

- URDF: every ``<collision>`` element of every link (``box``, ``cylinder``, ``sphere``, ``capsule`` (the
  ROS 2 extension), ``mesh`` with ``scale``), posed by its ``<origin>`` in the link frame. A cylinder or
  capsule's axis is the z axis of its origin frame; a box's ``size`` is its full extents. Pinocchio's
  ``<collision_checking>`` extension is honoured (``<capsule name=.../>``: that cylinder is a capsule;
  ``<convex name=.../>``: that mesh is its convex hull).
- MJCF (a path, the XML text or a ``mujoco.MjModel``): the geoms that collide (``contype`` or
  ``conaffinity`` non-zero; ``groups`` selects by ``group``), from the compiled model (``geom_size``,
  ``geom_pos``/``geom_quat`` in the body frame, mesh vertices after MuJoCo's own re-centering): sphere,
  capsule, box, cylinder, plane (a :class:`~torch_cmtm.costs.HalfSpace`), mesh (as its convex hull, which
  is what MuJoCo collides), ellipsoid (a clear error, or a mesh with ``ellipsoid="mesh"``).

Each shape is a :mod:`torch_cmtm.costs` shape in the frame of the link it belongs to (for a link merged
into a body by a fixed joint, the link's own frame), in a dict ``{link name: [shapes]}`` over every link
of the model (empty lists for links without geometry), ready for ``ObstacleDistance`` and
``SelfCollision``.

Mesh files are read by trimesh (STL, OBJ, and Collada ``.dae`` through pycollada) and found as Pinocchio
finds them: ``package://pkg/rest`` as ``<dir>/pkg/rest`` for each ``dir`` of ``package_dirs``, then of
``ROS_PACKAGE_PATH`` and ``AMENT_PREFIX_PATH`` (plus ``<dir>/share``); also as ``<dir>/rest`` when ``dir``
already ends with the leading folders of the path (so ``package://example-robot-data/robots/talos_data/...``
resolves with ``package_dirs=[".../example-robot-data/robots"]`` as well as with the ``share`` folder);
``file://`` paths as they are; relative paths against the URDF file's folder, then each package
directory. A mesh that cannot be found or read is a :class:`~torch_cmtm.ModelError` naming the file and
the link.
"""
from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from typing import Dict, Iterable, List, Optional, Sequence

import numpy as np

from ..costs.geometry import Box, Capsule, Cylinder, HalfSpace, Mesh, Obstacle, Sphere
from ..model import Model, ModelError
from .urdf import rpy_to_matrix

__all__ = ["load_collision_geometry", "resolve_mesh_path"]


# ---------------------------------------------------------------------------------------------- paths ---
def _search_dirs(package_dirs) -> List[str]:
    if package_dirs is None:
        dirs = []
    elif isinstance(package_dirs, (str, os.PathLike)):
        dirs = [os.fspath(package_dirs)]
    else:
        dirs = [os.fspath(d) for d in package_dirs]
    for var, sub in (("ROS_PACKAGE_PATH", ""), ("AMENT_PREFIX_PATH", "share")):
        for d in os.environ.get(var, "").split(os.pathsep):
            if d:
                dirs.append(os.path.join(d, sub) if sub else d)
    return dirs


def _under(d: str, rel: str) -> Optional[str]:
    """``d/rel``, or ``d/tail`` where ``d`` ends with the leading folders of ``rel``; None if absent."""
    p = os.path.join(d, rel)
    if os.path.isfile(p):
        return p
    head = [x for x in rel.split("/") if x]
    dparts = os.path.normpath(os.path.abspath(d)).split(os.sep)
    for k in range(min(len(head) - 1, len(dparts)), 0, -1):
        if dparts[-k:] == head[:k]:
            p = os.path.join(d, *head[k:])
            if os.path.isfile(p):
                return p
    return None


def resolve_mesh_path(filename: str, base_dir: Optional[str] = None, package_dirs=None) -> Optional[str]:
    """The file a URDF mesh ``filename`` refers to, or None (see the module docstring for the rules)."""
    dirs = _search_dirs(package_dirs)
    m = re.match(r"^([A-Za-z][A-Za-z0-9+.-]*)://(.*)$", filename)
    if m:
        scheme, rest = m.group(1), m.group(2)
        if scheme == "file":
            return rest if os.path.isfile(rest) else None
        if scheme not in ("package", "model"):
            return None
        rest = rest.lstrip("/")
        for d in dirs:
            p = _under(d, rest)
            if p is not None:
                return p
        return None
    if os.path.isabs(filename):
        return filename if os.path.isfile(filename) else None
    for d in ([base_dir] if base_dir else []) + dirs:
        p = os.path.join(d, filename)
        if os.path.isfile(p):
            return p
    return None


# ---------------------------------------------------------------------------------------------- meshes --
def _load_mesh(path: str, scale, where: str, cache: Dict[str, object]):
    import trimesh

    tm = cache.get(path)
    if tm is None:
        try:
            tm = trimesh.load(path, force="mesh", process=False)
        except Exception as e:  # noqa: BLE001 - trimesh raises assorted types per format
            hint = ""
            if path.lower().endswith(".dae"):
                try:
                    import collada  # noqa: F401
                except ImportError:
                    hint = " (Collada .dae files need pycollada: pip install pycollada)"
            raise ModelError(f"load_collision_geometry: cannot read mesh {path!r} of {where}: "
                             f"{type(e).__name__}: {e}{hint}") from None
        if not isinstance(tm, trimesh.Trimesh) or len(tm.faces) == 0:
            raise ModelError(f"load_collision_geometry: mesh {path!r} of {where} has no triangles")
        cache[path] = tm
    V = np.asarray(tm.vertices, dtype=np.float64) * scale
    F = np.asarray(tm.faces, dtype=np.int64)
    if np.prod(np.sign(scale)) < 0:  # a mirroring scale flips the faces' orientation
        F = F[:, ::-1]
    return trimesh.Trimesh(V, F, process=True)


def _mesh_shape(tm, name: str) -> Mesh:
    ob = Mesh(tm, signed=bool(tm.is_watertight))
    ob.name = name
    return ob


# ------------------------------------------------------------------------------------------------ URDF --
def _floats(text: Optional[str], n: int, what: str, default=None) -> np.ndarray:
    if text is None:
        if default is None:
            raise ModelError(f"load_collision_geometry: {what} is missing")
        return np.asarray(default, dtype=np.float64)
    try:
        v = np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError:
        raise ModelError(f"load_collision_geometry: {what} = {text!r} is not {n} numbers") from None
    if v.shape != (n,) or not np.isfinite(v).all():
        raise ModelError(f"load_collision_geometry: {what} = {text!r} is not {n} finite numbers")
    return v


def _positive(el, attr: str, what: str) -> float:
    v = _floats(el.get(attr), 1, f"{what} {attr}")[0]
    if v <= 0:
        raise ModelError(f"load_collision_geometry: {what} {attr} must be > 0, got {v}")
    return float(v)


def _read_xml(path_or_xml):
    """(root element, file path or None) of URDF or MJCF input (path, str or bytes)."""
    if isinstance(path_or_xml, bytes):
        data, path = path_or_xml, None
    elif isinstance(path_or_xml, (str, os.PathLike)):
        s = os.fspath(path_or_xml)
        if s.lstrip("\ufeff \t\r\n").startswith("<"):
            data, path = s.lstrip("\ufeff").encode("utf-8"), None
            data = re.sub(rb"^\s*<\?xml[^>]*\?>", b"", data, count=1)  # the text is already decoded
        else:
            if not os.path.isfile(s):
                raise FileNotFoundError(f"load_collision_geometry: no such file {s!r} (pass a path or the XML text)")
            with open(s, "rb") as fh:
                data, path = fh.read(), s
    else:
        raise TypeError(f"load_collision_geometry: expected a path, XML text, bytes or mujoco.MjModel, got "
                        f"{type(path_or_xml).__name__}")
    try:
        return ET.fromstring(data), path
    except ET.ParseError as e:
        raise ModelError(f"load_collision_geometry: malformed XML in {path or 'XML text'}: {e}") from None


def _urdf_shapes(root, path, model: Model, package_dirs) -> Dict[str, List[Obstacle]]:
    out: Dict[str, List[Obstacle]] = {n: [] for n in model.link_names}
    base_dir = os.path.dirname(os.path.abspath(path)) if path else None
    cache: Dict[str, object] = {}
    for link in root.findall("link"):
        lname = link.get("name")
        cols = link.findall("collision")
        if not cols:
            continue
        if lname not in out:
            raise ValueError(f"load_collision_geometry: link {lname!r} of the file is not a link of model "
                             f"{model.name!r} (links: {', '.join(model.link_names)}); pass the model loaded from "
                             "this file")
        # Pinocchio's extension: <collision_checking><capsule name="c"/><convex name="m"/></collision_checking>
        # turns the cylinder named c into a capsule and the mesh named m into its convex hull
        as_capsule, as_convex = set(), set()
        for cc in link.findall("collision_checking"):
            as_capsule |= {e.get("name") for e in cc.findall("capsule")}
            as_convex |= {e.get("name") for e in cc.findall("convex")}
        for k, col in enumerate(cols):
            cname = col.get("name")
            where = f"link {lname!r} (collision {k}{', ' + repr(col.get('name')) if col.get('name') else ''})"
            o = col.find("origin")
            R = rpy_to_matrix(_floats(None if o is None else o.get("rpy"), 3, f"{where} origin rpy", (0, 0, 0)))
            p = _floats(None if o is None else o.get("xyz"), 3, f"{where} origin xyz", (0, 0, 0))
            geo = col.find("geometry")
            kids = [] if geo is None else list(geo)
            kids = [c for c in kids if isinstance(c.tag, str)]
            if len(kids) != 1:
                raise ModelError(f"load_collision_geometry: {where} must have one <geometry> with one shape, "
                                 f"found {len(kids)}")
            g = kids[0]
            if g.tag == "box":
                size = _floats(g.get("size"), 3, f"{where} box size")
                if (size <= 0).any():
                    raise ModelError(f"load_collision_geometry: {where} box size must be > 0, got {size.tolist()}")
                ob = Box(p, size / 2, R)
            elif g.tag == "sphere":
                ob = Sphere(p, _positive(g, "radius", f"{where} sphere"))
            elif g.tag in ("cylinder", "capsule"):
                r, L = _positive(g, "radius", f"{where} {g.tag}"), _positive(g, "length", f"{where} {g.tag}")
                a, b = p - R[:, 2] * L / 2, p + R[:, 2] * L / 2
                capsule = g.tag == "capsule" or (cname is not None and cname in as_capsule)
                ob = Capsule(a, b, r) if capsule else Cylinder(a, b, r)
            elif g.tag == "mesh":
                fn = g.get("filename")
                if not fn:
                    raise ModelError(f"load_collision_geometry: {where} mesh has no filename")
                scale = _floats(g.get("scale"), 3, f"{where} mesh scale", (1, 1, 1))
                if (scale == 0).any():
                    raise ModelError(f"load_collision_geometry: {where} mesh scale has a zero: {scale.tolist()}")
                f = resolve_mesh_path(fn, base_dir, package_dirs)
                if f is None:
                    dirs = _search_dirs(package_dirs)
                    raise ModelError(f"load_collision_geometry: mesh {fn!r} of {where} not found (searched "
                                     f"{'the URDF folder ' + repr(base_dir) + ', ' if base_dir else ''}package dirs "
                                     f"{dirs or 'none: pass package_dirs'})")
                tm = _load_mesh(f, scale, where, cache)
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, p
                tm.apply_transform(T)
                if cname is not None and cname in as_convex:
                    tm = tm.convex_hull
                ob = _mesh_shape(tm, f)
            else:
                raise ModelError(f"load_collision_geometry: {where} has unsupported geometry <{g.tag}> "
                                 "(supported: box, cylinder, sphere, capsule, mesh)")
            if ob.name is None:
                ob.name = f"{lname}_{k}"
            out[lname].append(ob)
    return out


# ------------------------------------------------------------------------------------------------ MJCF --
def _mjcf_shapes(mj, model: Model, groups: Optional[Iterable[int]], ellipsoid: str) -> Dict[str, List[Obstacle]]:
    import mujoco
    import trimesh

    from .. import so3
    from .mjcf import _names
    import torch

    bnames, _, _ = _names(mujoco, mj)
    out: Dict[str, List[Obstacle]] = {n: [] for n in model.link_names}
    G = mujoco.mjtGeom
    keep = None if groups is None else {int(g) for g in groups}
    for g in range(mj.ngeom):
        if mj.geom_contype[g] == 0 and mj.geom_conaffinity[g] == 0:
            continue
        if keep is not None and int(mj.geom_group[g]) not in keep:
            continue
        body = bnames[int(mj.geom_bodyid[g])]
        gname = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
        where = f"geom {gname!r} of body {body!r}"
        if body not in out:
            raise ValueError(f"load_collision_geometry: body {body!r} is not a link of model {model.name!r}; pass "
                             "the model loaded from this MJCF")
        t = int(mj.geom_type[g])
        size = np.asarray(mj.geom_size[g], dtype=np.float64)
        p = np.asarray(mj.geom_pos[g], dtype=np.float64)
        R = so3.quat_to_matrix(torch.as_tensor(np.asarray(mj.geom_quat[g], dtype=np.float64))).numpy()
        if t == G.mjGEOM_SPHERE:
            ob = Sphere(p, size[0])
        elif t in (G.mjGEOM_CAPSULE, G.mjGEOM_CYLINDER):
            a, b = p - R[:, 2] * size[1], p + R[:, 2] * size[1]
            ob = Capsule(a, b, size[0]) if t == G.mjGEOM_CAPSULE else Cylinder(a, b, size[0])
        elif t == G.mjGEOM_BOX:
            ob = Box(p, size, R)
        elif t == G.mjGEOM_PLANE:
            ob = HalfSpace(R[:, 2], float(R[:, 2] @ p))
        elif t == G.mjGEOM_MESH:
            mid = int(mj.geom_dataid[g])
            va, vn = int(mj.mesh_vertadr[mid]), int(mj.mesh_vertnum[mid])
            fa, fn = int(mj.mesh_faceadr[mid]), int(mj.mesh_facenum[mid])
            V = np.asarray(mj.mesh_vert[va:va + vn], dtype=np.float64) @ R.T + p
            hull = trimesh.Trimesh(V, np.asarray(mj.mesh_face[fa:fa + fn], dtype=np.int64)).convex_hull
            ob = Mesh(hull, signed=True)
        elif t == G.mjGEOM_ELLIPSOID:
            if ellipsoid != "mesh":
                raise ModelError(f"load_collision_geometry: {where} is an ellipsoid, which the collision costs do "
                                 "not model exactly; pass ellipsoid='mesh' for a 642-vertex mesh of it")
            sph = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
            ob = Mesh(trimesh.Trimesh(sph.vertices * size @ R.T + p, sph.faces), signed=True)
        else:
            kind = {int(G.mjGEOM_HFIELD): "hfield", int(G.mjGEOM_SDF): "sdf"}.get(t, f"type {t}")
            raise ModelError(f"load_collision_geometry: {where} has unsupported geometry {kind} (supported: "
                             "sphere, capsule, box, cylinder, plane, mesh, ellipsoid as a mesh); leave it out "
                             "with groups=... or contype/conaffinity 0")
        ob.name = gname
        out[body].append(ob)
    return out


# ------------------------------------------------------------------------------------------------- API --
def load_collision_geometry(path_or_xml, model: Model, package_dirs: Optional[Sequence[str]] = None,
                            groups: Optional[Iterable[int]] = None,
                            ellipsoid: str = "error") -> Dict[str, List[Obstacle]]:
    """Collision shapes of a URDF or MJCF robot, per link of ``model``, posed in the link frames.

    Args:
        path_or_xml: a URDF or MJCF file (path), its XML text (``str``, with or without a declaration or
            BOM, or ``bytes``), or a ``mujoco.MjModel``.
        model: the :class:`~torch_cmtm.Model` loaded from the same file (its ``link_names`` name the links).
        package_dirs: folders that contain packages, for ``package://`` mesh paths (after them,
            ``ROS_PACKAGE_PATH`` and ``AMENT_PREFIX_PATH`` are searched, as Pinocchio does).
        groups: MJCF only: keep the colliding geoms whose ``group`` is in ``groups`` (default: all).
        ellipsoid: MJCF only: ``"error"`` (default) or ``"mesh"`` (an ellipsoid geom as a 642-vertex mesh,
            inscribed, within 1 % of the radii).

    Returns:
        ``{link name: [shapes]}`` for every link of ``model``, in ``model.link_names`` order: Sphere,
        Capsule, Box, Cylinder, Mesh (``signed`` when watertight), HalfSpace, with ``name`` set to the mesh
        file, the MJCF geom name or ``<link>_<k>``.

    Raises:
        FileNotFoundError: the robot file does not exist.
        ModelError: malformed XML or collision element, unsupported geometry, a mesh file not found or not
            readable (naming the file and the link).
        ValueError: a link of the file that ``model`` does not have.
    """
    if not isinstance(model, Model):
        raise TypeError(f"load_collision_geometry: model must be a torch_cmtm.Model, got {type(model).__name__}")
    if ellipsoid not in ("error", "mesh"):
        raise ValueError(f"load_collision_geometry: ellipsoid must be 'error' or 'mesh', got {ellipsoid!r}")
    try:
        import mujoco
    except ImportError:  # pragma: no cover - mujoco is a dependency
        mujoco = None
    if mujoco is not None and isinstance(path_or_xml, mujoco.MjModel):
        return _mjcf_shapes(path_or_xml, model, groups, ellipsoid)
    root, path = _read_xml(path_or_xml)
    if root.tag == "robot":
        return _urdf_shapes(root, path, model, package_dirs)
    if root.tag == "mujoco":
        from .mjcf import compile_mjcf

        src = path_or_xml
        if isinstance(src, bytes):  # MuJoCo compiles text or paths
            src = src.decode("utf-8-sig")
        return _mjcf_shapes(compile_mjcf(src), model, groups, ellipsoid)
    raise ModelError(f"load_collision_geometry: {path or 'XML text'} is neither URDF (<robot>) nor MJCF "
                     f"(<mujoco>): root element <{root.tag}>")
