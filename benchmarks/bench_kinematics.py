"""Kinematics against pytorch_kinematics on Panda (anchor: pk.jacobian, batch 1000, 3.3 ms here), one thread,
float64, the same joint angles for both: end-effector geometric Jacobian and forward kinematics of every link.

Run: python benchmarks/bench_kinematics.py   (a few seconds)
"""
from __future__ import annotations

import torch

import torch_cmtm as tc
from common import best_of, erd_path, random_states


def main(batch: int = 1000):
    import pytorch_kinematics as pk
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core as xmlr_core

    xmlr_core.on_error = lambda msg: None  # Panda's vendor tags
    torch.set_num_threads(1)
    path = erd_path("panda_description/urdf/panda.urdf")
    m = tc.load_urdf(path)
    chain = pk.build_serial_chain_from_urdf(open(path, "rb").read(), "panda_link8").to(dtype=torch.float64)
    full = pk.build_chain_from_urdf(open(path, "rb").read()).to(dtype=torch.float64)
    q = random_states(m, batch, seed=0, dtype=torch.float64)[0]
    idx = [m.q_slice(n).start for n in chain.get_joint_parameter_names()]
    idx_full = [m.q_slice(n).start for n in full.get_joint_parameter_names()]
    qs, qf = q[:, idx].contiguous(), q[:, idx_full].contiguous()
    err = float((tc.link_jacobian(m, q, "panda_link8")[..., idx] - chain.jacobian(qs)).abs().max())
    rows = [
        ("end-effector Jacobian: torch_cmtm.link_jacobian", best_of(lambda: tc.link_jacobian(m, q, "panda_link8"), 7, 1)),
        ("end-effector Jacobian: pytorch_kinematics jacobian", best_of(lambda: chain.jacobian(qs), 7, 1)),
        ("FK of every link: torch_cmtm.forward_kinematics", best_of(lambda: tc.forward_kinematics(m, q), 7, 1)),
        ("FK of every link: pytorch_kinematics forward_kinematics", best_of(lambda: full.forward_kinematics(qf), 7, 1)),
        ("FK + velocities + accelerations: torch_cmtm", best_of(lambda: tc.forward_kinematics(m, q, q * 0.1, q * 0.2), 7, 1)),
    ]
    print(f"Panda, batch {batch}, float64, 1 thread, C++ extension: {tc.backend.uses_cpp(q)}; "
          f"max |J - J_pk| = {err:.1e}")
    print(f"{'what':<60} {'ms/batch':>9}")
    for name, t in rows:
        print(f"{name:<60} {t * 1e3:9.3f}")
    print(f"ratio link_jacobian / pk.jacobian: {rows[0][1] / rows[1][1]:.2f}x; "
          f"FK / pk FK: {rows[2][1] / rows[3][1]:.2f}x")


if __name__ == "__main__":
    main()
