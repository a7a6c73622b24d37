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
import threading

import torch

from . import _cpp
from . import _cpp_derivatives as _cppd
from . import _cpp_regressor as _cppr
from ._compat import apply_function, functorch_unwrap, is_functorch_wrapped, is_grad_tracking
from .algorithms import derivatives as der
from .algorithms import dynamics as dyn
from .algorithms import regressor as reg
from .algorithms.kinematics import BodyStates, body_states, link_states

__all__ = ["set_gradient_mode", "get_gradient_mode", "gradient_mode", "set_backend", "get_backend",
           "use_backend", "uses_cpp", "inertia_requires_grad"]

_GRAD_MODES = ("analytic", "autograd")
_BACKENDS = ("auto", "torch", "cpp")


class _Switches(threading.local):
    """The two switches, one copy per thread: every thread starts from the defaults, and a switch set
    in one thread (or a ``with`` block there) never changes what another thread computes."""

    grad_mode = "analytic"
    backend = "auto"


_STATE = _Switches()


def set_gradient_mode(mode: str) -> None:
    """Select how gradients are computed, for the calling thread.

    Args:
        mode: ``"analytic"`` (the default: custom backward passes from the paper's Jacobians) or
            ``"autograd"`` (the pure-autograd twin: autograd through the very same torch recursions,
            for tests and benchmarks).

    The setting is thread-local (other threads keep their own, starting from ``"analytic"``); prefer
    the :func:`gradient_mode` context manager, which restores the previous mode.
    """
    if mode not in _GRAD_MODES:
        raise ValueError(f"gradient mode must be 'analytic' or 'autograd', got {mode!r}")
    _STATE.grad_mode = mode


def get_gradient_mode() -> str:
    """The calling thread's gradient mode: ``"analytic"`` or ``"autograd"`` (see :func:`set_gradient_mode`)."""
    return _STATE.grad_mode


@contextlib.contextmanager
def gradient_mode(mode: str):
    """Context manager: gradient mode ``mode`` (see :func:`set_gradient_mode`) inside the block, in the
    calling thread only; the previous mode is restored on exit, exceptions included.

    >>> import torch_cmtm as tc
    >>> with tc.gradient_mode("autograd"):
    ...     tc.get_gradient_mode()
    'autograd'
    >>> tc.get_gradient_mode()
    'analytic'
    """
    old = _STATE.grad_mode
    set_gradient_mode(mode)
    try:
        yield
    finally:
        _STATE.grad_mode = old


def set_backend(name: str) -> None:
    """Select the implementation of the forward passes, for the calling thread.

    Args:
        name: ``"auto"`` (the default: the C++ extension for CPU tensors when it is built, the pure-torch
            reference otherwise), ``"torch"`` (the pure-torch reference everywhere) or ``"cpp"`` (like
            ``"auto"``, but raises at once if the extension did not load).

    The setting is thread-local; prefer the :func:`use_backend` context manager.
    """
    if name not in _BACKENDS:
        raise ValueError(f"backend must be 'auto', 'torch' or 'cpp', got {name!r}")
    if name == "cpp" and not _cpp.available():
        raise RuntimeError(f"the C++ extension torch_cmtm._C is not available: {_cpp.load_error()}")
    _STATE.backend = name


def get_backend() -> str:
    """The calling thread's backend: ``"auto"``, ``"torch"`` or ``"cpp"`` (see :func:`set_backend`)."""
    return _STATE.backend


@contextlib.contextmanager
def use_backend(name: str):
    """Context manager: backend ``name`` (see :func:`set_backend`) inside the block, in the calling
    thread only; the previous backend is restored on exit, exceptions included.

    >>> import torch_cmtm as tc
    >>> with tc.use_backend("torch"):
    ...     tc.get_backend()
    'torch'
    >>> tc.get_backend()
    'auto'
    """
    old = _STATE.backend
    set_backend(name)
    try:
        yield
    finally:
        _STATE.backend = old


def _wrapped(t: torch.Tensor) -> bool:
    """Whether ``t`` is a torch.func wrapper (never while torch.compile traces: the check is not traceable,
    and compiled graphs see plain tensors)."""
    return not torch.compiler.is_compiling() and is_functorch_wrapped(t)


def uses_cpp(q: torch.Tensor) -> bool:
    """Whether a forward pass on ``q`` goes through the C++ extension."""
    return _STATE.backend != "torch" and _cpp.available() and q.device.type == "cpu" and not _wrapped(q)


