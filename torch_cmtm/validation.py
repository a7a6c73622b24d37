"""Input checks shared by every public function: clear Python errors instead of wrong numbers."""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

import numpy as np
import torch

from ._compat import in_functorch_transform, is_functorch_wrapped
from .model import _PARAMS, Model

__all__ = ["check_state", "model_for", "gravity_acc", "base_acc_row", "check_f_ext"]


def _compiling() -> bool:
    """Under torch.compile tracing: shapes are static, values are not (no data-dependent checks)."""
    return torch.compiler.is_compiling()


def _wrapped(t: torch.Tensor) -> bool:
    """Inside torch.func transforms values cannot be inspected (no data-dependent checks there)."""
    return not _compiling() and is_functorch_wrapped(t)


def _all_finite(x: torch.Tensor) -> bool:
    """No NaN/inf in x (always true while torch.compile traces: the check needs values). CPU tensors are
    checked through a zero-copy numpy view (a few us cheaper per call than two torch ops), except inside a
    torch.func gradient transform, where even a plain tensor's ``detach()`` is wrapped (no numpy view)."""
    if _compiling():
        return True
    if x.device.type == "cpu" and not in_functorch_transform():
        return bool(np.isfinite(x.detach().numpy()).all())
    return bool(torch.isfinite(x).all())


def model_for(model: Model, dtype: torch.dtype, device: torch.device) -> Model:
    """The model's tensors in ``dtype``/``device`` (cached on the model until one of its parameters is
    assigned or edited in place, see :meth:`Model._cached`)."""
    if not isinstance(model, Model):
        raise TypeError(f"expected a torch_cmtm.Model, got {type(model).__name__}")
    if model.M.dtype == dtype and model.M.device == device:
        return model
    return model._cached(("cast", dtype, str(device)), _PARAMS, lambda: model.to(dtype=dtype, device=device))


def _as_tensor(name: str, x, like: Optional[torch.Tensor], default_dtype: torch.dtype) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    try:
        return torch.as_tensor(x, dtype=like.dtype if like is not None else default_dtype,
                               device=like.device if like is not None else None)
    except Exception as e:  # noqa: BLE001
        raise TypeError(f"{name}: expected a tensor, got {type(x).__name__}") from e


def _check_like(fn: str, name: str, x: torch.Tensor, q: torch.Tensor) -> None:
    """``x`` is float32/float64 with the dtype and device of ``q``."""
    if x.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{fn}: {name} must be float32 or float64, got {x.dtype}")
    if x.dtype != q.dtype:
        raise TypeError(f"{fn}: mixed dtypes: q is {q.dtype} but {name} is {x.dtype}")
    if x.device != q.device:
        raise ValueError(f"{fn}: mixed devices: q is on {q.device} but {name} is on {x.device}")


def check_state(model: Model, fn: str, q, qd=None, qdd=None, need: Sequence[str] = ("q",),
                check_finite: bool = True, names: Sequence[str] = ("q", "qd", "qdd")
                ) -> Tuple[Model, torch.Tensor, Optional[torch.Tensor], Optional[torch.Tensor]]:
    """Validate (q, qd, qdd) against ``model``; missing optional ones become zeros.

    Returns the model cast to the inputs' dtype/device and the three tensors (same batch shape).
    ``names`` are the argument names errors use (e.g. ``("q", "qd", "tau")`` for forward dynamics);
    ``need`` refers to the default names.
    """
    if not isinstance(model, Model):
        raise TypeError(f"{fn}: first argument must be a torch_cmtm.Model, got {type(model).__name__}")
    label = dict(zip(("q", "qd", "qdd"), names))
    q = _as_tensor("q", q, None, model.dtype)
    vals = {"q": q, "qd": qd, "qdd": qdd}
    for k in ("qd", "qdd"):
        if vals[k] is None:
            if k in need:
                raise TypeError(f"{fn}: {label[k]} is required")
        else:
            vals[k] = _as_tensor(label[k], vals[k], q, model.dtype)
    sizes = {"q": model.nq, "qd": model.nv, "qdd": model.nv}
    for k0, x in vals.items():
        if x is None:
            continue
        k = label[k0]
        _check_like(fn, k, x, q)
        if x.dim() == 0 or x.shape[-1] != sizes[k0]:
            raise ValueError(f"{fn}: {k} has shape {tuple(x.shape)}, expected (..., {sizes[k0]}) for model "
                             f"{model.name!r} (n{'q' if k0 == 'q' else 'v'} = {sizes[k0]})")
        if x.shape[:-1] != q.shape[:-1]:
            raise ValueError(f"{fn}: batch shapes differ: q is {tuple(q.shape)}, {k} is {tuple(x.shape)}")
        if check_finite and not _wrapped(x) and not _all_finite(x):
            raise ValueError(f"{fn}: {k} contains non-finite values (NaN or inf)")
    m = model_for(model, q.dtype, q.device)
    batch = q.shape[:-1]
    qd = vals["qd"] if vals["qd"] is not None else q.new_zeros(batch + (model.nv,))
    qdd = vals["qdd"] if vals["qdd"] is not None else q.new_zeros(batch + (model.nv,))
    return m, q, qd, qdd


