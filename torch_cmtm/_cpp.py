"""Loader of the C++ extension (built by setup.py from csrc/), the one model packing, and the Python
wrappers of the forward kernels.

``available()`` says whether it loaded; ``TORCH_CMTM_FORCE_TORCH=1`` (or
:func:`torch_cmtm.set_backend("torch")`) forces the pure-torch path.

Every kernel is a torch custom operator, ``torch.ops.torch_cmtm.*`` (schemas in csrc/*.cpp; importing
the extension registers them), with a fake (meta) implementation registered in
:mod:`torch_cmtm._cpp_fake` so that ``torch.compile`` can trace calls to them. The wrappers here have the
signatures of :mod:`torch_cmtm.backend` and return the same tensors as the pure-torch reference
(:mod:`torch_cmtm.algorithms`): any leading batch dims are flattened to ``N`` for the kernels and restored
afterwards. The kernels are CPU-only, float32/float64, and not differentiable: calling them with tensors
that require grad while grad mode is on raises (the autograd Functions of :mod:`torch_cmtm.autograd` call
them inside their forward and backward).

The model is packed once into two flat tensors, cached as ``model._cpp`` (layout in csrc/flat_model.h):
``ints = [nb, nv, nl, parent, jtype, q_start, nqj, link_body]`` (int64) and
``reals = [R0 | p0 | axis | M per body, link_R | link_p per link]`` (the model's dtype). :func:`packed`
is the only place that builds it; every kernel (forward passes and derivatives) takes it.
"""
from __future__ import annotations

import math
import os
import warnings
from typing import Tuple

import torch

from ._compat import in_functorch_transform
from .model import _GEOMETRY, Model
from .validation import base_acc_row, model_for

__all__ = ["ExtensionWarning", "available", "variant", "load_error", "supports", "packed", "flat_model",
           "forward", "link_kinematics", "rnea", "external_wrench", "mass_matrix", "rnea_fast"]

# widest first: the build torch_cmtm loads where torch reports the CPU capable of it
_VARIANTS = (("avx512", "torch_cmtm._C_avx512", ("AVX512",)), ("avx2", "torch_cmtm._C_avx2", ("AVX2", "AVX512")),
             ("portable", "torch_cmtm._C", None))


def _load():
    """The widest build the CPU supports (torch's reported capability), else the portable one."""
    import importlib

    cap = torch.backends.cpu.get_cpu_capability()
    err = None
    for key, name, caps in _VARIANTS:
        if caps is not None and cap not in caps:
            continue
        try:
            return importlib.import_module(name), key, None
        except Exception as e:  # noqa: BLE001 - depends on the build
            if err is None or isinstance(err, ModuleNotFoundError):  # keep the most telling error
                err = e
    return None, "none", err


class ExtensionWarning(RuntimeWarning):
    """Issued once, at import, when the C++ extension ``torch_cmtm._C`` did not load: every call then
    takes the (slower on CPU) pure-torch path. Not issued when ``TORCH_CMTM_FORCE_TORCH=1`` or
    ``TORCH_CMTM_NO_EXT=1`` is set (the pure-torch path on purpose)."""


def _flag(name: str) -> bool:
    return os.environ.get(name, "0") not in ("", "0")


_C, _VARIANT, _LOAD_ERROR = _load()

_forced_torch = _flag("TORCH_CMTM_FORCE_TORCH")

if _C is None and not (_forced_torch or _flag("TORCH_CMTM_NO_EXT")):
    warnings.warn(f"torch_cmtm: the C++ extension torch_cmtm._C did not load ({type(_LOAD_ERROR).__name__}: "
                  f"{_LOAD_ERROR}); every call takes the pure-torch path, which is slower on the CPU. Build it "
                  "against the installed torch with `pip install --no-build-isolation -e .` in the source "
                  "checkout (see README.md); set TORCH_CMTM_FORCE_TORCH=1 (or TORCH_CMTM_NO_EXT=1 for a "
                  "pure-torch install) to use the pure-torch path without this warning.",
                  ExtensionWarning, stacklevel=2)

