"""Identification benchmarks on Talos (floating base, nv = 38, nb = 33), float64, one thread.

(a) ``joint_torque_regressor`` at batch 512 (C++ kernel, csrc/regressor.cpp) against a Python loop of
    ``pinocchio.computeJointTorqueRegressor`` on the same states (Pinocchio writes into its own data each
    call; the loop that also copies every result into one stacked array is shown too); agreement checked
    on the first states. ``external_wrench_regressor`` alongside.
(b) ``regressor_condition_number`` of a 1000-sample Fourier trajectory (the persistent-excitation cost)
    and its gradient w.r.t. the Fourier coefficients (analytic backward through the link-state Jacobians)
    against central finite differences: agreement on random directions, the time of one cost evaluation,
    and the time a full central-difference gradient takes (2 evaluations per coefficient).
(c) base parameters, least-squares identification and the consistent fit on 1000 samples (for scale).

Run: python benchmarks/bench_identification.py [--repeats 3]   (a few minutes on a loaded 2-core machine)
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from common import backend_name, best_of, load_pair, random_state, to_pin, v_perm

import torch_cmtm as tc
from torch_cmtm import trajectory


def bench_regressor(m, pm, repeats):
    import pinocchio as pin

    B = 512
    qn, qdn, qddn = random_state(m, B, seed=0)
    q, qd, qdd = (torch.tensor(x) for x in (qn, qdn, qddn))
    pst = [to_pin(m, pm, qn[i], qdn[i], qddn[i]) for i in range(B)]
    pdata = pm.createData()
    P = v_perm(m, pm)
    with torch.no_grad():
        Y = tc.joint_torque_regressor(m, q, qd, qdd)
    # agreement with Pinocchio (columns by joint name) on the first states
    err = 0.0
    for i in range(4):
        Yp = pin.computeJointTorqueRegressor(pm, pdata, *pst[i])[P]
        ours = np.zeros((m.nv, pm.njoints - 1, 10))
        for b, jn in enumerate(m.body_joint_names):
            if jn is not None:
                ours[:, pm.getJointId(jn) - 1] = Y[i, :, b].numpy()
        err = max(err, float(np.abs(ours.reshape(m.nv, -1) - Yp).max() / np.abs(Yp).max()))
    del Y

    def ours_fn():
        return tc.joint_torque_regressor(m, q, qd, qdd)

    Ybuf = torch.empty(B, m.nv, m.nb, 10, dtype=torch.float64)

    def ours_out_fn():  # into one reused buffer, as Pinocchio's loop rewrites data.jointTorqueRegressor
        return tc.joint_torque_regressor(m, q, qd, qdd, out=Ybuf)

    def wrench_fn():
        return tc.external_wrench_regressor(m, q, qd, qdd)

    def pin_loop():
        for a, v, ac in pst:
            pin.computeJointTorqueRegressor(pm, pdata, a, v, ac)

    out = np.empty((B, pm.nv, 10 * (pm.njoints - 1)))

    def pin_stacked():
        for i, (a, v, ac) in enumerate(pst):
            out[i] = pin.computeJointTorqueRegressor(pm, pdata, a, v, ac)

    rows = []
    for r in range(repeats):  # interleaved, so that load changes hit every method alike
        t_ours = best_of(ours_fn, repeat=3) / B * 1e6
        t_pin = best_of(pin_loop, repeat=3) / B * 1e6
        t_stack = best_of(pin_stacked, repeat=3) / B * 1e6
        t_wr = best_of(wrench_fn, repeat=3) / B * 1e6
        t_out = best_of(ours_out_fn, repeat=3) / B * 1e6
        rows.append((t_ours, t_pin, t_stack, t_wr, t_out))
    rows = np.array(rows)
    ratio = rows[:, 0] / rows[:, 1]
    ratio_out = rows[:, 4] / rows[:, 1]
    print(f"\n(a) joint-torque regressor, batch {B} ({m.nv} x {10 * m.nb} per state)          us/state")
    print(f"  torch_cmtm.joint_torque_regressor (C++)                  {rows[:, 0].min():8.2f}   "
          f"(runs: {', '.join(f'{x:.1f}' for x in rows[:, 0])})")
    print(f"  pinocchio.computeJointTorqueRegressor loop              {rows[:, 1].min():8.2f}   "
          f"(runs: {', '.join(f'{x:.1f}' for x in rows[:, 1])})")
    print(f"  same loop, each result copied into one stacked array     {rows[:, 2].min():8.2f}")
    print(f"  ratio torch_cmtm / Pinocchio loop: best {rows[:, 0].min() / rows[:, 1].min():.2f}x, per run "
          f"{ratio.min():.2f}-{ratio.max():.2f}x (target <= 1.0x)")
    print(f"  torch_cmtm.joint_torque_regressor(out=Y), Y reused        {rows[:, 4].min():8.2f}   "
          f"(runs: {', '.join(f'{x:.1f}' for x in rows[:, 4])})")
    print(f"  ratio with out= / Pinocchio loop (both rewrite one buffer): best "
          f"{rows[:, 4].min() / rows[:, 1].min():.2f}x, per run {ratio_out.min():.2f}-{ratio_out.max():.2f}x "
          "(target <= 1.0x)")
    print(f"  torch_cmtm.external_wrench_regressor (6 x {10 * m.nb})               {rows[:, 3].min():8.2f}")
    print(f"  max relative difference to Pinocchio (4 states): {err:.1e}")


def bench_condition_number(m, repeats):
    T, K = 1000, 3
    duration = 10.0
    base = tc.base_parameters(m)
    curve = trajectory.Fourier(m.nq, K, t_span=(0.0, duration))
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        coef = 0.3 * torch.randn(curve.coef.shape, generator=gen, dtype=torch.float64) / torch.arange(
            1, 2 * K + 2, dtype=torch.float64).clamp(max=K + 1)[:, None]
        coef[0, 3:6] = 0.0  # base orientation around identity
        curve.coef.copy_(coef)
    traj = trajectory.JointTrajectory(m, curve)
    t = torch.linspace(0.0, duration, T, dtype=torch.float64)

    def cost(smooth=True, method="gram"):
        return tc.regressor_condition_number(m, *traj(t), base=base, smooth=smooth, method=method)

    def value():
        with torch.no_grad():
            return cost()

    def value_and_grad():
        curve.coef.grad = None
        c = cost()
        c.backward()
        return c

    def value_and_grad_svd():
        curve.coef.grad = None
        c = cost(method="svd")
        c.backward()
        return c

    times_v, times_g = [], []
    for _ in range(repeats):
        times_v.append(best_of(value, repeat=2))
        times_g.append(best_of(value_and_grad, repeat=2))
    with torch.no_grad():
        kappa = float(cost(smooth=False))
    value_and_grad()
    g = curve.coef.grad.detach().clone()
    n_par = g.numel()
    # central differences along random directions (and a single coordinate) of the cost evaluated exactly
    # (method="svd"): the default's Gram-matrix rounding, ~kappa^2 eps, would dominate differences at small h
    h = 1e-5
    dirs = [torch.randn(g.shape, generator=gen, dtype=torch.float64) for _ in range(3)]
    E = torch.zeros_like(g)
    E[1, 10] = 1.0
    dirs.append(E)
    errs = []
    with torch.no_grad():
        base_coef = curve.coef.detach().clone()
        for d in dirs:
            d = d / d.norm()
            curve.coef.copy_(base_coef + h * d)
            fp = float(cost(method="svd"))
            curve.coef.copy_(base_coef - h * d)
            fm = float(cost(method="svd"))
            fd = (fp - fm) / (2 * h)
            an = float((g * d).sum())
            errs.append(abs(fd - an) / max(abs(an), 1e-300))
        curve.coef.copy_(base_coef)
    t_eval_fd = min(times_v)  # a central-difference gradient evaluates the (default, Gram) cost 2 n times
    t_g = min(times_g)
    print(f"\n(b) condition number of the stacked base regressor, {T}-sample Fourier trajectory ({K} harmonics, "
          f"{n_par} coefficients; W is {T * m.nv} x {base.n_base}); kappa = {kappa:.3g}")
    print(f"  cost value (log-sum-exp smooth log kappa)               {min(times_v) * 1e3:9.1f} ms   "
          f"(runs: {', '.join(f'{x * 1e3:.0f}' for x in times_v)})")
    print(f"  value + analytic gradient                               {t_g * 1e3:9.1f} ms   "
          f"(runs: {', '.join(f'{x * 1e3:.0f}' for x in times_g)})")
    t_svd = best_of(lambda: value_and_grad_svd(), repeat=2)
    print(f"  same, method='svd' (exact SVD of W instead of the Gram matrix)        {t_svd * 1e3:9.1f} ms")
    print(f"  central differences: one evaluation {t_eval_fd * 1e3:.0f} ms, the full gradient 2 x {n_par} "
          f"evaluations = {2 * n_par * t_eval_fd:.0f} s ({2 * n_par * t_eval_fd / t_g:.0f}x the analytic gradient)")
    print(f"  agreement, analytic gradient vs central differences (h = {h:g}, exact cost) along {len(dirs)} "
          f"directions: relative difference {max(errs):.1e} at most")


def bench_identification(m, pm):
    import pinocchio as pin

    N = 1000
    qn, qdn, qddn = random_state(m, N, seed=2)
    q, qd, qdd = (torch.tensor(x) for x in (qn, qdn, qddn))
    pd = pm.createData()
    P = v_perm(m, pm)
    tau = torch.tensor(np.stack([pin.rnea(pm, pd, *to_pin(m, pm, qn[i], qdn[i], qddn[i]))[P] for i in range(N)]))
    tau = tau + 0.05 * torch.randn(tau.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    t0 = time.perf_counter()
    base = tc.base_parameters(m)
    t1 = time.perf_counter()
    res = tc.identify_base_parameters(m, q, qd, qdd, tau=tau, base=base)
    t2 = time.perf_counter()
    fitted, info = tc.fit_inertial_parameters(m, q, qd, qdd, tau=tau, return_info=True)
    t3 = time.perf_counter()
    print(f"\n(c) identification, {N} samples with 0.05 Nm noise (Pinocchio's torques)")
    print(f"  base_parameters ({base.n_base} of {10 * m.nb}, {base.n_samples} random states)   {t1 - t0:6.2f} s")
    print(f"  identify_base_parameters (rms residual {float(res.rms.mean()):.4f})          {t2 - t1:6.2f} s")
    print(f"  fit_inertial_parameters ({info.n_steps} Newton steps, rms {float(info.rms.mean()):.4f}, consistent: "
          f"{not tc.physical_consistency(fitted).problems})  {t3 - t2:6.2f} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    m, pm = load_pair("talos")
    q0 = torch.zeros(1, m.nq, dtype=torch.float64)
    print(f"Talos floating base: nb={m.nb}, nv={m.nv}, float64, threads 1; {backend_name(q0)}")
    bench_regressor(m, pm, args.repeats)
    bench_condition_number(m, args.repeats)
    bench_identification(m, pm)


if __name__ == "__main__":
    main()
