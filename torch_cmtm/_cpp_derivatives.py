"""Python wrappers of the C++ Jacobian / VJP kernels (csrc/vjp.cpp, csrc/jacobians.cpp).

Same signatures and return values as the pure-torch reference in
:mod:`torch_cmtm.algorithms.derivatives` (seed Eqs. 25-27, 32-33, 38, 41):

- :func:`fk_vjp` ``(model, bs, qd, gR, gp, gv, ga) -> (g_dq, g_qd, g_qdd)``
- :func:`dynamics_vjp` ``(model, bs, fr, qd, g_tau, g_F) -> (g_dq, g_qd, g_qdd)`` (``fr.fj`` only)
- :func:`dynamics_jacobians` ``(model, bs, fr, qd) -> (dtau (..., 3, nv, nv), dF (..., 3, 6, nv))``
- :func:`state_jacobians` ``(model, bs, qd) -> (..., nb, 3, 18, nv)``

The kernels are registered as ``torch.ops.torch_cmtm.{fk_vjp, dynamics_vjp, dynamics_jacobians,
state_jacobians}`` when ``torch_cmtm._C`` loads. Batch dimensions are flattened here, inputs made
contiguous; the model is the one packing of :func:`torch_cmtm._cpp.packed` (csrc/flat_model.h). CPU
tensors only; no autograd through these (they *are* the backward passes).
"""
from __future__ import annotations

import math
from typing import Optional

import torch

from . import _cpp
from .model import Model

__all__ = ["available", "fk_vjp", "dynamics_vjp", "dynamics_jacobians", "state_jacobians", "flat_model",
           "rnea_vjp", "link_vjp", "rnea_jacobians", "coordinate_grad", "aba", "aba_solve", "aba_jacobians",
           "mass_matrix_solve"]

_OPS = ("fk_vjp", "dynamics_vjp", "dynamics_jacobians", "state_jacobians", "rnea_vjp", "link_vjp",
        "rnea_jacobians", "coordinate_grad", "aba", "aba_solve", "aba_jacobians", "mass_matrix_solve")


# every kernel this module wraps is registered (all come with one build of the extension)
_REGISTERED = _cpp._C is not None and all(hasattr(torch.ops.torch_cmtm, name) for name in _OPS)


def available() -> bool:
    """Whether the C++ derivative kernels are registered (the extension is built with csrc/vjp.cpp,
    csrc/jacobians.cpp and the forward-dynamics kernels, and not disabled by ``TORCH_CMTM_FORCE_TORCH``)."""
    return _REGISTERED and _cpp.available()


def flat_model(model: Model, dtype: torch.dtype):
    """(ints, reals) of csrc/flat_model.h for ``model`` in ``dtype``: the one packing of
    :func:`torch_cmtm._cpp.packed`, of the model itself or of its cached CPU cast to ``dtype``."""
    if model.M.dtype != dtype or model.M.device.type != "cpu":
        from .validation import model_for
        model = model_for(model, dtype, torch.device("cpu"))
    return _cpp.packed(model)


def _need():
    if not available():
        raise RuntimeError("torch_cmtm: the C++ derivative kernels are not available "
                           f"(extension load error: {_cpp.load_error()}); use torch_cmtm.algorithms.derivatives")