if _C is not None:
    from . import _cpp_fake

    _cpp_fake.register()
    _OPS = torch.ops.torch_cmtm
    # OpOverloads: about half the Python cost per call of the overload packets
    _rnea_op, _wrench_op = _OPS.rnea.default, _OPS.external_wrench.default
    _forward_op, _links_op, _mass_op = _OPS.forward.default, _OPS.link_kinematics.default, _OPS.mass_matrix.default
    _rnea_call = _rnea_op._op  # the C++ callable behind the overload (one Python frame less per call)
    _rnea_vjp_call = _OPS.rnea_vjp.default._op


def available() -> bool:
    """Whether the C++ kernels serve calls: the extension loaded and ``TORCH_CMTM_FORCE_TORCH`` is not set."""
    return _C is not None and not _forced_torch


def variant() -> str:
    """Which build is loaded: ``"avx512"``, ``"avx2"``, ``"portable"`` or ``"none"``."""
    return _VARIANT


def load_error():
    """The exception that stopped the extension from loading (``None`` when it loaded)."""
    return _LOAD_ERROR


def _require():
    if _C is None:
        raise RuntimeError(f"torch_cmtm._C (the C++ extension) is not built or failed to load: {_LOAD_ERROR!r}; "
                           "build it with `pip install --no-build-isolation -e .`")


def supports(m, *tensors) -> bool:
    """Whether the C++ kernels can serve this call: extension loaded (and not forced off), CPU float32/64
    tensors of the model's dtype, and no autograd graph to record."""
    if not available() or m.M.device.type != "cpu":
        return False
    grad = torch.is_grad_enabled()
    for t in tensors:
        if t is None:
            continue
        if t.device.type != "cpu" or t.dtype != m.M.dtype or (grad and t.requires_grad):
            return False
    return True


@torch._dynamo.assume_constant_result
def packed(m) -> Tuple[torch.Tensor, torch.Tensor]:
    """The packed ``(ints, reals)`` of ``m`` (csrc/flat_model.h), built once and cached on ``m`` until one
    of its parameters is assigned or edited in place (:meth:`Model._cached`; ``m._cpp`` shows it).

    For a model in another dtype than the one needed, pack ``validation.model_for(m, dtype, "cpu")``
    (the cast model is cached on ``m`` and carries its own packing). ``torch.compile`` runs this eagerly
    while tracing and keeps the result as constants of the graph (a model changed afterwards needs
    ``torch._dynamo.reset()``)."""
    return m._cached("cpp_flat", _GEOMETRY, lambda: _pack(m))


def _pack(m) -> Tuple[torch.Tensor, torch.Tensor]:
    _require()
    if m.M.device.type != "cpu":
        raise ValueError(f"torch_cmtm C++ kernels run on the CPU; model {m.name!r} is on {m.M.device}")
    if m.M.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"torch_cmtm C++ kernels need a float32/float64 model, got {m.M.dtype}")
    nb, nl = m.nb, len(m.link_names)
    _check_inertia_structure(m)
    ints = torch.tensor([nb, m.nv, nl] + list(m.parent) + list(m.jtype) + [int(s) for s in m.q_start]
                        + list(m.nqj) + list(m.link_body), dtype=torch.int64)
    d = lambda t: t.detach()
    body = torch.cat((d(m.R0).reshape(nb, 9), d(m.p0).reshape(nb, 3), d(m.axis).reshape(nb, 3),
                      d(m.M).reshape(nb, 36)), 1)
    link = torch.cat((d(m.link_R).reshape(nl, 9), d(m.link_p).reshape(nl, 3)), 1)
    reals = torch.cat((body.reshape(-1), link.reshape(-1))).contiguous()
    # subnormal constants (float32 casts of URDF inertias: Talos has products of 1e-44) become zeros: a
    # multiplication by one costs a microcode assist of ~100 cycles (1.5x slower float32 Jacobians) for a
    # change far below the dtype's resolution
    reals = torch.where(reals.abs() < torch.finfo(reals.dtype).tiny, torch.zeros((), dtype=reals.dtype), reals)
    _OPS.check_model(ints, reals)
    return ints, reals


