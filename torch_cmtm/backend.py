"""Dispatch: C++ extension or pure torch for the forward passes; analytic autograd Functions or the
pure-autograd twin for gradients.

- Forward values come from the C++ extension for CPU tensors when it is built (``_cpp.available()``),
  otherwise from the pure-torch reference (any device). ``set_backend("torch")`` or
  ``TORCH_CMTM_FORCE_TORCH=1`` forces the reference.
- When a gradient is needed, the analytic :mod:`torch_cmtm.autograd` Functions are used
  (``set_gradient_mode("analytic")``, the default) or the very same torch recursions are differentiated
  by autograd (``set_gradient_mode("autograd")``: the twin, for tests and benchmarks).
- Inertial parameters that require grad (``model.with_inertial_parameters(phi)``): every pass runs on the
  model with detached inertias (the kernels see plain numbers); quantities linear in the parameters
  (tau, F_ex, the mass matrix) add ``einsum(Y, phi - phi.detach())`` with the detached regressor Y, zero in
  value and exactly their first-order dependence on phi; the centre of mass composes on the inertias by
  autograd (a closed form, no recursion).
"""
from __future__ import annotations

import contextlib
import functools

import torch

from . import _cpp
from . import _cpp_derivatives as _cppd
from . import _cpp_regressor as _cppr
from .algorithms import derivatives as der
from .algorithms import dynamics as dyn
from .algorithms import regressor as reg
from .algorithms.kinematics import BodyStates, body_states, link_states

__all__ = ["set_gradient_mode", "get_gradient_mode", "gradient_mode", "set_backend", "get_backend",
           "uses_cpp", "inertia_requires_grad"]

_GRAD_MODE = "analytic"
_BACKEND = "auto"


def set_gradient_mode(mode: str) -> None:
    """``"analytic"`` (custom backward from the paper's Jacobians) or ``"autograd"`` (the pure-autograd twin)."""
    global _GRAD_MODE
    if mode not in ("analytic", "autograd"):
        raise ValueError(f"gradient mode must be 'analytic' or 'autograd', got {mode!r}")
    _GRAD_MODE = mode


def get_gradient_mode() -> str:
    return _GRAD_MODE


@contextlib.contextmanager
def gradient_mode(mode: str):
    old = _GRAD_MODE
    set_gradient_mode(mode)
    try:
        yield
    finally:
        set_gradient_mode(old)


