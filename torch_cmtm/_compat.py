"""The few private torch internals torch_cmtm relies on, in one place.

Why they are needed:

- Inside ``torch.func`` transforms (``vmap``, ``jacrev``, ...) tensors are *functorch-wrapped*: their
  values cannot be read (no ``float(x)``, no numpy view, no C++ kernel on raw pointers). The input
  checks skip data-dependent tests for such tensors and the dispatcher sends them to the pure-torch
  path. torch has no public predicate for this, so :func:`is_functorch_wrapped` calls
  ``torch._C._functorch.is_functorch_wrapped_tensor``.
- The analytic backward refuses ``create_graph=True`` (double backward) but must accept the backward
  that ``torch.func.jacrev`` runs with grad mode on; :func:`in_functorch_transform` tells the two apart
  with ``torch._C._functorch.peek_interpreter_stack``.
- Gradients with respect to a model's inertial parameters under ``torch.func.grad``/``jacrev`` need the
  plain values behind the grad-tracking wrappers (the C++ kernels read raw numbers):
  :func:`is_grad_tracking` and :func:`functorch_unwrap` call ``torch._C._functorch.is_gradtrackingtensor`` and
  ``get_unwrapped``.
- Cached tensors derived from a model attribute (the base acceleration ``[-g; 0]`` from
  ``model.gravity``) are rebuilt when the attribute is modified in place; :func:`tensor_version` reads
  ``Tensor._version``, the in-place modification counter autograd keeps.
- ``torch.autograd.Function.apply`` of a Function with ``setup_context`` binds the arguments to the
  signature of ``forward`` with ``inspect.signature`` on every call (~19 us, more than a Panda
  ``inverse_dynamics``). :func:`apply_function` passes every argument explicitly and calls the C
  implementation behind it (``torch._C._FunctionBase.apply``) directly, outside ``torch.func`` transforms
  and ``torch.compile`` tracing (which keep the public ``apply``).

A torch upgrade that moves any of these breaks this module only (``tests/test_compat.py`` checks each
shim on plain, grad-requiring and ``vmap``/``jacrev``-wrapped tensors).
"""
from __future__ import annotations

import torch

__all__ = ["is_functorch_wrapped", "in_functorch_transform", "tensor_version", "is_grad_tracking",
           "functorch_unwrap", "apply_function"]


#: ``is_functorch_wrapped(t) -> bool``: whether ``t`` is a tensor wrapped by a ``torch.func`` transform (its
#: values cannot be inspected). The torch function itself, not a wrapper: it runs several times per call
#: of every public function, where a Python wrapper would add a measurable ~0.15 us each.
is_functorch_wrapped = torch._C._functorch.is_functorch_wrapped_tensor


def in_functorch_transform() -> bool:
    """Whether the caller runs inside a ``torch.func`` transform (``vmap``, ``grad``, ``jacrev``, ...)."""
    return torch._C._functorch.peek_interpreter_stack() is not None


def tensor_version(t: torch.Tensor) -> int:
    """The in-place modification counter of ``t`` (increases on every in-place operation)."""
    return int(t._version)


def is_grad_tracking(t: torch.Tensor) -> bool:
    """Whether ``t`` is wrapped by a ``torch.func`` gradient transform (``grad``, ``jacrev``, ``jacfwd``), as
    opposed to a ``vmap`` batching wrapper."""
    return bool(torch._C._functorch.is_gradtrackingtensor(t))


def functorch_unwrap(t: torch.Tensor) -> torch.Tensor:
    """The tensor one ``torch.func`` wrapper level below ``t``."""
    return torch._C._functorch.get_unwrapped(t)


_unwrap_if_dead = torch._C._functorch.unwrap_if_dead


def apply_function(cls, *args):
    """``cls.apply(*args)`` for a ``torch.autograd.Function`` subclass ``cls`` with ``setup_context``, every
    argument of ``forward`` given positionally (defaults included), without the per-call signature binding."""
    if torch._C._are_functorch_transforms_active() or torch.compiler.is_compiling():
        return cls.apply(*args)
    # what Function.apply does after binding: dead torch.func wrappers unwrapped, then the C apply
    args = tuple(_unwrap_if_dead(a) if isinstance(a, torch.Tensor) else a for a in args)
    return super(torch.autograd.Function, cls).apply(*args)