flat_model = packed  # the name the tests and benchmarks of earlier versions use


def _check_inertia_structure(m) -> None:
    """The kernels read ``M`` as the rigid-body inertia of Eq. (16), ``[[m E, -[h x]], [[h x], I]]``
    (csrc/small_matrix.h::mv_inertia); refuse any other 6x6 instead of computing wrong forces."""
    M = m.M.detach().to(torch.float64)
    scale = 1.0 + float(M.abs().max()) if M.numel() else 1.0
    tol = (1e-9 if m.M.dtype == torch.float64 else 1e-5) * scale
    eye = torch.eye(3, dtype=torch.float64)
    H = M[:, 3:, :3]
    bad = ((M[:, :3, :3] - M[:, :1, :1] * eye).abs().amax((-1, -2)) > tol) \
        | ((M[:, :3, 3:] - H.transpose(-1, -2)).abs().amax((-1, -2)) > tol) \
        | ((H + H.transpose(-1, -2)).abs().amax((-1, -2)) > tol) \
        | ((M[:, 3:, 3:] - M[:, 3:, 3:].transpose(-1, -2)).abs().amax((-1, -2)) > tol)
    if bool(bad.any()):
        b = int(bad.nonzero()[0, 0])
        raise ValueError(f"torch_cmtm C++ kernels: body {b} of model {m.name!r} has a 6x6 inertia that is not "
                         "of the rigid-body form [[m E, -[h x]], [[h x], I]] of Eq. (16); use the torch backend")


def _prep(fn: str, m, q: torch.Tensor, *xs):
    """Validate against the model and flatten batch dims: returns (batch, [q2, xs2...])."""
    _require()
    if not isinstance(q, torch.Tensor):
        raise TypeError(f"{fn}: q must be a tensor, got {type(q).__name__}")
    if q.dim() == 0 or q.shape[-1] != m.nq:
        raise ValueError(f"{fn}: q has shape {tuple(q.shape)}, expected (..., {m.nq}) for model {m.name!r}")
    batch = q.shape[:-1]
    N = math.prod(batch)  # explicit: reshape(-1, 0) is ambiguous for nv == 0
    names = ("qd", "qdd")
    out = [q.reshape(N, m.nq)]
    for name, x in zip(names, xs):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{fn}: {name} must be a tensor, got {type(x).__name__}")
        if x.shape != batch + (m.nv,):
            raise ValueError(f"{fn}: {name} has shape {tuple(x.shape)}, expected {tuple(batch + (m.nv,))}")
        out.append(x.reshape(N, m.nv))
    if torch.is_grad_enabled() and any(t.requires_grad for t in (q,) + tuple(xs)):
        raise RuntimeError(f"{fn}: the C++ kernels are not differentiable; inputs require grad (use the torch "
                           "backend, a custom autograd Function, or torch.no_grad())")
    return batch, out


def _base_acc(fn: str, base_acc: torch.Tensor, batch, N: int) -> torch.Tensor:
    """(6,) when the base acceleration is shared by the batch (the usual gravity), else (N, 6)."""
    if not isinstance(base_acc, torch.Tensor):
        raise TypeError(f"{fn}: base_acc must be a tensor, got {type(base_acc).__name__}")
    if base_acc.shape[-1:] != (6,):
        raise ValueError(f"{fn}: base_acc has shape {tuple(base_acc.shape)}, expected (..., 6)")
    if torch.is_grad_enabled() and base_acc.requires_grad:
        raise RuntimeError(f"{fn}: the C++ kernels are not differentiable; base_acc requires grad")
    if base_acc.dim() == 1:
        return base_acc
    try:
        ba = torch.broadcast_to(base_acc, batch + (6,))
    except RuntimeError as e:
        raise ValueError(f"{fn}: base_acc of shape {tuple(base_acc.shape)} does not broadcast to the batch "
                         f"shape {tuple(batch)}") from e
    if N > 0 and all(s == 0 for s in ba.stride()[:-1]):
        return ba.reshape(-1, 6)[0]  # one row, shared (e.g. gravity expanded by validation.gravity_acc)
    return ba.reshape(N, 6)


