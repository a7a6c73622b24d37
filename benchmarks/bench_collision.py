"""Collision distances on robot files, side by side with the reference in one run, one thread, float64:

a) Talos self-collision, every mesh pair the SRDF leaves (python-fcl BVH distances, one sample at a time)
   against Pinocchio's ``computeDistances`` (coal) on the same pairs, per sample;
b) gymnasium humanoid, floor and capsule self-collision distances (closed forms, batched over samples)
   against a loop of MuJoCo's ``mj_geomDistance`` over the same pairs, per sample.

Run: python benchmarks/bench_collision.py   (about a minute)
"""
from __future__ import annotations

import os
import sys
import warnings
import xml.etree.ElementTree as ET

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import torch_cmtm as tc  # noqa: E402
from common import best_of, erd_path, to_pin  # noqa: E402
from torch_cmtm.costs import Context, ObstacleDistance, SelfCollision  # noqa: E402


def talos(n: int = 3):
    import pinocchio as pin

    path = erd_path("talos_data/robots/talos_reduced.urdf")
    srdf = erd_path("talos_data/srdf/talos.srdf")
    robots = os.path.dirname(erd_path("talos_data"))
    m = tc.load_urdf(path, floating_base=True)
    geo = tc.load_collision_geometry(path, m, package_dirs=[robots])
    excl = [(e.get("link1"), e.get("link2")) for e in ET.parse(srdf).getroot().iter("disable_collisions")
            if e.get("link1") in m.link_index and e.get("link2") in m.link_index]
    sc = SelfCollision(m, geo, exclude=excl)
    pm = pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm = pin.buildGeomFromUrdf(pm, path, pin.COLLISION, [os.path.dirname(os.path.dirname(robots))])
    names = [pm.frames[go.parentFrame].name for go in gm.geometryObjects]
    for i, j in sc.pairs:  # the same pairs (one shape per link on Talos)
        gm.addCollisionPair(pin.CollisionPair(names.index(sc.shapes[i][0]), names.index(sc.shapes[j][0])))
    pd, gd = pm.createData(), gm.createData()
    g = torch.Generator().manual_seed(0)
    q = 0.3 * torch.randn(n, 1, m.nq, generator=g, dtype=torch.float64)
    qp = [to_pin(m, pm, q[s, 0].numpy())[0] for s in range(n)]
    ours = best_of(lambda: sc.distances(Context(m, q)), repeat=2) / n
    ref = best_of(lambda: [pin.computeDistances(pm, pd, gm, gd, x) for x in qp], repeat=2) / n
    d = sc.distances(Context(m, q[-1:]))[0, 0].numpy()
    dp = np.array([r.min_distance for r in gd.distanceResults])
    sep = (d > 1e-6) & (dp > 1e-6)
    print(f"a) Talos, {len(sc.pairs)} pairs: torch_cmtm {ours * 1e3:.0f} ms/sample, Pinocchio computeDistances "
          f"{ref * 1e3:.0f} ms/sample, ratio {ours / ref:.2f}x; |d - d_pin| on {sep.sum()} separated pairs "
          f"<= {np.abs(d - dp)[sep].max():.1e} m")


def humanoid(n: int = 512):
    import gymnasium
    import mujoco

    path = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", "humanoid.xml")
    mj = mujoco.MjModel.from_xml_path(path)
    m = tc.load_mjcf(mj)
    geo = tc.load_collision_geometry(mj, m)
    body = {k: v for k, v in geo.items() if k != "world"}
    od, sc = ObstacleDistance(m, body, geo["world"]), SelfCollision(m, body)
    smap = tc.MujocoStateMap(m, mj)
    rng = np.random.default_rng(0)
    qpos = np.tile(mj.qpos0, (n, 1))
    qpos[:, 7:] += rng.uniform(-1, 1, (n, mj.nq - 7))
    q = smap.q(qpos)[:, None]
    gid = [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, ob.name) for _, ob in od.shapes]
    pairs = [(gi, 0) for gi in gid] + [(gid[i], gid[j]) for i, j in sc.pairs]

    def ours():
        ctx = Context(m, q)
        return od.distances(ctx), sc.distances(ctx)

    data = mujoco.MjData(mj)
    ft = np.zeros(6)

    def ref():
        for s in range(n):
            data.qpos[:] = qpos[s]
            mujoco.mj_kinematics(mj, data)
            for a, b in pairs:
                mujoco.mj_geomDistance(mj, data, a, b, 10.0, ft)

    t_ours, t_ref = best_of(ours, repeat=3) / n, best_of(ref, repeat=3) / n
    print(f"b) humanoid, {len(pairs)} pairs (floor + capsules), batch {n}: torch_cmtm {t_ours * 1e6:.1f} us/sample, "
          f"mj_geomDistance loop {t_ref * 1e6:.1f} us/sample, ratio {t_ours / t_ref:.2f}x")


if __name__ == "__main__":
    torch.set_num_threads(1)
    talos()
    humanoid()