def _needs_grad(*ts) -> bool:
    return any(_wrapped(t) for t in ts) or (torch.is_grad_enabled() and any(t.requires_grad for t in ts))


def _twin(*ts) -> bool:
    return _STATE.grad_mode == "autograd" and _needs_grad(*ts)


# ---- inertial parameters with gradients ------------------------------------------------------------

def inertia_requires_grad(m) -> bool:
    """Whether the model's inertias carry a gradient (``model.with_inertial_parameters(phi)``, phi requiring
    grad, with grad mode on)."""
    return _wrapped(m.M) or (torch.is_grad_enabled() and m.M.requires_grad)


def _plain_values(t: torch.Tensor) -> torch.Tensor:
    """The values of ``t`` without autograd or torch.func grad-tracking wrappers (torch.func.grad / jacrev /
    jacfwd over the inertial parameters); a vmap over them is refused."""
    t = t.detach()
    while _wrapped(t):
        if not is_grad_tracking(t):
            raise NotImplementedError("torch_cmtm: torch.func.vmap over a model's inertial parameters is not "
                                      "supported (differentiate w.r.t. them with autograd, grad or jacrev)")
        t = functorch_unwrap(t).detach()
    return t


def _split_inertia(m):
    """``(md, dphi)``: the model with detached inertias (cached on ``m``) and ``phi - phi.detach()``, zero in
    value and carrying the gradient of the parameters ``phi`` (nb, 10) behind ``m.M``."""
    md = m._cached("detached_inertia", ("M",), lambda: m._with_inertia(_plain_values(m.M)))
    phi = reg.parameters_from_inertia(m.M)
    return md, phi - phi.detach()


def _inertia_free(fn):
    """``fn(m, ...)`` does not depend on the inertias' gradient: run it on the detached model."""
    @functools.wraps(fn)
    def wrapper(m, *args, **kwargs):
        if inertia_requires_grad(m):
            m = _split_inertia(m)[0]
        return fn(m, *args, **kwargs)
    return wrapper


def _linear_in_inertia(term):
    """``fn(m, q, ...)`` is linear in the inertial parameters phi, ``fn = Y phi`` with ``Y = term(md, q, ...)``
    (..., nb, 10) its regressor: returns ``fn(md, ...) + einsum(Y, phi - phi.detach())``, the value with
    detached inertias plus a zero-valued term carrying the exact gradient w.r.t. phi."""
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


def _torque_term(md, q, qd, qdd, base_acc, f_ext=None):  # f_ext enters linearly, independent of phi
    return regressor_values(md, q, qd, qdd, base_acc, "torque")


def _wrench_term(md, q, qd, qdd, base_acc, f_ext=None):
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
def forward_states(m, q, qd, qdd, base_acc, with_forces: bool, f_ext=None):
    """Values of one forward pass (no autograd graph): body states and, if asked, forces (with the
    external wrenches ``f_ext`` (..., nb, 6) subtracted, when given)."""
    if uses_cpp(q) and hasattr(_cpp, "forward"):
        if f_ext is None or not with_forces:
            return _cpp.forward(m, q, qd, qdd, base_acc, with_forces)
        bs = _cpp.forward(m, q, qd, qdd, base_acc, False)[0]
        with torch.no_grad():
            return bs, dyn.body_forces(m, bs, f_ext)
    with torch.no_grad():
        bs = body_states(m, q, qd, qdd, base_acc)
        return bs, (dyn.body_forces(m, bs, f_ext) if with_forces else None)


