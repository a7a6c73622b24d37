"""The speed targets of the kernels, side by side in one run (one thread unless stated, the same states for
every method). Each row prints torch_cmtm's time, the reference's and the ratio (< 1: torch_cmtm is faster).

(a) Talos (floating base, nv = 38), batch 512, float64:
    ``inverse_dynamics`` vs Pinocchio's C++ batch ``rneaInParallel(1, ModelPool, ...)``;
    ``inverse_dynamics`` + backward of ``(tau**2).sum()`` vs a ``computeRNEADerivatives`` loop;
    ``inverse_dynamics_jacobians`` vs a ``computeRNEADerivatives`` loop;
    float32 vs float64 for the same calls (measured alternately);
(b) Panda, batch 1: one ``inverse_dynamics`` call (microseconds per call) vs ``pin.rnea``;
(c) KUKA iiwa 14 (``models/kuka_iiwa.urdf``, 7 revolute joints), batch 1000: ``forward_kinematics`` with
    grad + backward of a loss on every link position, vs pytorch_kinematics' ``forward_kinematics`` +
    backward of the same loss.

Also prints the floating-point rate of each Talos kernel (flop counts of one state, counted by hand in the
kernels' inner loops; see the README) next to the core's peak.

Run: python benchmarks/bench_targets.py [--repeat 5]   (about a minute)
"""
from __future__ import annotations

import argparse
import os

import numpy as np
import torch

import common  # noqa: F401  (the shared helpers; the script folder is on sys.path)
import torch_cmtm as tc  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
KUKA = os.path.join(os.path.dirname(HERE), "models", "kuka_iiwa.urdf")



def flops(m) -> dict:
    """Floating-point operations of one state, counted by hand from the kernels' inner loops (an estimate,
    within ~10 %): rnea ~380 per body (joint transform, motion, inertial force, force balance, K^T); the
    VJP adds ~670 per body (cotangent sweep forward, state sweep backward); the full Jacobians add ~820
    per body (world inertia terms of G), ~850 per dof (its columns) and ~90 per pair of dofs (j, k) with j
    in the subtree of k's body (the row-column products of Eq. 32)."""
    end = list(range(1, m.nb + 1))
    for b in range(m.nb - 1, -1, -1):
        if m.parent[b] >= 0:
            end[m.parent[b]] = max(end[m.parent[b]], end[b])
    pairs = sum(m.nqj[b] * sum(m.nqj[c] for c in range(b, end[b])) for b in range(m.nb))
    rnea = 380.0 * m.nb
    return {"rnea": rnea, "vjp": rnea + 670.0 * m.nb, "jacobians": rnea + 820.0 * m.nb + 850.0 * m.nv + 90.0 * pairs}


PEAK = {torch.float64: 83.2, torch.float32: 166.4}  # GFlop/s of one core: 2.6 GHz x 2 AVX-512 FMA x 8 / 16 lanes


def _grad_cost(m, q, qd, qdd):
    x = [t.clone().requires_grad_(True) for t in (q, qd, qdd)]
    (tc.inverse_dynamics(m, *x) ** 2).sum().backward()
    return x[0].grad


