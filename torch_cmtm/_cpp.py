"""Loader of the C++ extension ``torch_cmtm._C`` (built by setup.py from csrc/) and its Python wrappers.

``available()`` says whether it loaded; ``TORCH_CMTM_FORCE_TORCH=1`` (or
:func:`torch_cmtm.set_backend("torch")`) forces the pure-torch path.

The wrappers have the signatures of :mod:`torch_cmtm.backend` and return the same tensors as the
pure-torch reference (:mod:`torch_cmtm.algorithms`): any leading batch dims are flattened to ``N``
for the kernels and restored afterwards; inputs are made contiguous. The kernels are CPU-only,
float32/float64, and not differentiable: calling them with tensors that require grad while grad mode
is on raises (call them inside a ``torch.autograd.Function`` or under ``torch.no_grad()``).

The model is packed once into two flat tensors, cached as ``model._cpp`` (layout in csrc/flat_model.h):
``ints = [nb, nv, nl, parent, jtype, q_start, nqj, link_body]`` (int64) and
``reals = [R0 | p0 | axis | M per body, link_R | link_p per link]`` (the model's dtype).
"""
from __future__ import annotations

import os
from typing import Tuple

import torch



def _load():
    """The AVX2 + FMA build when torch reports the CPU capable of it, else the portable one."""
    import importlib

    names = ["torch_cmtm._C"]
    if torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512"):
        names.insert(0, "torch_cmtm._C_avx2")
    err = None
    for name in names:
        try:
            return importlib.import_module(name), None
        except Exception as e:  # noqa: BLE001 - depends on the build
            err = err or e
    return None, err


_C, _LOAD_ERROR = _load()

_forced_torch = os.environ.get("TORCH_CMTM_FORCE_TORCH", "0") not in ("", "0")

__all__ = ["available", "load_error", "supports", "flat_model", "forward", "link_kinematics", "rnea",
           "external_wrench", "mass_matrix"]


def available() -> bool:
    return _C is not None and not _forced_torch


def variant() -> str:
    """Which build is loaded: ``"avx2"``, ``"portable"`` or ``"none"``."""
    if _C is None:
        return "none"
    return "avx2" if _C.__name__.endswith("_avx2") else "portable"


def load_error():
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


def flat_model(m) -> Tuple[torch.Tensor, torch.Tensor]:
    """The packed (ints, reals) of ``m``, built once and cached on ``m._cpp``."""
    cached = getattr(m, "_cpp", None)
    if cached is not None:
        return cached
    if m.M.device.type != "cpu":
        raise ValueError(f"torch_cmtm C++ kernels run on the CPU; model {m.name!r} is on {m.M.device}")
    if m.M.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"torch_cmtm C++ kernels need a float32/float64 model, got {m.M.dtype}")
    nb, nl = m.nb, len(m.link_names)
    _check_inertia_structure(m)
    ints = torch.tensor([nb, m.nv, nl] + list(m.parent) + list(m.jtype) + [int(s) for s in m.q_start]
                        + list(m.nqj) + list(m.link_body), dtype=torch.int64)
    body = torch.cat((m.R0.reshape(nb, 9), m.p0.reshape(nb, 3), m.axis.reshape(nb, 3), m.M.reshape(nb, 36)), 1)
    link = torch.cat((m.link_R.reshape(nl, 9), m.link_p.reshape(nl, 3)), 1)
    reals = torch.cat((body.reshape(-1), link.reshape(-1))).contiguous()
    if _C is not None:
        _C.check_model(ints, reals)
    m._cpp = (ints, reals)
    return m._cpp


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


def _prep(fn: str, m, q: torch.Tensor, *xs, sizes=None):
    """Validate against the model and flatten batch dims: returns (batch, q2, xs2...)."""
    _require()
    if not isinstance(q, torch.Tensor):
        raise TypeError(f"{fn}: q must be a tensor, got {type(q).__name__}")
    if q.dim() == 0 or q.shape[-1] != m.nq:
        raise ValueError(f"{fn}: q has shape {tuple(q.shape)}, expected (..., {m.nq}) for model {m.name!r}")
    batch = q.shape[:-1]
    names = ("qd", "qdd")
    out = [q.reshape(-1, m.nq)]
    for name, x in zip(names, xs):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{fn}: {name} must be a tensor, got {type(x).__name__}")
        if x.shape != batch + (m.nv,):
            raise ValueError(f"{fn}: {name} has shape {tuple(x.shape)}, expected {tuple(batch + (m.nv,))}")
        out.append(x.reshape(-1, m.nv))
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
    ints, reals = flat_model(m)
    ba = _base_acc("forward", base_acc, batch, q2.shape[0])
    out = _C.forward(ints, reals, q2, qd2, qdd2, ba, bool(with_forces))
    nb = m.nb
    shapes = [(nb, 3, 3), (nb, 3), (nb, 3, 3), (nb, 3)] + [(nb, 6)] * 6
    out = [t.reshape(batch + s) for t, s in zip(out, shapes)]
    bs = BodyStates(*out[:8])
    return bs, (Forces(*out[8:]) if with_forces else None)


def link_kinematics(m, q, qd, qdd):
    """``(R (..., L, 3, 3), p (..., L, 3), v (..., L, 6), a (..., L, 6))`` as ``backend.link_kinematics``."""
    batch, (q2, qd2, qdd2) = _prep("link_kinematics", m, q, qd, qdd)
    ints, reals = flat_model(m)
    R, p, v, a = _C.link_kinematics(ints, reals, q2, qd2, qdd2)
    L = len(m.link_names)
    return (R.reshape(batch + (L, 3, 3)), p.reshape(batch + (L, 3)), v.reshape(batch + (L, 6)),
            a.reshape(batch + (L, 6)))


def rnea(m, q, qd, qdd, base_acc, f_ext=None):
    """Joint torques ``tau`` (..., nv) (Eq. 36) by the fused C++ recursion; ``f_ext`` (..., nb, 6) optional
    body-frame external wrenches (subtracted from each body's inertial force)."""
    batch, (q2, qd2, qdd2) = _prep("rnea", m, q, qd, qdd)
    ints, reals = flat_model(m)
    ba = _base_acc("rnea", base_acc, batch, q2.shape[0])
    fe = _f_ext("rnea", m, f_ext, batch, q2.shape[0])
    return _C.rnea(ints, reals, q2, qd2, qdd2, ba, fe).reshape(batch + (m.nv,))


def external_wrench(m, q, qd, qdd, base_acc, f_ext=None):
    """``F_ex`` (..., 6) of Eq. (39), world frame about the origin (``f_ext`` as in :func:`rnea`)."""
    batch, (q2, qd2, qdd2) = _prep("external_wrench", m, q, qd, qdd)
    ints, reals = flat_model(m)
    ba = _base_acc("external_wrench", base_acc, batch, q2.shape[0])
    fe = _f_ext("external_wrench", m, f_ext, batch, q2.shape[0])
    return _C.external_wrench(ints, reals, q2, qd2, qdd2, ba, fe).reshape(batch + (6,))


def mass_matrix(m, q):
    """Joint-space inertia matrix (..., nv, nv) by the composite rigid body algorithm."""
    batch, (q2,) = _prep("mass_matrix", m, q)
    ints, reals = flat_model(m)
    return _C.mass_matrix(ints, reals, q2).reshape(batch + (m.nv, m.nv))