def set_backend(name: str) -> None:
    """``"auto"`` (C++ for CPU tensors when built), ``"torch"`` (pure torch everywhere) or ``"cpp"``
    (C++ required: raises if the extension did not load)."""
    global _BACKEND
    if name not in ("auto", "torch", "cpp"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'cpp', got {name!r}")
    if name == "cpp" and not _cpp.available():
        raise RuntimeError(f"the C++ extension torch_cmtm._C is not available: {_cpp.load_error()}")
    _BACKEND = name


def get_backend() -> str:
    return _BACKEND


def _wrapped(t: torch.Tensor) -> bool:
    return torch._C._functorch.is_functorch_wrapped_tensor(t)


def uses_cpp(q: torch.Tensor) -> bool:
    """Whether a forward pass on ``q`` goes through the C++ extension."""
    return _BACKEND != "torch" and _cpp.available() and q.device.type == "cpu" and not _wrapped(q)


def _needs_grad(*ts) -> bool:
    return any(_wrapped(t) for t in ts) or (torch.is_grad_enabled() and any(t.requires_grad for t in ts))


def _twin(*ts) -> bool:
    return _GRAD_MODE == "autograd" and _needs_grad(*ts)


# ---- inertial parameters with gradients ------------------------------------------------------------

def inertia_requires_grad(m) -> bool:
    """Whether the model's inertias carry a gradient (``model.with_inertial_parameters(phi)``, phi requiring
    grad, with grad mode on)."""
    return _wrapped(m.M) or (torch.is_grad_enabled() and m.M.requires_grad)


def _split_inertia(m):
    """``(md, dphi)``: the model with detached inertias (cached on ``m``) and ``phi - phi.detach()``, zero in
    value and carrying the gradient of the parameters ``phi`` (nb, 10) behind ``m.M``."""
    cached = m.__dict__.get("_detached_inertia")
    if cached is None or cached[0] is not m.M:
        cached = m._detached_inertia = (m.M, m._with_inertia(m.M.detach()))
    phi = reg.parameters_from_inertia(m.M)
    return cached[1], phi - phi.detach()


def _inertia_free(fn):
    """``fn(m, ...)`` does not depend on the inertias' gradient: run it on the detached model."""
    @functools.wraps(fn)
    def wrapper(m, *args, **kwargs):
        if inertia_requires_grad(m):
            m = _split_inertia(m)[0]
        return fn(m, *args, **kwargs)
    return wrapper


def _linear_in_inertia(term):
    """``fn(m, q, ...)`` is linear in the inertial parameters: with ``term(md, dphi, q, ...)`` its exact
    first-order dependence on them (zero in value), ``fn(md, ...) + term``."""
    def deco(fn):
        @functools.wraps(fn)
        def wrapper(m, *args):
            if not inertia_requires_grad(m):
                return fn(m, *args)
            md, dphi = _split_inertia(m)
            with torch.no_grad():
                Y = term(md, *(a.detach() if isinstance(a, torch.Tensor) else a for a in args))
            return fn(md, *args) + torch.einsum("...bk,bk->...", Y, dphi)
        return wrapper
    return deco


def _torque_term(md, q, qd, qdd, base_acc):
    return regressor_values(md, q, qd, qdd, base_acc, "torque")


def _wrench_term(md, q, qd, qdd, base_acc):
    return regressor_values(md, q, qd, qdd, base_acc, "wrench")


def _mass_matrix_term(md, q):
    """``dH_ij / dphi = Y(q, 0, e_j; g = 0)[i]``: the mass matrix is the torque of unit accelerations."""
    nv = md.nv
    eye = torch.eye(nv, dtype=q.dtype, device=q.device).expand(q.shape[:-1] + (nv, nv))
    qe = q.unsqueeze(-2).expand(q.shape[:-1] + (nv, md.nq))
    Y = regressor_values(md, qe, torch.zeros_like(eye), eye, _zero_acc(qe), "torque")  # (..., j, i, nb, 10)
    return Y.transpose(-3, -4)


# ---- primitives used by the autograd Functions ------------------------------------------------------

@_inertia_free
def forward_states(m, q, qd, qdd, base_acc, with_forces: bool):
    """Values of one forward pass (no autograd graph): body states and, if asked, forces."""
    if uses_cpp(q) and hasattr(_cpp, "forward"):
        return _cpp.forward(m, q, qd, qdd, base_acc, with_forces)
    with torch.no_grad():
        bs = body_states(m, q, qd, qdd, base_acc)
        return bs, (dyn.body_forces(m, bs) if with_forces else None)


def _cpp_der_ok(*ts) -> bool:
    """C++ derivative kernels apply to CPU tensors outside torch.func transforms (cotangents included:
    under jacrev they are wrapped while the saved states are not)."""
    return _BACKEND != "torch" and _cppd.available() and all(
        t.device.type == "cpu" and not _wrapped(t) for t in ts if t is not None)


def fused_dynamics_ok(*ts) -> bool:
    """The fused C++ rnea forward + recomputing C++ backward apply (CPU, no torch.func transform)."""
    return _cpp_der_ok(*ts) and uses_cpp(ts[0]) and hasattr(_cppd, "rnea_vjp")


# The state-based dispatchers below serve the saved-state path (a forward that ran on the torch
# reference, any device, or inside torch.func); on CPU with the extension, DynamicsFn and the Jacobian
# functions take the fused kernels (rnea_vjp, rnea_jacobians) through fused_dynamics_ok instead.
def dynamics_vjp(m, bs, fr, qd, g_tau, g_F):
    if _cpp_der_ok(qd, bs.v, g_tau, g_F):
        return _cppd.dynamics_vjp(m, bs, fr, qd, g_tau, g_F)
    return der.dynamics_vjp(m, bs, fr, qd, g_tau, g_F)


@_inertia_free
def fk_vjp(m, bs, qd, gR, gp, gv, ga):
    if _cpp_der_ok(qd, bs.v, gR, gp, gv, ga):
        return _cppd.fk_vjp(m, bs, qd, gR, gp, gv, ga)
    return der.fk_vjp(m, bs, qd, gR, gp, gv, ga)


def dynamics_jacobians(m, bs, fr, qd):
    if _cpp_der_ok(qd, bs.v):
        return _cppd.dynamics_jacobians(m, bs, fr, qd)
    return der.dynamics_jacobians(m, bs, fr, qd)


@_inertia_free
def state_jacobians(m, bs, qd):
    if _cpp_der_ok(qd, bs.v):
        return _cppd.state_jacobians(m, bs, qd)
    return der.state_jacobians(m, bs, qd)


# ---- what the public API calls ----------------------------------------------------------------------

def _zero_acc(q):
    return q.new_zeros(q.shape[:-1] + (6,))


@_inertia_free
def body_kinematics(m, q, qd, qdd) -> BodyStates:
    """Body states with zero base acceleration, differentiable in the active gradient mode."""
    if _twin(q, qd, qdd):
        return body_states(m, q, qd, qdd, _zero_acc(q))
    if _needs_grad(q, qd, qdd):
        from .autograd import KinematicsFn
        return BodyStates(*KinematicsFn.apply(q, qd, qdd, m, _zero_acc(q)))
    return forward_states(m, q, qd, qdd, _zero_acc(q), False)[0]


@_inertia_free
def link_kinematics(m, q, qd, qdd):
    if not _needs_grad(q, qd, qdd) and uses_cpp(q) and hasattr(_cpp, "link_kinematics"):
        return _cpp.link_kinematics(m, q, qd, qdd)
    return link_states(m, body_kinematics(m, q, qd, qdd))


def _dynamics(m, q, qd, qdd, base_acc, which="both"):
    """(tau, F_ex), differentiable in the active gradient mode."""
    if _twin(q, qd, qdd):
        bs = body_states(m, q, qd, qdd, base_acc)
        fj = dyn.body_forces(m, bs).fj
        return dyn.torques_from(m, fj), dyn.external_wrench_from(m, bs, fj)
    from .autograd import DynamicsFn
    out = DynamicsFn.apply(q, qd, qdd, m, base_acc, which)
    return out[0], out[1]


@_linear_in_inertia(_torque_term)
def rnea(m, q, qd, qdd, base_acc):
    if not _needs_grad(q, qd, qdd):
        if uses_cpp(q) and hasattr(_cpp, "rnea"):
            return _cpp.rnea(m, q, qd, qdd, base_acc)
        with torch.no_grad():
            bs = body_states(m, q, qd, qdd, base_acc)
            return dyn.torques_from(m, dyn.body_forces(m, bs).fj)
    return _dynamics(m, q, qd, qdd, base_acc, "tau")[0]


@_linear_in_inertia(_wrench_term)
def external_wrench(m, q, qd, qdd, base_acc):
    if not _needs_grad(q, qd, qdd) and uses_cpp(q) and hasattr(_cpp, "external_wrench"):
        return _cpp.external_wrench(m, q, qd, qdd, base_acc)
    return _dynamics(m, q, qd, qdd, base_acc, "wrench")[1]


def center_of_mass(m, q, qd, qdd, with_vel, with_acc):
    # closed form in the inertias on top of the states: autograd carries a gradient of theirs
    return dyn.com_from_states(m, body_kinematics(m, q, qd, qdd), with_vel, with_acc)


@_linear_in_inertia(_mass_matrix_term)
def mass_matrix(m, q):
    if not _needs_grad(q) and uses_cpp(q) and hasattr(_cpp, "mass_matrix"):
        return _cpp.mass_matrix(m, q)
    # dM/dq (rarely needed) is taken by autograd through the CRBA reference
    z = q.new_zeros(q.shape[:-1] + (m.nv,))
    return dyn.mass_matrix_from(m, body_states(m, q, z, z, _zero_acc(q)))


# ---- regressors (algorithms/regressor.py, csrc/regressor.cpp) ---------------------------------------

@_inertia_free
def regressor_values(m, q, qd, qdd, base_acc, kind):
    """The regressor of ``kind`` ("torque" or "wrench") without an autograd graph: the C++ kernel for CPU
    tensors, else the torch reference."""
    if uses_cpp(q) and _cppr.available():
        return _cppr.regressor(m, q.detach(), qd.detach(), qdd.detach(), base_acc.detach(), kind)
    with torch.no_grad():
        return reg.regressor_from_states(m, body_states(m, q, qd, qdd, base_acc), kind)


@_inertia_free
def regressor(m, q, qd, qdd, base_acc, kind):
    """The regressor of ``kind``, differentiable w.r.t. (q, qd, qdd) in the active gradient mode."""
    if _twin(q, qd, qdd):
        return reg.regressor_from_states(m, body_states(m, q, qd, qdd, base_acc), kind)
    if _needs_grad(q, qd, qdd):
        from .autograd import RegressorFn
        return RegressorFn.apply(q, qd, qdd, m, base_acc, kind)
    return regressor_values(m, q, qd, qdd, base_acc, kind)