def talos(repeat: int):
    import pinocchio as pin

    B = 512
    m, pm = common.load_pair("talos")
    pd = pm.createData()
    q, qd, qdd = common.random_states(m, B, seed=0)
    qp, vp, ap = common.to_pinocchio(m, pm, q, qd, qdd)
    pool = pin.ModelPool(pm, 1)
    Q, V, A = (np.asfortranarray(x.T) for x in (qp, vp, ap))
    P = common.v_perm(m, pm)
    tau_pin = pin.rneaInParallel(1, pool, Q, V, A)
    with torch.no_grad():
        tau = tc.inverse_dynamics(m, q, qd, qdd)
    err = float(np.abs(tau.numpy() - tau_pin.T[:, P]).max() / np.abs(tau_pin).max())

    def pin_der():
        for i in range(B):
            pin.computeRNEADerivatives(pm, pd, qp[i], vp[i], ap[i])

    t_pin_par = common.best_of(lambda: pin.rneaInParallel(1, pool, Q, V, A), repeat, 4) / B
    t_pin_der = common.best_of(pin_der, repeat, 1) / B
    # each call in float64 and float32 measured alternately (the pairs see the same machine load)
    s64, s32 = (tuple(x.to(dt) for x in (q, qd, qdd)) for dt in (torch.float64, torch.float32))
    i64, i32 = (t / B for t in common.best_alternately([lambda: tc.inverse_dynamics(m, *s64),
                                                        lambda: tc.inverse_dynamics(m, *s32)], 6 * repeat, 8))
    v64, v32 = (t / B for t in common.best_alternately([lambda: _grad_cost(m, *s64), lambda: _grad_cost(m, *s32)],
                                                       6 * repeat, 4))
    j64, j32 = (t / B for t in common.best_alternately([lambda: tc.inverse_dynamics_jacobians(m, *s64),
                                                        lambda: tc.inverse_dynamics_jacobians(m, *s32)],
                                                       8 * repeat, 1))
    FLOPS = flops(m)
    print(f"(a) Talos nv={m.nv}, batch {B}, 1 thread; |tau - rneaInParallel| / |tau| = {err:.1e}; flops per "
          f"state: rnea {FLOPS['rnea']:.0f}, forward + VJP {FLOPS['vjp']:.0f}, Jacobians {FLOPS['jacobians']:.0f}; "
          f"core peak {PEAK[torch.float64]:.0f} GFlop/s (float64)")
    print(f"  {'what':<52} {'torch_cmtm us':>13} {'reference us':>13} {'ratio':>7} {'GFlop/s':>8}")
    line = lambda name, a, b, fl: print(f"  {name:<52} {a * 1e6:13.3f} {b * 1e6:13.3f} {a / b:7.3f} "
                                        f"{fl / a * 1e-9:8.1f}")
    line("inverse_dynamics vs rneaInParallel(1)", i64, t_pin_par, FLOPS["rnea"])
    line("forward + VJP vs computeRNEADerivatives loop", v64, t_pin_der, FLOPS["vjp"])
    line("full torque Jacobians vs computeRNEADerivatives loop", j64, t_pin_der, FLOPS["jacobians"])
    print("  float32 vs float64 (same call):            float32 us   float64 us  speed-up")
    for name, a, b in (("inverse_dynamics", i32, i64), ("forward + VJP", v32, v64), ("full Jacobians", j32, j64)):
        print(f"  {name:<40} {a * 1e6:12.3f} {b * 1e6:12.3f} {b / a:8.2f}x")


def panda_batch1(repeat: int):
    import pinocchio as pin

    m, pm = common.load_pair("panda")
    pd = pm.createData()
    q, qd, qdd = (x[0] for x in common.random_states(m, 1, seed=3))
    qp, vp, ap = (x[0] for x in common.to_pinocchio(m, pm, q[None], qd[None], qdd[None]))
    t_ours = common.best_of(lambda: tc.inverse_dynamics(m, q, qd, qdd), repeat, 2000)
    t_pin = common.best_of(lambda: pin.rnea(pm, pd, qp, vp, ap), repeat, 2000)
    print(f"(b) Panda, one state per call: inverse_dynamics {t_ours * 1e6:.2f} us, pin.rnea {t_pin * 1e6:.2f} us "
          f"({t_ours / t_pin:.1f}x)")


def kuka_fk(repeat: int, B: int = 1000):
    import pytorch_kinematics as pk

    m = tc.load_urdf(KUKA)
    chain = pk.build_chain_from_urdf(open(KUKA, "rb").read()).to(dtype=torch.float64)
    names = chain.get_joint_parameter_names()
    assert names == m.joint_names, (names, m.joint_names)
    g = torch.Generator().manual_seed(0)
    q0 = torch.rand(B, m.nq, generator=g, dtype=torch.float64) * 4 - 2
    W = torch.randn(len(m.link_names), 3, generator=g, dtype=torch.float64)

    def ours():
        q = q0.clone().requires_grad_(True)
        (tc.forward_kinematics(m, q).p * W).sum().backward()
        return q.grad

    def theirs():
        q = q0.clone().requires_grad_(True)
        fk = chain.forward_kinematics(q)
        sum((fk[n].get_matrix()[:, :3, 3] * W[i]).sum() for i, n in enumerate(m.link_names)).backward()
        return q.grad

    err = float((ours() - theirs()).abs().max())
    t_ours = common.best_of(ours, repeat, 1)
    t_pk = common.best_of(theirs, repeat, 1)
    print(f"(c) KUKA iiwa, batch {B}: forward_kinematics + backward {t_ours * 1e3:.3f} ms, pytorch_kinematics "
          f"{t_pk * 1e3:.3f} ms, ratio {t_ours / t_pk:.3f}x (max |grad difference| {err:.1e})")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--only", nargs="*", default=["talos", "panda", "kuka"])
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()}); "
          f"{common.backend_name(torch.zeros(1))}")
    if "talos" in args.only:
        talos(args.repeat)
    if "panda" in args.only:
        panda_batch1(args.repeat)
    if "kuka" in args.only:
        kuka_fk(args.repeat)


if __name__ == "__main__":
    main()
