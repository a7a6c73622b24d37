"""Derivative benchmarks on Talos (floating base, nv = 38), float64, batch 512, the same states for every method.

(a) full torque Jacobians dtau/d(q, qd, qdd): torch_cmtm (C++ forward + csrc/jacobians.cpp) vs a Python loop
    of pinocchio.computeRNEADerivatives;
(b) inverse_dynamics forward + backward of (tau**2).sum(): analytic (C++ VJP, csrc/vjp.cpp) vs the autograd
    twin vs central finite differences vs the Pinocchio loop (rnea + computeRNEADerivatives + 2 tau^T dtau);
(c) two threads vs one at batch 512.

Run: python benchmarks/bench_derivatives.py   (about a minute; one thread unless stated)
"""
from __future__ import annotations

import sys
import time

import numpy as np
import torch

import torch_cmtm as tc
from torch_cmtm import _cpp_derivatives as cd, backend

from common import oracles

B = 512


def best(f, reps=5, warm=1):
    for _ in range(warm):
        f()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return min(ts)


def main():
    torch.set_num_threads(1)
    if not cd.available():
        sys.exit("the C++ derivative kernels are not built (torch_cmtm._cpp_derivatives.available() is False)")
    import pinocchio as pin

    m, pm = oracles.load_pair("talos")
    pdata = pm.createData()
    qn, qdn, qddn = oracles.random_state(m, B, seed=0)
    q, qd, qdd = (torch.tensor(x) for x in (qn, qdn, qddn))
    pst = [oracles.to_pin(m, pm, qn[i], qdn[i], qddn[i]) for i in range(B)]
    P = oracles.v_perm(m, pm)
    print(f"Talos floating base: nb={m.nb}, nv={m.nv}, float64, batch {B}, threads 1"
          f", C++ extension: {backend.uses_cpp(q)}")

    # ---- (a) full Jacobians ----------------------------------------------------------------------------
    def pin_jac():
        for a, v, ac in pst:
            pin.computeRNEADerivatives(pm, pdata, a, v, ac)

    with torch.no_grad():
        J = tc.inverse_dynamics_jacobians(m, q, qd, qdd)
    # agreement on the first states (the test-suite checks this properly)
    err = 0.0
    for i in range(3):
        dq, dv, _ = pin.computeRNEADerivatives(pm, pdata, *pst[i])
        err = max(err, np.abs(J[0][i].numpy() - dq[np.ix_(P, P)]).max() / np.abs(dq).max(),
                  np.abs(J[1][i].numpy() - dv[np.ix_(P, P)]).max() / np.abs(dv).max())
    t_cpp = best(lambda: tc.inverse_dynamics_jacobians(m, q, qd, qdd)) / B * 1e6
    t_pin = best(pin_jac) / B * 1e6
    print("\n(a) full torque Jacobians (dtau/dq, dtau/dqd, M)             us/state   ratio to Pinocchio")
    print(f"  torch_cmtm.inverse_dynamics_jacobians                     {t_cpp:9.2f}   {t_cpp / t_pin:6.2f}x")
    print(f"  pinocchio.computeRNEADerivatives loop                    {t_pin:9.2f}   1.00x")
    print(f"  max relative difference to Pinocchio (3 states): {err:.1e}")

    # ---- (b) gradient of a scalar cost of tau ----------------------------------------------------------
    def grad_once():
        x = [t.clone().requires_grad_(True) for t in (q, qd, qdd)]
        tau = tc.inverse_dynamics(m, *x)
        (tau ** 2).sum().backward()
        return [t.grad for t in x]

    def twin():
        with tc.gradient_mode("autograd"):
            return grad_once()

    def fd():
        h = 1e-6
        g = []
        with torch.no_grad():
            for k in range(3):
                x = [q, qd, qdd]
                gk = torch.empty_like(x[k])
                for i in range(x[k].shape[-1]):
                    xp, xm = x[k].clone(), x[k].clone()
                    xp[:, i] += h
                    xm[:, i] -= h
                    ap, am = list(x), list(x)
                    ap[k], am[k] = xp, xm
                    gk[:, i] = ((tc.inverse_dynamics(m, *ap) ** 2).sum(-1) - (tc.inverse_dynamics(m, *am) ** 2).sum(-1)) / (2 * h)
                g.append(gk)
        return g

    def pin_grad():
        out = []
        for a, v, ac in pst:
            tau = pin.rnea(pm, pdata, a, v, ac)
            dq, dv, M = pin.computeRNEADerivatives(pm, pdata, a, v, ac)
            M = np.triu(M) + np.triu(M, 1).T
            out.append((2 * tau @ dq, 2 * tau @ dv, 2 * tau @ M))
        return out

    ga, gt, gf = grad_once(), twin(), fd()
    e_twin = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(ga, gt))
    e_fd = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(ga[1:], gf[1:]))  # qd, qdd: same coords
    t_an = best(grad_once) / B * 1e6
    t_tw = best(twin, reps=2) / B * 1e6
    t_fd = best(fd, reps=1, warm=0) / B * 1e6
    t_pg = best(pin_grad) / B * 1e6
    print("\n(b) inverse_dynamics + backward of (tau**2).sum()   us/state   ratio to Pinocchio's computeRNEADerivatives loop")
    for name, t in (("analytic (C++ forward + C++ VJP)", t_an), ("autograd twin", t_tw),
                    ("central finite differences (C++ rnea)", t_fd), ("Pinocchio rnea+RNEADerivatives loop", t_pg)):
        print(f"  {name:<56} {t:9.2f}   {t / t_pin:6.2f}x")
    print(f"  analytic speed-up over the twin: {t_tw / t_an:.1f}x;  rel. diff analytic vs twin {e_twin:.1e}, "
          f"vs FD (qd, qdd) {e_fd:.1e}")

    # ---- (c) threads ----------------------------------------------------------------------------------
    print("\n(c) two threads vs one, batch 512                               1 thread   2 threads  speed-up")
    for name, f in (("full Jacobians", lambda: tc.inverse_dynamics_jacobians(m, q, qd, qdd)), ("forward + VJP (analytic)", grad_once)):
        torch.set_num_threads(1)
        t1 = best(f, reps=7) / B * 1e6
        torch.set_num_threads(2)
        t2 = best(f, reps=7) / B * 1e6
        torch.set_num_threads(1)
        print(f"  {name:<56} {t1:8.2f}   {t2:8.2f}   {t1 / t2:5.2f}x")


if __name__ == "__main__":
    main()
