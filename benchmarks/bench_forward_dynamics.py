"""Forward-dynamics benchmarks on Talos (floating base, nv = 38), float64, batch 512, one thread, the same
random states for every method, side by side in one run (ratios are what matter on a shared machine):

(a) ``forward_dynamics`` (C++ articulated-body algorithm) vs a Python loop of ``pinocchio.aba``;
(b) ``forward_dynamics_jacobians`` (fused C++: ABA, the paper's torque Jacobians, sparse LTDL solves) vs
    a loop of ``pinocchio.computeABADerivatives``;
(c) ``forward_dynamics`` + backward of ``(qdd**2).sum()`` w.r.t. (q, qd, tau) (analytic VJP: one M^-1
    solve, one inverse-dynamics VJP) vs the same ``computeABADerivatives`` loop, and vs the autograd twin;
(d) ``mass_matrix_inverse`` (CRBA + sparse LTDL) vs CRBA + ``torch.cholesky_inverse`` vs a loop of
    ``pinocchio.computeMinverse``.

Times are the thread's CPU time (``--wall`` for wall-clock time), best of several runs, f and g measured
alternately. Run: python benchmarks/bench_forward_dynamics.py [--repeat 3] [--wall]   (about a minute per
repeat)
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))

import common  # noqa: E402  (the shared timing helpers; the script folder is on sys.path)
import torch_cmtm as tc  # noqa: E402
from torch_cmtm import backend  # noqa: E402

import oracles  # noqa: E402

B = 512


# The clock: CPU time of this (single) thread by default. On a machine shared with other jobs the wall
# time of a multi-millisecond call includes the time slices the scheduler gives to them; the thread's CPU
# time does not (caches and memory bandwidth are still shared). --wall uses time.perf_counter instead.
CLOCK = time.thread_time


def paired(f, g, reps=7):
    """Best times of ``f`` and ``g`` measured alternately (f, g, f, g, ...): on a loaded machine both see
    the same load, so their ratio is steadier than that of two separate best-of runs."""
    return tuple(common.best_alternately([f, g], reps, 1, clock=CLOCK))


def best(f, reps=5):
    return common.best_of(f, reps, 1, clock=CLOCK)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1, help="run everything this many times (ranges)")
    ap.add_argument("--wall", action="store_true", help="wall-clock time instead of the thread's CPU time")
    args = ap.parse_args()
    global CLOCK
    if args.wall:
        CLOCK = time.perf_counter
    torch.set_num_threads(1)
    import pinocchio as pin

    m, pm = oracles.load_pair("talos")
    pd = pm.createData()
    qn, qdn, taun = oracles.random_state(m, B, seed=0)
    q, qd, tau = (torch.tensor(x) for x in (qn, qdn, taun))
    P = oracles.v_perm(m, pm)
    pst = []
    for i in range(B):
        qp, vp, _ = oracles.to_pin(m, pm, qn[i], qdn[i])
        tp = np.zeros(pm.nv)
        tp[P] = taun[i]
        pst.append((qp, vp, tp))
    print(f"Talos floating base: nb={m.nb}, nv={m.nv}, float64, batch {B}, threads 1, "
          f"C++ extension: {backend.uses_cpp(q)}; clock: {'wall' if args.wall else 'thread CPU time'}")

    def pin_aba():
        for a, v, t in pst:
            pin.aba(pm, pd, a, v, t)

    def pin_abad():
        for a, v, t in pst:
            pin.computeABADerivatives(pm, pd, a, v, t)

    def pin_minv():
        for a, _, _ in pst:
            pin.computeMinverse(pm, pd, a)

    def grad_once():
        x = [t.clone().requires_grad_(True) for t in (q, qd, tau)]
        (tc.forward_dynamics(m, *x) ** 2).sum().backward()
        return [t.grad for t in x]

    def twin():
        with tc.gradient_mode("autograd"):
            return grad_once()

    # agreement on a few states (the test suite checks this properly)
    qdd = tc.forward_dynamics(m, q, qd, tau)
    J = tc.forward_dynamics_jacobians(m, q[:3], qd[:3], tau[:3])
    err = 0.0
    for i in range(3):
        a, v, t = pst[i]
        ref = pin.aba(pm, pd, a, v, t)[P]
        err = max(err, np.abs(qdd[i].numpy() - ref).max() / np.abs(ref).max())
        dq, dv, Mi = (x.copy() for x in pin.computeABADerivatives(pm, pd, a, v, t))
        Mi = np.triu(Mi) + np.triu(Mi, 1).T  # Pinocchio fills the upper triangle
        for ours, theirs in zip(J, (dq, dv, Mi)):
            theirs = theirs[np.ix_(P, P)]
            err = max(err, np.abs(ours[i].numpy() - theirs).max() / np.abs(theirs).max())
    ga, gt = grad_once(), twin()
    e_twin = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(ga, gt))
    print(f"max relative difference to Pinocchio (aba, ABA derivatives; 3 states): {err:.1e}; "
          f"analytic vs twin gradients: {e_twin:.1e}")

    rows = {k: [] for k in ("a", "b", "c", "twin", "d_ltdl", "d_chol", "d_pin", "aba_pin", "abad_pin")}
    for r in range(args.repeat):
        us = lambda t: t / B * 1e6
        t_fd, t_aba = map(us, paired(lambda: tc.forward_dynamics(m, q, qd, tau), pin_aba))
        t_jac, t_abad = map(us, paired(lambda: tc.forward_dynamics_jacobians(m, q, qd, tau), pin_abad))
        t_grad, t_abad2 = map(us, paired(grad_once, pin_abad))
        t_twin = us(best(twin, reps=2))
        t_ltdl, t_pmi = map(us, paired(lambda: tc.mass_matrix_inverse(m, q), pin_minv))
        t_chol = us(best(lambda: torch.cholesky_inverse(torch.linalg.cholesky(tc.mass_matrix(m, q)))))
        rows["a"].append(t_fd / t_aba); rows["b"].append(t_jac / t_abad); rows["c"].append(t_grad / t_abad2)
        rows["twin"].append(t_twin / t_grad); rows["d_ltdl"].append(t_ltdl / t_pmi)
        rows["d_chol"].append(t_chol / t_pmi); rows["aba_pin"].append(t_aba); rows["abad_pin"].append(t_abad)
        print(f"\nrun {r + 1}/{args.repeat}                                             us/state   ratio   target")
        print(f"(a) torch_cmtm.forward_dynamics                              {t_fd:9.2f}  {t_fd / t_aba:6.2f}x  <= 0.6x")
        print(f"    pinocchio.aba loop                                       {t_aba:9.2f}   1.00x")
        print(f"(b) torch_cmtm.forward_dynamics_jacobians                    {t_jac:9.2f}  {t_jac / t_abad:6.2f}x  <= 1.0x")
        print(f"    pinocchio.computeABADerivatives loop                     {t_abad:9.2f}   1.00x")
        print(f"(c) forward_dynamics + backward of (qdd**2).sum() (analytic) {t_grad:9.2f}  {t_grad / t_abad2:6.2f}x  <= 0.5x")
        print(f"    pinocchio.computeABADerivatives loop (measured alongside) {t_abad2:9.2f}   1.00x")
        print(f"    same, autograd twin                                      {t_twin:9.2f}  "
              f"(analytic {t_twin / t_grad:.1f}x faster)")
        print(f"(d) mass_matrix_inverse (CRBA + sparse LTDL, C++)            {t_ltdl:9.2f}  {t_ltdl / t_pmi:6.2f}x")
        print(f"    mass_matrix + torch.cholesky_inverse(cholesky)           {t_chol:9.2f}  {t_chol / t_pmi:6.2f}x")
        print(f"    pinocchio.computeMinverse loop                           {t_pmi:9.2f}   1.00x")
    if args.repeat > 1:
        rng = lambda k: f"{min(rows[k]):.2f}-{max(rows[k]):.2f}x"
        print(f"\nranges over {args.repeat} runs: (a) {rng('a')}  (b) {rng('b')}  (c) {rng('c')}  "
              f"twin/analytic {rng('twin')}  (d) LTDL {rng('d_ltdl')}, Cholesky {rng('d_chol')}; "
              f"Pinocchio aba {min(rows['aba_pin']):.1f}-{max(rows['aba_pin']):.1f} us, "
              f"computeABADerivatives {min(rows['abad_pin']):.1f}-{max(rows['abad_pin']):.1f} us")


if __name__ == "__main__":
    main()
