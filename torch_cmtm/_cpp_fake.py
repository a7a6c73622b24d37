"""Fake (meta) implementations of the C++ custom operators ``torch.ops.torch_cmtm.*``.

``torch.compile`` traces a call to a custom operator with fake tensors: it needs the shapes and dtypes of
the outputs without running the kernel. Each function below gives them from the input shapes (the model
enters only through sizes: ``nv`` from ``qd``, ``nb`` / ``nl`` from explicit arguments or per-body inputs),
mirroring the allocations at the end of each csrc/*.cpp file. Registered once, when the extension loads
(:mod:`torch_cmtm._cpp`).
"""
from __future__ import annotations

import torch

__all__ = ["register"]

_DONE = False


def register() -> None:
    """Register every fake implementation (idempotent)."""
    global _DONE
    if _DONE:
        return
    _DONE = True
    reg = lambda name: torch.library.register_fake(f"torch_cmtm::{name}")
    e = torch.empty_like

    def new(x, *shape):
        return x.new_empty(shape)

    def three(qd):
        return e(qd), e(qd), e(qd)

    @reg("check_model")
    def _check_model(ints, reals):
        return None

    @reg("rnea")
    def _rnea(ints, reals, q, qd, qdd, base_acc, f_ext=None):  # (N, nv), or (nv,) for one state
        return e(qd)

    @reg("external_wrench")
    def _external_wrench(ints, reals, q, qd, qdd, base_acc, f_ext=None):
        return new(qd, *qd.shape[:-1], 6)

    @reg("forward")
    def _forward(ints, reals, q, qd, qdd, base_acc, with_forces, nb):
        N = qd.shape[0]
        mats = [new(qd, N, nb, 3, 3), new(qd, N, nb, 3)] * 2 + [new(qd, N, nb, 6) for _ in range(4)]
        forces = [new(qd, N, nb, 6), new(qd, N, nb, 6)] if with_forces else [new(qd, 0), new(qd, 0)]
        return tuple(mats + forces)

    @reg("link_kinematics")
    def _link_kinematics(ints, reals, q, qd, qdd, nl):
        N = qd.shape[0]
        return new(qd, N, nl, 3, 3), new(qd, N, nl, 3), new(qd, N, nl, 6), new(qd, N, nl, 6)

    @reg("mass_matrix")
    def _mass_matrix(ints, reals, q):
        return new(q, q.shape[0], q.shape[1], q.shape[1])

    @reg("rnea_vjp")
    def _rnea_vjp(ints, reals, q, qd, qdd, base_acc, g_tau, g_F, f_ext=None, coordinates=False):  # lambda only with f_ext
        lam = new(qd, 0) if f_ext is None else e(f_ext)
        return three(qd) + (lam,)

    @reg("link_vjp")
    def _link_vjp(ints, reals, q, qd, qdd, gR, gp, gv, ga):
        return three(qd)

    @reg("fk_vjp")
    def _fk_vjp(ints, reals, R, Rr, pr, vp, ap, qd, gR, gp, gv, ga):
        return three(qd)

    @reg("dynamics_vjp")
    def _dynamics_vjp(ints, reals, Rr, pr, v, vp, ap, fj, qd, g_tau, g_F):
        return three(qd)

    @reg("coordinate_grad")
    def _coordinate_grad(ints, reals, q, g):
        return e(g)

    def jac(qd):
        N, nv = qd.shape
        return new(qd, N, 3, nv, nv), new(qd, N, 3, 6, nv)

    @reg("rnea_jacobians")
    def _rnea_jacobians(ints, reals, q, qd, qdd, base_acc, f_ext=None):
        return jac(qd)

    @reg("dynamics_jacobians")
    def _dynamics_jacobians(ints, reals, R, p, v, vp, ap, fj, qd):
        return jac(qd)

    @reg("state_jacobians")
    def _state_jacobians(ints, reals, Rr, pr, vp, ap, qd):
        N, nv = qd.shape
        return new(qd, N, Rr.shape[1], 3, 18, nv)

    # csrc/regressor.cpp: Y (N, nv or 6, nb * 10) and the cotangents of its VJP
    @reg("joint_torque_regressor")
    def _joint_torque_regressor(ints, reals, q, qd, qdd, base_acc, nb):
        return new(qd, qd.shape[0], qd.shape[1], 10 * nb)

    @reg("external_wrench_regressor")
    def _external_wrench_regressor(ints, reals, q, qd, qdd, base_acc, nb):
        return new(qd, qd.shape[0], 6, 10 * nb)

    @reg("regressor_out")
    def _regressor_out(ints, reals, q, qd, qdd, base_acc, nb, wrench, out):
        return None

    @reg("regressor_vjp")
    def _regressor_vjp(ints, reals, q, qd, qdd, base_acc, G, wrench):
        return three(qd)

    # forward dynamics (csrc/aba.cpp, aba_derivatives.cpp, mass_matrix_solve.cpp): nb is an argument
    @reg("aba")
    def _aba(ints, reals, q, qd, tau, base_acc, pivot_min, nb, f_ext=None, save_factors=False):
        N = qd.shape[0] if qd.dim() == 2 else 1  # (N, nv), or (nv,) for one state
        fac = new(qd, N, 12 * nb + 13 * qd.shape[-1]) if save_factors else new(qd, 0)
        return e(qd), qd.new_empty((nb,), dtype=torch.bool), fac

    @reg("aba_solve")
    def _aba_solve(ints, reals, factors, x):
        return e(x)

    @reg("aba_jacobians")
    def _aba_jacobians(ints, reals, q, qd, tau, base_acc, pivot_min, nb, f_ext=None):
        N, nv = qd.shape
        return new(qd, N, 3, nv, nv), qd.new_empty((nb,), dtype=torch.bool)

    @reg("mass_matrix_solve")
    def _mass_matrix_solve(ints, reals, M, B, pivot_min, alpha, with_inverse):
        N, nv = M.shape[0], M.shape[-1]
        Minv = new(M, N, nv, nv) if with_inverse else new(M, 0)
        return e(B), Minv, M.new_empty((nv,), dtype=torch.bool)