def _f_ext(fn: str, m, f_ext, batch, N: int):
    """External wrenches (..., nb, 6) as the kernels' contiguous (N, nb, 6), or None."""
    if f_ext is None:
        return None
    if not isinstance(f_ext, torch.Tensor):
        raise TypeError(f"{fn}: f_ext must be a tensor, got {type(f_ext).__name__}")
    if f_ext.shape[-2:] != (m.nb, 6):
        raise ValueError(f"{fn}: f_ext has shape {tuple(f_ext.shape)}, expected (..., {m.nb}, 6)")
    if torch.is_grad_enabled() and f_ext.requires_grad:
        raise RuntimeError(f"{fn}: the C++ kernels are not differentiable; f_ext requires grad")
    try:
        f = torch.broadcast_to(f_ext, tuple(batch) + (m.nb, 6))
    except RuntimeError as e:
        raise ValueError(f"{fn}: f_ext of shape {tuple(f_ext.shape)} does not broadcast to the batch shape "
                         f"{tuple(batch)}") from e
    return f.reshape(N, m.nb, 6).contiguous()


def forward(m, q, qd, qdd, base_acc, with_forces: bool = False):
    """``(BodyStates, Forces or None)`` as ``kinematics.body_states`` / ``dynamics.body_forces``."""
    from .algorithms.dynamics import Forces
    from .algorithms.kinematics import BodyStates

    batch, (q2, qd2, qdd2) = _prep("forward", m, q, qd, qdd)
    ints, reals = packed(m)
    ba = _base_acc("forward", base_acc, batch, q2.shape[0])
    out = _forward_op(ints, reals, q2, qd2, qdd2, ba, bool(with_forces), m.nb)
    nb = m.nb
    shapes = [(nb, 3, 3), (nb, 3), (nb, 3, 3), (nb, 3)] + [(nb, 6)] * 6
    n = 10 if with_forces else 8
    out = [t.reshape(batch + s) for t, s in zip(out[:n], shapes)]
    bs = BodyStates(*out[:8])
    return bs, (Forces(*out[8:]) if with_forces else None)


def link_kinematics(m, q, qd, qdd):
    """``(R (..., L, 3, 3), p (..., L, 3), v (..., L, 6), a (..., L, 6))`` as ``backend.link_kinematics``."""
    batch, (q2, qd2, qdd2) = _prep("link_kinematics", m, q, qd, qdd)
    ints, reals = packed(m)
    L = len(m.link_names)
    R, p, v, a = _links_op(ints, reals, q2, qd2, qdd2, L)
    return (R.reshape(batch + (L, 3, 3)), p.reshape(batch + (L, 3)), v.reshape(batch + (L, 6)),
            a.reshape(batch + (L, 6)))


def rnea(m, q, qd, qdd, base_acc, f_ext=None):
    """Joint torques ``tau`` (..., nv) (Eq. 36) by the fused C++ recursion; ``f_ext`` (..., nb, 6) optional
    body-frame external wrenches (subtracted from each body's inertial force)."""
    batch, (q2, qd2, qdd2) = _prep("rnea", m, q, qd, qdd)
    ints, reals = packed(m)
    ba = _base_acc("rnea", base_acc, batch, q2.shape[0])
    fe = _f_ext("rnea", m, f_ext, batch, q2.shape[0])
    return _rnea_op(ints, reals, q2, qd2, qdd2, ba, fe).reshape(batch + (m.nv,))


