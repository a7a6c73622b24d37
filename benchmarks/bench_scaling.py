"""Scaling with the number of bodies: serial chains of 8..128 revolute links (ModelBuilder), float64, one
thread. Time per state of the full torque Jacobians (C++ forward + csrc/jacobians.cpp) and of one VJP
(inverse_dynamics forward + backward of (tau**2).sum(), analytic C++), and the fitted exponent of
time ~ n^k (log-log least squares). Expected k ~ 1 for the VJP and <= 2 for the full Jacobians.

Run: python benchmarks/bench_scaling.py   (under a minute)
"""
from __future__ import annotations

import sys
import time

import numpy as np
import torch

import torch_cmtm as tc
from torch_cmtm import _cpp_derivatives as cd

from bench_derivatives import best

SIZES = (8, 16, 32, 64, 128)


def chain(n: int) -> tc.Model:
    b = tc.ModelBuilder(name=f"chain{n}")
    b.add_link("l0", mass=1.0, com=(0, 0, 0.05), inertia=np.diag([0.01, 0.01, 0.005]))
    for i in range(1, n + 1):
        b.add_link(f"l{i}", mass=1.0, com=(0.01, 0.0, 0.05), inertia=np.diag([0.01, 0.012, 0.005]))
        ax = [(1, 0, 0), (0, 1, 0), (0, 0, 1)][i % 3]
        b.add_joint(f"j{i}", "revolute", f"l{i - 1}", f"l{i}", xyz=(0, 0.02, 0.1), axis=ax)
    return b.build()


def main():
    torch.set_num_threads(1)
    if not cd.available():
        sys.exit("the C++ derivative kernels are not built (torch_cmtm._cpp_derivatives.available() is False)")
    rows = []
    for n in SIZES:
        m = chain(n)
        B = 256 if n <= 32 else 64
        g = torch.Generator().manual_seed(n)
        q, qd, qdd = (torch.randn(B, n, generator=g, dtype=torch.float64) for _ in range(3))

        def vjp():
            x = [t.clone().requires_grad_(True) for t in (q, qd, qdd)]
            (tc.inverse_dynamics(m, *x) ** 2).sum().backward()

        def fwd():
            with torch.no_grad():
                tc.inverse_dynamics(m, q, qd, qdd)

        tj = best(lambda: tc.inverse_dynamics_jacobians(m, q, qd, qdd)) / B * 1e6
        tv = best(vjp) / B * 1e6
        tf = best(fwd) / B * 1e6
        rows.append((n, tj, tv, tf))
    print("serial revolute chains, float64, 1 thread            us/state")
    print("   n   full Jacobians   forward+VJP   forward (rnea) only")
    for n, tj, tv, tf in rows:
        print(f"{n:4d}   {tj:14.2f}   {tv:11.2f}   {tf:11.2f}")
    ln = np.log([r[0] for r in rows])
    for k, name in ((1, "full Jacobians"), (2, "forward + VJP"), (3, "forward only")):
        slope = np.polyfit(ln, np.log([r[k] for r in rows]), 1)[0]
        print(f"fitted exponent, {name:<15}: {slope:.2f}")


if __name__ == "__main__":
    main()
