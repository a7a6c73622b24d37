"""Random MJCF kinematic trees for oracle tests (MuJoCo, Pinocchio).

``random_mjcf_tree`` writes a branching tree with random body poses, random physically valid inertias
(explicit ``<inertial>``: ``fullinertia`` or ``diaginertia`` + ``quat``), random joint axes, anchors
(``pos``) and ``ref`` offsets, sometimes two joints in one body, sometimes a body welded to its parent
(no joint), named sites, nonzero gravity; armature, damping, stiffness and friction loss are all 0 and
contacts are off, so that ``mj_inverse`` with constraints disabled is rigid-body inverse dynamics.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["random_mjcf_tree", "random_inertia"]

_NDOF = {"ball": 3, "hinge": 1, "slide": 1}


def _f(x) -> str:
    return " ".join(f"{float(v):.17g}" for v in np.ravel(x))


def _unit(rng, n=3):
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


def random_inertia(rng, mass: float) -> np.ndarray:
    """Rotational inertia about the CoM of a random cloud of point masses plus a small isotropic part:
    positive definite and satisfying the triangle inequality by construction."""
    w = rng.uniform(0.2, 1.0, size=8)
    w = mass * w / w.sum()
    r = rng.normal(scale=rng.uniform(0.03, 0.2, size=3), size=(8, 3))
    r = r - (w[:, None] * r).sum(0) / w.sum()
    I = sum(wi * (ri @ ri * np.eye(3) - np.outer(ri, ri)) for wi, ri in zip(w, r))
    return I + 1e-3 * mass * np.eye(3)


def random_mjcf_tree(seed: int, n_bodies: int, joint_types: Sequence[str] = ("ball", "hinge", "slide"),
                     floating: bool = False, multi_joint: bool = True, joint_pos: bool = True) -> str:
    """MJCF text of a random tree with ``n_bodies`` bodies (named ``b1``.., joints ``j<body>_<k>``).

    ``floating``: ``b1`` is the only top-level body and has a free joint; otherwise bodies hang off
    the world or earlier bodies at random (several top-level bodies possible). ``multi_joint``: about a
    quarter of the bodies get two joints (up to 6 dofs). ``joint_pos``: random joint anchors. About one
    body in seven is welded to its parent (no joint).
    """
    for t in joint_types:
        if t not in _NDOF:
            raise ValueError(f"random_mjcf_tree: unknown joint type {t!r} (use {sorted(_NDOF)})")
    if n_bodies < 1:
        raise ValueError("random_mjcf_tree: n_bodies must be >= 1")
    rng = np.random.default_rng(seed)
    g = rng.normal(size=3) * 2.0 + np.array([0.0, 0.0, -9.81])
    lines = [f'<mujoco model="random_tree_{seed}">',
             '  <compiler angle="radian" inertiafromgeom="false"/>',
             f'  <option gravity="{_f(g)}"/>',
             '  <default>',
             '    <joint armature="0" damping="0" stiffness="0" frictionloss="0"/>',
             '    <geom contype="0" conaffinity="0" type="sphere" size="0.03"/>',
             '  </default>',
             '  <worldbody>']
    children = {i: [] for i in range(n_bodies + 1)}
    for i in range(1, n_bodies + 1):
        if floating:
            par = 0 if i == 1 else int(rng.integers(1, i))
        else:
            par = int(rng.integers(0, i)) if rng.uniform() < 0.8 else i - 1
        children[par].append(i)

    def body(i, depth):
        ind = "  " * (depth + 2)
        pos = rng.uniform(-0.4, 0.4, size=3)
        quat = _unit(rng, 4)
        out = [f'{ind}<body name="b{i}" pos="{_f(pos)}" quat="{_f(quat)}">']
        mass = rng.uniform(0.3, 3.0)
        com = rng.uniform(-0.15, 0.15, size=3)
        I = random_inertia(rng, mass)
        if rng.uniform() < 0.5:
            out.append(f'{ind}  <inertial pos="{_f(com)}" mass="{mass:.17g}" '
                       f'fullinertia="{_f([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])}"/>')
        else:
            ev, U = np.linalg.eigh(I)
            if np.linalg.det(U) < 0:
                U[:, 0] = -U[:, 0]
            from scipy.spatial.transform import Rotation

            xyzw = Rotation.from_matrix(U).as_quat()
            out.append(f'{ind}  <inertial pos="{_f(com)}" mass="{mass:.17g}" '
                       f'quat="{_f([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])}" diaginertia="{_f(ev)}"/>')
        if floating and i == 1:
            out.append(f'{ind}  <freejoint name="j1_free"/>')
        elif rng.uniform() >= 1 / 7:
            nj = 2 if (multi_joint and rng.uniform() < 0.25) else 1
            prev = None
            for k in range(nj):
                # MuJoCo refuses a rotation (ball/hinge) after a ball joint in the same body
                allowed = [t for t in joint_types if prev != "ball" or t == "slide"]
                if not allowed:
                    break
                t = prev = str(rng.choice(allowed))
                attrs = f'name="j{i}_{k}" type="{t}"'
                if t != "ball":
                    attrs += f' axis="{_f(_unit(rng))}"'
                    if rng.uniform() < 0.3:
                        attrs += f' ref="{rng.uniform(-1, 1):.17g}"'
                if joint_pos and rng.uniform() < 0.7:
                    attrs += f' pos="{_f(rng.uniform(-0.2, 0.2, size=3))}"'
                out.append(f'{ind}  <joint {attrs}/>')
        out.append(f'{ind}  <geom pos="{_f(com)}"/>')
        if rng.uniform() < 0.3:
            out.append(f'{ind}  <site name="s{i}" pos="{_f(rng.uniform(-0.2, 0.2, size=3))}" '
                       f'quat="{_f(_unit(rng, 4))}"/>')
        for c in children[i]:
            out.extend(body(c, depth + 1))
        out.append(f'{ind}</body>')
        return out

    for c in children[0]:
        lines.extend(body(c, 0))
    lines += ['  </worldbody>', '</mujoco>']
    return "\n".join(lines) + "\n"