def base_acc_row(model: Model) -> torch.Tensor:
    """The model's own base acceleration ``[-g; 0]`` (6,), built once (rebuilt if ``model.gravity`` changes)."""
    g = model.gravity
    if _compiling():
        return torch.cat((-g, torch.zeros_like(g)), -1)
    return model._cached("gravity_acc", ("gravity",), lambda: torch.cat((-g, torch.zeros_like(g)), -1))


def gravity_acc(model: Model, gravity, like: torch.Tensor) -> torch.Tensor:
    """The base acceleration ``[-g; 0]`` (the conventions page, docs/conventions.md), gravity overridable
    per call, expanded to the batch of ``like``."""
    if gravity is None:  # the model's own (cast with the model): built once
        return base_acc_row(model).expand(like.shape[:-1] + (6,))
    g = torch.as_tensor(gravity, dtype=like.dtype, device=like.device)
    if g.shape[-1:] != (3,):
        raise ValueError(f"gravity must have shape (3,) (or (..., 3)), got {tuple(g.shape)}")
    if not _wrapped(g) and not _all_finite(g):
        raise ValueError("gravity contains non-finite values")
    return torch.cat((-g, torch.zeros_like(g)), -1).expand(like.shape[:-1] + (6,))


def check_f_ext(model: Model, fn: str, f_ext, like: torch.Tensor) -> Optional[torch.Tensor]:
    """Validate external wrenches ``f_ext`` against ``model`` and the state ``like`` (q or qd).

    ``f_ext`` is (..., nb, 6): one wrench per body (``model.nb`` bodies, fixed-joint-merged links in body
    order), in the body frame, ``[force; moment]`` about the body origin. ``(nb, 6)`` (or any shape that
    broadcasts to the batch) is shared by the batch. Returns None (no wrenches) or the tensor expanded to
    ``like.shape[:-1] + (nb, 6)``.
    """
    if f_ext is None:
        return None
    f = _as_tensor("f_ext", f_ext, like, model.dtype)
    _check_like(fn, "f_ext", f, like)
    want = like.shape[:-1] + (model.nb, 6)
    if f.dim() < 2 or f.shape[-2:] != (model.nb, 6):
        raise ValueError(f"{fn}: f_ext has shape {tuple(f.shape)}, expected (..., {model.nb}, 6) for model "
                         f"{model.name!r} (one [force; moment] per body, nb = {model.nb})")
    if not _wrapped(f) and not _all_finite(f):
        raise ValueError(f"{fn}: f_ext contains non-finite values (NaN or inf)")
    if f.shape == want:
        return f
    try:
        return f.expand(want)
    except RuntimeError as e:
        raise ValueError(f"{fn}: f_ext of shape {tuple(f.shape)} does not broadcast to the batch shape "
                         f"{tuple(like.shape[:-1])} of q") from e
