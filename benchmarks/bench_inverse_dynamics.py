"""Batched ``torch_cmtm.inverse_dynamics`` on Talos (floating base, nv = 38) against a Python loop of
``pinocchio.rnea`` over the same states; one thread, float64, best-of-N.

    python benchmarks/bench_inverse_dynamics.py [--robot talos] [--batches 1 64 512] [--repeat 5]
                                                [--backend auto|torch|cpp] [--dtype float64|float32]

Prints microseconds per state for both and the ratio (> 1: torch_cmtm is slower). The two answers are
compared first (max |difference| relative to the torque scale), so the timed code is the checked code.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

import common
import torch_cmtm as tc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="talos", choices=sorted(common.ROBOTS))
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 512])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--backend", default="auto", choices=["auto", "torch", "cpp"],
                    help="torch_cmtm.set_backend: auto (C++ when built), torch, cpp")
    args = ap.parse_args(argv)

    import pinocchio as pin

    torch.set_num_threads(1)
    tc.set_backend(args.backend)
    dtype = getattr(torch, args.dtype)
    m, pm = common.load_pair(args.robot)
    pd = pm.createData()
    P = common.v_perm(m, pm)
    print(f"robot {args.robot}: nq = {m.nq}, nv = {m.nv}, {m.nb} bodies; torch {torch.__version__}, "
          f"pinocchio {pin.__version__}, {torch.get_num_threads()} thread, {args.dtype}")
    print(f"torch_cmtm backend: {common.backend_name(torch.zeros(1, m.nq, dtype=dtype))}")
    print(f"{'batch':>6} {'torch_cmtm us/state':>20} {'pinocchio us/state':>19} {'ratio':>7} {'max rel err':>12}")
    rows = []
    for B in args.batches:
        q, qd, qdd = common.random_states(m, B, seed=B, dtype=dtype)
        qp, vp, app = common.to_pinocchio(m, pm, q, qd, qdd)
        ref = np.stack([pin.rnea(pm, pd, qp[i], vp[i], app[i])[P] for i in range(B)])
        with torch.no_grad():
            ours = tc.inverse_dynamics(m, q, qd, qdd)
        err = float(np.abs(ours.double().numpy() - ref).max() / np.abs(ref).max())

        def run_ours():
            with torch.no_grad():
                tc.inverse_dynamics(m, q, qd, qdd)

        def run_pin():
            for i in range(B):
                pin.rnea(pm, pd, qp[i], vp[i], app[i])

        n_ours = max(1, 64 // B)
        n_pin = max(1, 2048 // B)
        t_ours = common.best_of(run_ours, args.repeat, n_ours) / B
        t_pin = common.best_of(run_pin, args.repeat, n_pin) / B
        rows.append((B, t_ours, t_pin))
        print(f"{B:>6} {t_ours * 1e6:>20.2f} {t_pin * 1e6:>19.2f} {t_ours / t_pin:>7.2f} {err:>12.1e}")
    return rows


if __name__ == "__main__":
    main()