def external_wrench(m, q, qd, qdd, base_acc, f_ext=None):
    """``F_ex`` (..., 6) of Eq. (39), world frame about the origin (``f_ext`` as in :func:`rnea`)."""
    batch, (q2, qd2, qdd2) = _prep("external_wrench", m, q, qd, qdd)
    ints, reals = packed(m)
    ba = _base_acc("external_wrench", base_acc, batch, q2.shape[0])
    fe = _f_ext("external_wrench", m, f_ext, batch, q2.shape[0])
    return _wrench_op(ints, reals, q2, qd2, qdd2, ba, fe).reshape(batch + (6,))


def mass_matrix(m, q):
    """Joint-space inertia matrix (..., nv, nv) by the composite rigid body algorithm."""
    batch, (q2,) = _prep("mass_matrix", m, q)
    ints, reals = packed(m)
    return _mass_op(ints, reals, q2).reshape(batch + (m.nv, m.nv))


_FLOATS = (torch.float32, torch.float64)
_backend = _RneaFn = None  # torch_cmtm.backend and autograd.RneaFn, bound on first use (they import this module)


def rnea_fast(model, q, qd, qdd):
    """``inverse_dynamics`` with the model's gravity on the kernels alone when it can, else None.

    The common call (CPU tensors of one float dtype and the same shape, no torch.func transform, the C++
    backend on, no gradient w.r.t. the inertial parameters) skips the general validation: the shape and
    dtype tests here are the same, and the kernel itself rejects non-finite values (a ValueError, on which
    this returns None so that the full path names the offending input). The kernel takes one state (nv,)
    or a batch (N, nv) as they are; other batch shapes are flattened. With a gradient to record (analytic
    gradient mode) the call goes through :class:`torch_cmtm.autograd.RneaFn` (one kernel forward, one
    kernel backward). Any other call returns None.
    """
    global _backend, _RneaFn
    if _backend is None:
        from . import backend as _b
        from .autograd import RneaFn
        _backend, _RneaFn = _b, RneaFn
    if _backend._STATE.backend == "torch" or _C is None or _forced_torch or type(model) is not Model:
        return None
    T = torch.Tensor
    if not (isinstance(q, T) and isinstance(qd, T) and isinstance(qdd, T)):
        return None
    shape, dt = q.shape, q.dtype
    nv = model.nv
    if (not shape or shape[-1] != nv or nv != model.nq or nv == 0 or qd.shape != shape or qdd.shape != shape
            or qd.dtype is not dt or qdd.dtype is not dt or not (q.is_cpu and qd.is_cpu and qdd.is_cpu)):
        return None
    grad = False
    if torch.is_grad_enabled():
        if model.M.requires_grad:
            return None  # a gradient w.r.t. the inertial parameters behind model.M: the general path
        grad = q.requires_grad or qd.requires_grad or qdd.requires_grad
        if grad and _backend._STATE.grad_mode != "analytic":
            return None
    if in_functorch_transform():
        return None
    m = model
    if model.M.dtype is not dt:
        if dt not in _FLOATS or model.M.device.type != "cpu":
            return None
        m = model_for(model, dt, model.M.device)
    ints, reals = packed(m)
    ba = base_acc_row(m)
    try:
        if grad:
            if len(shape) == 2:
                return _RneaFn.apply(q, qd, qdd, (ints, reals, ba))
            flat = (x.reshape(-1, nv) for x in (q, qd, qdd))
            return _RneaFn.apply(*flat, (ints, reals, ba)).reshape(shape)
        if len(shape) <= 2:
            return _rnea_call(ints, reals, q, qd, qdd, ba)
        tau = _rnea_call(ints, reals, q.reshape(-1, nv), qd.reshape(-1, nv), qdd.reshape(-1, nv), ba)
    except ValueError:
        return None
    return tau.reshape(shape)
