"""Python wrappers of the C++ regressor kernels (csrc/regressor.cpp), the twins of
:func:`torch_cmtm.algorithms.regressor.regressor_from_states` run from the inputs:

- :func:`regressor` ``(model, q, qd, qdd, base_acc, kind) -> (..., nv or 6, nb, 10)``
- :func:`regressor_vjp` ``(model, q, qd, qdd, base_acc, G, kind) -> (g_dq, g_qd, g_qdd)``, each (..., nv): the
  backward of :func:`regressor` (``regressor.regressor_vjp`` and the kinematics VJP), dq the local tangent

Registered as ``torch.ops.torch_cmtm.{joint_torque_regressor, external_wrench_regressor, regressor_out,
regressor_vjp}`` when
``torch_cmtm._C`` loads. Batch dimensions are flattened here and restored; CPU tensors only; not
differentiable (the autograd Function :class:`torch_cmtm.autograd.RegressorFn` supplies the backward).
"""
from __future__ import annotations

import torch

from . import _cpp
from . import _cpp_derivatives as _cppd
from .model import Model

__all__ = ["available", "regressor", "regressor_vjp"]

_OPS = {"torque": "joint_torque_regressor", "wrench": "external_wrench_regressor"}


def available() -> bool:
    """Whether the regressor kernels are registered (extension built with csrc/regressor.cpp, not disabled
    by ``TORCH_CMTM_FORCE_TORCH``)."""
    if not _cpp.available():
        return False
    ns = torch.ops.torch_cmtm
    return all(hasattr(ns, name) for name in list(_OPS.values()) + ["regressor_vjp"])


def regressor(model: Model, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, base_acc: torch.Tensor,
              kind: str, out: torch.Tensor = None) -> torch.Tensor:
    """The joint-torque (``kind="torque"``, (..., nv, nb, 10)) or external-wrench (``"wrench"``,
    (..., 6, nb, 10)) regressor of the states, with the base acceleration ``base_acc`` (``[-g; 0]``);
    written into ``out`` (contiguous, that shape) when given, which is returned."""
    if kind not in _OPS:
        raise ValueError(f"torch_cmtm regressor: kind must be 'torque' or 'wrench', got {kind!r}")
    if not available():
        raise RuntimeError("torch_cmtm: the C++ regressor kernels are not available "
                           f"(extension load error: {_cpp.load_error()}); use torch_cmtm.algorithms.regressor")
    batch, _, args = _cppd._state_args(f"torch_cmtm {_OPS[kind]}", model, q, qd, qdd, base_acc)
    rows = model.nv if kind == "torque" else 6
    if out is not None:
        torch.ops.torch_cmtm.regressor_out(*args, model.nb, kind == "wrench", out.view(-1, rows, model.nb * 10))
        return out
    Y = getattr(torch.ops.torch_cmtm, _OPS[kind])(*args, model.nb)
    return Y.reshape(batch + (rows, model.nb, 10))


def regressor_vjp(model: Model, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, base_acc: torch.Tensor,
                  G: torch.Tensor, kind: str):
    """Cotangents ``(g_dq, g_qd, g_qdd)`` (..., nv) of the states from a cotangent ``G`` (..., rows, nb, 10)
    of :func:`regressor` (``g_dq`` w.r.t. the local tangent; each sample's forward pass is recomputed)."""
    if kind not in _OPS:
        raise ValueError(f"torch_cmtm regressor_vjp: kind must be 'torque' or 'wrench', got {kind!r}")
    if not available():
        raise RuntimeError("torch_cmtm: the C++ regressor kernels are not available "
                           f"(extension load error: {_cpp.load_error()})")
    fn = "torch_cmtm regressor_vjp"
    batch, F, args = _cppd._state_args(fn, model, q, qd, qdd, base_acc)
    rows = model.nv if kind == "torque" else 6
    Gf = F("G", G, (rows, model.nb, 10)).reshape(-1, rows, model.nb * 10)
    out = torch.ops.torch_cmtm.regressor_vjp(*args, Gf, kind == "wrench")
    return tuple(o.reshape(batch + (model.nv,)) for o in out)