def _flat(fn: str, name: str, x: torch.Tensor, batch, inner, dtype) -> torch.Tensor:
    """Check ``x`` is (*batch, *inner) on the CPU in ``dtype`` and return it as a contiguous (N, *inner)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{fn}: {name} must be a torch.Tensor, got {type(x).__name__}")
    want = tuple(batch) + tuple(inner)
    if tuple(x.shape) != want:
        raise ValueError(f"{fn}: {name} has shape {tuple(x.shape)}, expected {want}")
    if x.device.type != "cpu":
        raise ValueError(f"{fn}: {name} is on {x.device}; the C++ kernels take CPU tensors")
    if x.dtype != dtype:
        raise ValueError(f"{fn}: {name} has dtype {x.dtype}, expected {dtype} (the dtype of the body states)")
    return x.detach().reshape((math.prod(batch),) + tuple(inner)).contiguous()


def _setup(fn: str, model: Model, bs, qd: torch.Tensor):
    _need()
    if not isinstance(model, Model):
        raise TypeError(f"{fn}: model must be a torch_cmtm.Model, got {type(model).__name__}")
    v = bs.v
    if v.dim() < 2 or v.shape[-2:] != (model.nb, 6):
        raise ValueError(f"{fn}: body states have v of shape {tuple(v.shape)}, expected (..., {model.nb}, 6)")
    if v.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{fn}: body states must be float32 or float64, got {v.dtype}")
    batch, dt = tuple(v.shape[:-2]), v.dtype
    nb = model.nb
    F = lambda name, x, inner: _flat(fn, name, x, batch, inner, dt)
    ints, reals = flat_model(model, dt)
    st = dict(Rr=F("bs.Rr", bs.Rr, (nb, 3, 3)), pr=F("bs.pr", bs.pr, (nb, 3)), vp=F("bs.vp", bs.vp, (nb, 6)),
              ap=F("bs.ap", bs.ap, (nb, 6)), qd=F("qd", qd, (model.nv,)))
    return batch, ints, reals, F, st


def fk_vjp(model: Model, bs, qd: torch.Tensor, gR: torch.Tensor, gp: torch.Tensor, gv: torch.Tensor,
           ga: torch.Tensor):
    """VJP of the body states (R, p world; v, dv body) w.r.t. (dq tangent, qd, qdd): Eqs. (25-27) contracted;
    the pose cotangent enters as ``[R^T g_p; 2 vex(R^T g_R)]``. Each result is (..., nv)."""
    fn = "torch_cmtm fk_vjp"
    batch, ints, reals, F, st = _setup(fn, model, bs, qd)
    nb = model.nb
    out = torch.ops.torch_cmtm.fk_vjp(ints, reals, F("bs.R", bs.R, (nb, 3, 3)), st["Rr"], st["pr"], st["vp"],
                                      st["ap"], st["qd"], F("gR", gR, (nb, 3, 3)), F("gp", gp, (nb, 3)),
                                      F("gv", gv, (nb, 6)), F("ga", ga, (nb, 6)))
    return tuple(o.reshape(batch + (model.nv,)) for o in out)


def dynamics_vjp(model: Model, bs, fr, qd: torch.Tensor, g_tau: Optional[torch.Tensor],
                 g_F: Optional[torch.Tensor]):
    """VJP of (tau, F_ex) w.r.t. (dq tangent, qd, qdd): the contraction of Eqs. (32), (38), (41) in O(nb).
    ``g_tau`` (..., nv) and ``g_F`` (..., 6) may be None (zero). Only ``fr.fj`` is used."""
    fn = "torch_cmtm dynamics_vjp"
    batch, ints, reals, F, st = _setup(fn, model, bs, qd)
    nb = model.nb
    gt = None if g_tau is None else F("g_tau", g_tau, (model.nv,))
    gF = None if g_F is None else F("g_F", g_F, (6,))
    out = torch.ops.torch_cmtm.dynamics_vjp(ints, reals, st["Rr"], st["pr"], F("bs.v", bs.v, (nb, 6)), st["vp"],
                                            st["ap"], F("fr.fj", fr.fj, (nb, 6)), st["qd"], gt, gF)
    return tuple(o.reshape(batch + (model.nv,)) for o in out)


def _state_args(fn: str, model: Model, q, qd, qdd, base_acc):
    """(batch, flattener, (ints, reals, q, qd, qdd, base_acc)) for the kernels that run the forward pass."""
    _need()
    batch, dt = tuple(q.shape[:-1]), q.dtype
    F = lambda name, x, inner: _flat(fn, name, x, batch, inner, dt)
    ints, reals = flat_model(model, dt)
    ba = _cpp._base_acc(fn, base_acc, batch, math.prod(batch))
    return batch, F, (ints, reals, F("q", q, (model.nq,)), F("qd", qd, (model.nv,)), F("qdd", qdd, (model.nv,)),
                      ba.detach())


def rnea_vjp(model: Model, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, base_acc: torch.Tensor,
             g_tau: Optional[torch.Tensor], g_F: Optional[torch.Tensor], f_ext: Optional[torch.Tensor] = None,
             coordinates: bool = False):
    """:func:`dynamics_vjp` from the inputs: each sample's forward states are recomputed in a scratch
    buffer (checkpointing), so the autograd Function saves only (q, qd, qdd). Each result is (..., nv).
    With ``coordinates`` the q-cotangent is that of the coordinates (:func:`coordinate_grad` applied in the
    kernel), else of the local tangent.

    With external wrenches ``f_ext`` (..., nb, 6) (body frame, subtracted from the inertial forces) a fourth
    result is returned: their cotangent ``g_fext`` (..., nb, 6) (minus the force cotangents lambda of
    :func:`torch_cmtm.algorithms.derivatives.force_cotangents`)."""
    batch, F, args = _state_args("torch_cmtm rnea_vjp", model, q, qd, qdd, base_acc)
    gt = None if g_tau is None else F("g_tau", g_tau, (model.nv,))
    gF = None if g_F is None else F("g_F", g_F, (6,))
    fe = None if f_ext is None else F("f_ext", f_ext, (model.nb, 6))
    gq, gqd, gqdd, lam = torch.ops.torch_cmtm.rnea_vjp(*args, gt, gF, fe, bool(coordinates))
    out = tuple(o.reshape(batch + (model.nv,)) for o in (gq, gqd, gqdd))
    return out if f_ext is None else out + (-lam.reshape(batch + (model.nb, 6)),)


def link_vjp(model: Model, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, gR: torch.Tensor,
             gp: torch.Tensor, gv: torch.Tensor, ga: torch.Tensor):
    """VJP of :func:`torch_cmtm._cpp.link_kinematics` (link R, p world; v, dv link frame; no gravity) w.r.t.
    (dq tangent, qd, qdd), the forward pass recomputed per sample in C++. Each result is (..., nv)."""
    fn = "torch_cmtm link_vjp"
    _need()
    batch, dt = tuple(q.shape[:-1]), q.dtype
    F = lambda name, x, inner: _flat(fn, name, x, batch, inner, dt)
    ints, reals = flat_model(model, dt)
    L = len(model.link_names)
    out = torch.ops.torch_cmtm.link_vjp.default(
        ints, reals, F("q", q, (model.nq,)), F("qd", qd, (model.nv,)), F("qdd", qdd, (model.nv,)),
        F("gR", gR, (L, 3, 3)), F("gp", gp, (L, 3)), F("gv", gv, (L, 6)), F("ga", ga, (L, 6)))
    return tuple(o.reshape(batch + (model.nv,)) for o in out)


def coordinate_grad(model: Model, q: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """C++ twin of :func:`torch_cmtm.autograd.tangent_to_coordinate_grad` (..., nv) -> (..., nq)."""
    fn = "torch_cmtm coordinate_grad"
    _need()
    batch, dt = tuple(q.shape[:-1]), q.dtype
    ints, reals = flat_model(model, dt)
    out = torch.ops.torch_cmtm.coordinate_grad(ints, reals, _flat(fn, "q", q, batch, (model.nq,), dt),
                                               _flat(fn, "g", g, batch, (model.nv,), dt))
    return out.reshape(batch + (model.nq,))


def rnea_jacobians(model: Model, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, base_acc: torch.Tensor,
                   f_ext: Optional[torch.Tensor] = None):
    """:func:`dynamics_jacobians` from the inputs, the forward states computed per sample in C++:
    ``(dtau (..., 3, nv, nv), dF (..., 3, 6, nv))``; ``f_ext`` (..., nb, 6) optional body-frame wrenches."""
    batch, F, args = _state_args("torch_cmtm rnea_jacobians", model, q, qd, qdd, base_acc)
    fe = None if f_ext is None else F("f_ext", f_ext, (model.nb, 6))
    dtau, dF = torch.ops.torch_cmtm.rnea_jacobians(*args, fe)
    nv = model.nv
    return dtau.reshape(batch + (3, nv, nv)), dF.reshape(batch + (3, 6, nv))


def dynamics_jacobians(model: Model, bs, fr, qd: torch.Tensor):
    """Full Jacobians of tau (Eq. 38) and F_ex (Eq. 41) w.r.t. (dq tangent, qd, qdd) by Eq. (33)'s recursion:
    ``(dtau (..., 3, nv, nv), dF (..., 3, 6, nv))``, the leading 3 indexing dq, dqd, dqdd."""
    fn = "torch_cmtm dynamics_jacobians"
    batch, ints, reals, F, st = _setup(fn, model, bs, qd)
    nb, nv = model.nb, model.nv
    dtau, dF = torch.ops.torch_cmtm.dynamics_jacobians(ints, reals, F("bs.R", bs.R, (nb, 3, 3)),
                                                       F("bs.p", bs.p, (nb, 3)), F("bs.v", bs.v, (nb, 6)),
                                                       st["vp"], st["ap"], F("fr.fj", fr.fj, (nb, 6)), st["qd"])
    return dtau.reshape(batch + (3, nv, nv)), dF.reshape(batch + (3, 6, nv))


def state_jacobians(model: Model, bs, qd: torch.Tensor) -> torch.Tensor:
    """``J_(b,k)`` of Eq. (27) for every body: d(alpha, v, dv of b)/d(dq, dqd, dqdd), (..., nb, 3, 18, nv)."""
    fn = "torch_cmtm state_jacobians"
    batch, ints, reals, F, st = _setup(fn, model, bs, qd)
    J = torch.ops.torch_cmtm.state_jacobians(ints, reals, st["Rr"], st["pr"], st["vp"], st["ap"], st["qd"])
    return J.reshape(batch + (model.nb, 3, 18, model.nv))


def aba(model: Model, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, base_acc: torch.Tensor,
        pivot_min: torch.Tensor, f_ext: Optional[torch.Tensor] = None, save_factors: bool = False):
    """Forward dynamics by the articulated-body algorithm (csrc/aba.h), the twin of
    :func:`torch_cmtm.algorithms.forward_dynamics.aba`: ``(qdd (..., nv), singular (nb,) bool, factors)``
    with ``factors`` (N, F) the factorisation of M for :func:`aba_solve` when ``save_factors`` (else None)."""
    fn = "torch_cmtm aba"
    batch, F, (ints, reals, q2, qd2, tau2, ba) = _state_args(fn, model, q, qd, tau, base_acc)
    fe = None if f_ext is None else F("f_ext", f_ext, (model.nb, 6))
    qdd, singular, fac = torch.ops.torch_cmtm.aba(ints, reals, q2, qd2, tau2, ba, pivot_min.detach().to(q.dtype),
                                                  model.nb, fe, bool(save_factors))
    return qdd.reshape(batch + (model.nv,)), singular, (fac if save_factors else None)


def aba_solve(model: Model, factors: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``M(q)^-1 x`` (..., nv) in O(n) from the ``factors`` :func:`aba` saved at q (csrc/aba.h)."""
    ints, reals = flat_model(model, x.dtype)
    out = torch.ops.torch_cmtm.aba_solve(ints, reals, factors, x.detach().reshape(math.prod(x.shape[:-1]), model.nv))
    return out.reshape(x.shape)