def _cpp_der_ok(*ts) -> bool:
    """C++ derivative kernels apply to CPU tensors outside torch.func transforms (cotangents included:
    under jacrev they are wrapped while the saved states are not)."""
    return _STATE.backend != "torch" and _cppd.available() and all(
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


def f_ext_vjp(m, bs, g_tau, g_F):
    """Cotangent (..., nb, 6) of the external wrenches of (tau, F_ex): minus the force cotangents."""
    return -der.force_cotangents(m, bs, g_tau, g_F)[0]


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
def body_kinematics(m, q, qd, qdd, base_acc=None) -> BodyStates:
    """Body states (zero base acceleration unless given), differentiable in the active gradient mode:
    C++ forward (CPU) and the analytic ``fk_vjp`` backward through :class:`~torch_cmtm.autograd.KinematicsFn`."""
    ba = _zero_acc(q) if base_acc is None else base_acc
    if _twin(q, qd, qdd):
        return body_states(m, q, qd, qdd, ba)
    if _needs_grad(q, qd, qdd):
        from .autograd import KinematicsFn
        return BodyStates(*apply_function(KinematicsFn, q, qd, qdd, m, ba))
    return forward_states(m, q, qd, qdd, ba, False)[0]


def _grad_inputs(q, qd, qdd, f_ext):
    return (q, qd, qdd) if f_ext is None else (q, qd, qdd, f_ext)


def joint_forces(m, q, qd, qdd, base_acc, f_ext=None) -> "dyn.Forces":
    """Inertial and joint constraint forces (Eqs. 18, 31). Without a gradient: one forward pass (C++ on
    the CPU). With one: the body states of :func:`body_kinematics` (analytic backward) and the closed-form
    force balance :func:`~torch_cmtm.algorithms.dynamics.joint_forces_from_world` on top, differentiated
    by autograd (a few batched ops, no recursion); the twin differentiates the torch recursion."""
    ins = _grad_inputs(q, qd, qdd, f_ext)
    if _twin(*ins):
        return dyn.body_forces(m, body_states(m, q, qd, qdd, base_acc), f_ext)
    if not _needs_grad(*ins) and not inertia_requires_grad(m):
        return forward_states(m, q, qd, qdd, base_acc, True, f_ext)[1]
    bs = body_kinematics(m, q, qd, qdd, base_acc)
    f = dyn.inertial_forces(m, bs, f_ext)
    return dyn.Forces(f, dyn.joint_forces_from_world(m, bs.R, bs.p, f))


@_inertia_free
def link_kinematics(m, q, qd, qdd):
    """Link (R, p, v, a) with zero base acceleration, differentiable in the active gradient mode: on the C++
    path one Function whose backward is the recomputing link VJP kernel; otherwise the body states'
    Function composed with the closed-form link frames."""
    if not _needs_grad(q, qd, qdd):
        if uses_cpp(q):
            return _cpp.link_kinematics(m, q, qd, qdd)
    elif not _twin(q, qd, qdd) and fused_dynamics_ok(q, qd, qdd):
        from .autograd import LinkKinematicsFn
        return apply_function(LinkKinematicsFn, q, qd, qdd, m)
    return link_states(m, body_kinematics(m, q, qd, qdd))


def _dynamics(m, q, qd, qdd, base_acc, which="both", f_ext=None):
    """(tau, F_ex), differentiable in the active gradient mode."""
    if _twin(q, qd, qdd, *([] if f_ext is None else [f_ext])):
        bs = body_states(m, q, qd, qdd, base_acc)
        fj = dyn.body_forces(m, bs, f_ext).fj
        return dyn.torques_from(m, fj), dyn.external_wrench_from(m, bs, fj)
    from .autograd import DynamicsFn
    args = (q, qd, qdd, m, base_acc, which) + (() if f_ext is None else (f_ext,))
    out = apply_function(DynamicsFn, *args)
    return out[0], out[1]


@_linear_in_inertia(_torque_term)
def rnea(m, q, qd, qdd, base_acc, f_ext=None):
    if not _needs_grad(*_grad_inputs(q, qd, qdd, f_ext)):
        if uses_cpp(q) and hasattr(_cpp, "rnea"):
            return _cpp.rnea(m, q, qd, qdd, base_acc, f_ext)
        with torch.no_grad():
            bs = body_states(m, q, qd, qdd, base_acc)
            return dyn.torques_from(m, dyn.body_forces(m, bs, f_ext).fj)
    return _dynamics(m, q, qd, qdd, base_acc, "tau", f_ext)[0]


@_linear_in_inertia(_wrench_term)
def external_wrench(m, q, qd, qdd, base_acc, f_ext=None):
    if not _needs_grad(*_grad_inputs(q, qd, qdd, f_ext)) and uses_cpp(q) and hasattr(_cpp, "external_wrench"):
        return _cpp.external_wrench(m, q, qd, qdd, base_acc, f_ext)
    return _dynamics(m, q, qd, qdd, base_acc, "wrench", f_ext)[1]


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
def regressor_values(m, q, qd, qdd, base_acc, kind, out=None):
    """The regressor of ``kind`` ("torque" or "wrench") without an autograd graph: the C++ kernel for CPU
    tensors, else the torch reference; written into ``out`` (contiguous, the result's shape) when given."""
    if uses_cpp(q) and _cppr.available():
        return _cppr.regressor(m, q.detach(), qd.detach(), qdd.detach(), base_acc.detach(), kind, out)
    with torch.no_grad():
        Y = reg.regressor_from_states(m, body_states(m, q, qd, qdd, base_acc), kind)
        return Y if out is None else out.copy_(Y)


def regressor_vjp_ok(*ts) -> bool:
    """The C++ regressor backward applies (CPU, no torch.func transform, kernels built)."""
    return _cpp_der_ok(*ts) and uses_cpp(ts[0]) and _cppr.available()


@_inertia_free
def regressor(m, q, qd, qdd, base_acc, kind):
    """The regressor of ``kind``, differentiable w.r.t. (q, qd, qdd) in the active gradient mode."""
    if _twin(q, qd, qdd):
        return reg.regressor_from_states(m, body_states(m, q, qd, qdd, base_acc), kind)
    if _needs_grad(q, qd, qdd):
        from .autograd import RegressorFn
        return apply_function(RegressorFn, q, qd, qdd, m, base_acc, kind)
    return regressor_values(m, q, qd, qdd, base_acc, kind)


@_inertia_free
def mass_matrix_values(m, q):
    """M(q) without an autograd graph: the C++ CRBA, or the torch reference."""
    if uses_cpp(q) and hasattr(_cpp, "mass_matrix"):
        return _cpp.mass_matrix(m, q)
    with torch.no_grad():
        z = q.new_zeros(q.shape[:-1] + (m.nv,))
        return dyn.mass_matrix_from(m, body_states(m, q, z, z, _zero_acc(q)))


def mass_matrix_vjp(m, q, G):
    """``d<G, M(q)>/dq`` (coordinates of q, (..., nq)): ``M_ij = tau_i(q, 0, e_j)`` (no gravity), so the sum
    over j of the inverse-dynamics VJPs at ``(q, 0, e_j)`` with cotangents ``G[:, j]``, batched over j."""
    nv = m.nv
    if nv == 0:
        return q.new_zeros(q.shape)
    batch = torch.broadcast_shapes(q.shape[:-1], G.shape[:-2])
    qe = q.expand(batch + (q.shape[-1],)).unsqueeze(-2).expand(batch + (nv, q.shape[-1]))
    eye = torch.eye(nv, dtype=q.dtype, device=q.device).expand(batch + (nv, nv))
    gq = rnea_vjp(m, qe, torch.zeros_like(eye), eye, _zero_acc(qe), G.expand(batch + (nv, nv)).transpose(-1, -2),
                  None)[0]
    return gq.sum(-2)


@_linear_in_inertia(_mass_matrix_term)
def mass_matrix(m, q):
    if not _needs_grad(q):
        return mass_matrix_values(m, q)
    if _twin(q):  # the autograd twin: autograd through the CRBA reference
        z = q.new_zeros(q.shape[:-1] + (m.nv,))
        return dyn.mass_matrix_from(m, body_states(m, q, z, z, _zero_acc(q)))
    from .autograd import MassMatrixFn
    return apply_function(MassMatrixFn, q, m)


def mass_matrix_inverse(m, q):
    """``M(q)^-1``, differentiable in the active gradient mode (w.r.t. the inertial parameters too:
    ``d(M^-1) = -M^-1 dM M^-1``, ``dM = dH/dphi dphi``)."""
    if inertia_requires_grad(m) and not _twin(q):
        md, dphi = _split_inertia(m)
        Minv = mass_matrix_inverse(md, q)
        with torch.no_grad():
            Mi, dH = Minv.detach(), _mass_matrix_term(md, q.detach())  # (..., nv, nv, nb, 10)
        return Minv - Mi @ torch.einsum("...ijbk,bk->...ij", dH, dphi) @ Mi
    if _twin(q):
        z = q.new_zeros(q.shape[:-1] + (m.nv,))
        return torch.linalg.inv(dyn.mass_matrix_from(m, body_states(m, q, z, z, _zero_acc(q))))
    from .autograd import MassMatrixInverseFn
    if not _needs_grad(q):
        with torch.no_grad():
            return MassMatrixInverseFn.forward(q, m)
    return apply_function(MassMatrixInverseFn, q, m)


# ---- forward dynamics ---------------------------------------------------------------------------------

def _aba_cpp_ok(*ts) -> bool:
    return uses_cpp(ts[0]) and _cpp_der_ok(*ts)


def singular_bodies_error(m, fn: str, singular: torch.Tensor) -> None:
    """Raise the error of a singular mass matrix naming the joints (and their links) whose articulated
    pivot vanished; nothing when ``singular`` (nb,) is all False (or cannot be inspected: inside torch.func
    transforms, and while torch.compile traces, as the non-finite checks of :mod:`.validation`)."""
    if torch.compiler.is_compiling() or _wrapped(singular) or not bool(singular.any()):
        return
    bodies = [int(b) for b in singular.nonzero()[:, 0]]
    names = []
    for b in bodies:  # the joint and the named links it moves (its subtree)
        links = [n for n, lb in zip(m.link_names, m.link_body) if b in m.ancestors[lb]]
        more = f", ... ({len(links)} links)" if len(links) > 4 else ""
        names.append(f"{m.body_joint_names[b]!r} (moving {', '.join(map(repr, links[:4])) or 'no named link'}{more})")
    raise ValueError(
        f"{fn}: the mass matrix of model {m.name!r} is singular: the articulated inertia along "
        f"{'joint' if len(names) == 1 else 'joints'} {', '.join(names)} is zero (not above the rounding of "
        "the inertia of the bodies it moves): massless leaf bodies, or a joint whose motion another joint "
        "already provides; forward dynamics is undefined there. Give those links mass and inertia, or make "
        "the joints fixed.")


def aba(m, q, qd, tau, base_acc, f_ext=None, fn="forward_dynamics", save_factors=False):
    """``qdd`` by the articulated-body algorithm, no autograd graph; raises on a singular mass matrix.

    ``save_factors``: return ``(qdd, factors)``, with the factorisation of ``M(q)`` for :func:`minv_apply`
    on the C++ path (None on the torch path, where the solve reruns the algorithm)."""
    from .algorithms import forward_dynamics as fd
    fac = None
    if _aba_cpp_ok(q, qd, tau, f_ext):
        qdd, singular, fac = _cppd.aba(m, q, qd, tau, base_acc, fd.pivot_thresholds(m), f_ext, save_factors)
    else:
        with torch.no_grad():
            qdd, singular = fd.aba(m, q, qd, tau, base_acc, f_ext)
    singular_bodies_error(m, fn, singular)
    return (qdd, fac) if save_factors else qdd


def minv_apply(m, q, x, fn="forward_dynamics", factors=None):
    """``M(q)^-1 x`` (..., nv) in O(n): from the ``factors`` a C++ :func:`aba` saved at q when given (and
    usable here), else by the articulated-body algorithm itself (qd = 0, no gravity, no f_ext)."""
    if factors is not None and factors.numel() and _cpp_der_ok(q, x):
        return _cppd.aba_solve(m, factors, x)
    return aba(m, q, torch.zeros_like(x), x, _zero_acc(q), None, fn)


def rnea_vjp(m, q, qd, qdd, base_acc, g_tau, g_F, f_ext=None):
    """VJP of (tau, F_ex) at (q, qd, qdd[, f_ext]) w.r.t. (q, qd, qdd[, f_ext]) from the inputs (the
    q-cotangent in the coordinates of q): the fused C++ kernel when it applies, else one torch forward pass
    and the reference VJP."""
    if fused_dynamics_ok(q, qd, qdd, g_tau, g_F, f_ext):
        return _cppd.rnea_vjp(m, q, qd, qdd, base_acc, g_tau, g_F, f_ext, coordinates=True)
    from .autograd import tangent_to_coordinate_grad
    bs, fr = forward_states(m, q, qd, qdd, base_acc, with_forces=True, f_ext=f_ext)
    gq, gqd, gqdd = dynamics_vjp(m, bs, fr, qd, g_tau, g_F)
    out = (tangent_to_coordinate_grad(m, q, gq), gqd, gqdd)
    return out if f_ext is None else out + (f_ext_vjp(m, bs, g_tau, g_F),)


def forward_dynamics(m, q, qd, tau, base_acc, f_ext=None):
    """``qdd``, differentiable in the active gradient mode (analytic: ForwardDynamicsFn). W.r.t. inertial
    parameters phi: ``ID(q, qd, FD; phi) = tau`` gives ``d qdd = -M^-1 Y(q, qd, qdd) dphi``, and FD is
    affine in tau, so that is FD at ``tau - Y dphi`` (zero-valued ``dphi``) through ForwardDynamicsFn's
    O(n) tau-gradient."""
    ins = (q, qd, tau) if f_ext is None else (q, qd, tau, f_ext)
    if inertia_requires_grad(m) and not _twin(*ins):
        md, dphi = _split_inertia(m)
        with torch.no_grad():
            qdd = aba(md, q, qd, tau, base_acc, f_ext)
            Y = _torque_term(md, q.detach(), qd.detach(), qdd, base_acc.detach())  # (..., nv, nb, 10)
        return forward_dynamics(md, q, qd, tau - torch.einsum("...jbk,bk->...j", Y, dphi), base_acc, f_ext)
    if not _needs_grad(*ins):
        return aba(m, q, qd, tau, base_acc, f_ext)
    if _twin(*ins):
        from .algorithms import forward_dynamics as fd
        qdd, singular = fd.aba(m, q, qd, tau, base_acc, f_ext)
        singular_bodies_error(m, "forward_dynamics", singular)
        return qdd
    from .autograd import ForwardDynamicsFn
    return apply_function(ForwardDynamicsFn, q, qd, tau, m, base_acc, f_ext)[0]


def mass_matrix_solve(m, M, B, alpha=1.0, with_inverse=False, fn="mass_matrix_inverse"):
    """``(alpha M^-1 B, M^-1 or None)`` for blocks ``B`` (..., c, nv, k), no autograd graph: the sparse
    LTDL factorisation (C++ on the CPU, the torch reference elsewhere); raises on a singular ``M``."""
    from .algorithms import forward_dynamics as fd
    thr = fd.pivot_thresholds(m)
    if _cpp_der_ok(M, B):
        X, Minv, singular = _cppd.mass_matrix_solve(m, M, B, thr, alpha, with_inverse)
    else:
        with torch.no_grad():
            fac = fd.ltdl_factor(m, M, thr)
            c, k = B.shape[-3], B.shape[-1]
            parts = list(B.unbind(-3)) + ([torch.eye(m.nv, dtype=M.dtype, device=M.device).expand(
                M.shape[:-2] + (m.nv, m.nv))] if with_inverse else [])
            rhs = torch.cat(parts, -1) if parts else M.new_zeros(M.shape[:-1] + (0,))
            sol = fd.ltdl_solve(m, fac, rhs)
            X = (alpha * sol[..., :c * k]).reshape(sol.shape[:-1] + (c, k)).movedim(-2, -3)
            Minv = sol[..., c * k:] if with_inverse else None
            singular = ~torch.stack(fac[2], -1).reshape(-1, m.nv).all(0) if m.nv else M.new_zeros(0, dtype=torch.bool)
    if not torch.compiler.is_compiling() and not _wrapped(singular) and bool(singular.any()):  # per dof -> body
        body_flags = torch.zeros(m.nb, dtype=torch.bool)
        body_flags[[m.dof_body[i] for i in singular.nonzero()[:, 0].tolist()]] = True
        singular_bodies_error(m, fn, body_flags)
    return X, Minv


def aba_jacobians(m, q, qd, tau, base_acc, f_ext=None, fn="forward_dynamics_jacobians"):
    """``J`` (..., 3, nv, nv): ``dqdd/dq`` (tangent), ``dqdd/dqd``, ``M^-1`` at ``qdd = FD(q, qd, tau)``, no
    graph. C++: one fused kernel per sample; elsewhere: ABA, the torque Jacobians of the torch reference at
    the solution, and the LTDL solves."""
    from .algorithms import forward_dynamics as fd
    if _aba_cpp_ok(q, qd, tau, f_ext):
        J, singular = _cppd.aba_jacobians(m, q, qd, tau, base_acc, fd.pivot_thresholds(m), f_ext)
        singular_bodies_error(m, fn, singular)
        return J
    qdd = aba(m, q, qd, tau, base_acc, f_ext, fn)
    bs, fr = forward_states(m, q, qd, qdd, base_acc, with_forces=True, f_ext=f_ext)
    dtau = dynamics_jacobians(m, bs, fr, qd)[0]
    X, Minv = mass_matrix_solve(m, dtau[..., 2, :, :], dtau[..., :2, :, :], -1.0, True, fn)
    return torch.cat((X, Minv.unsqueeze(-3)), -3)