def mass_matrix_solve(model: Model, M: torch.Tensor, B: torch.Tensor, pivot_min: torch.Tensor, alpha: float = 1.0,
                      with_inverse: bool = False):
    """``alpha M^-1 B`` for blocks ``B`` (..., c, nv, k) by the sparse LTDL factorisation of ``M`` (..., nv, nv)
    (csrc/mass_matrix_solve.cpp, the twin of ``forward_dynamics.ltdl_factor``/``ltdl_solve``), and
    ``M^-1`` itself when ``with_inverse``. Returns ``(X (..., c, nv, k), Minv (..., nv, nv) or None,
    singular (nv,) bool)``. Views whose per-sample block is contiguous are read without a copy."""
    nv = model.nv
    batch = tuple(M.shape[:-2])
    N = math.prod(batch)
    ints, reals = flat_model(model, M.dtype)

    def flat(x, inner):
        x = x.detach().reshape((N,) + inner)
        ok = all(x.stride(d) == math.prod(x.shape[d + 1:]) or x.shape[d] == 1 for d in range(1, x.dim()))
        return x if ok else x.contiguous()

    X, Minv, singular = torch.ops.torch_cmtm.mass_matrix_solve(
        ints, reals, flat(M, (nv, nv)), flat(B, tuple(B.shape[-3:])), pivot_min.detach().to(M.dtype),
        float(alpha), bool(with_inverse))
    X = X.reshape(batch + tuple(B.shape[-3:]))
    return X, (Minv.reshape(batch + (nv, nv)) if with_inverse else None), singular


def aba_jacobians(model: Model, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, base_acc: torch.Tensor,
                  pivot_min: torch.Tensor, f_ext: Optional[torch.Tensor] = None):
    """Forward-dynamics Jacobians fused per sample (csrc/aba_derivatives.cpp): ``(J (..., 3, nv, nv),
    singular (nb,) bool)`` with ``J[..., 0] = dqdd/dq`` (tangent), ``J[..., 1] = dqdd/dqd``,
    ``J[..., 2] = M^-1``."""
    fn = "torch_cmtm aba_jacobians"
    batch, F, (ints, reals, q2, qd2, tau2, ba) = _state_args(fn, model, q, qd, tau, base_acc)
    fe = None if f_ext is None else F("f_ext", f_ext, (model.nb, 6))
    J, singular = torch.ops.torch_cmtm.aba_jacobians(ints, reals, q2, qd2, tau2, ba, pivot_min.detach().to(q.dtype),
                                                     model.nb, fe)
    nv = model.nv
    return J.reshape(batch + (3, nv, nv)), singular
