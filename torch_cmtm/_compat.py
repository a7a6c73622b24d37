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
- Cached tensors derived from a model attribute (the base acceleration ``[-g; 0]`` from
  ``model.gravity``) are rebuilt when the attribute is modified in place; :func:`tensor_version` reads
  ``Tensor._version``, the in-place modification counter autograd keeps.

A torch upgrade that moves any of these breaks this module only (``tests/test_compat.py`` checks each
shim on plain, grad-requiring and ``vmap``/``jacrev``-wrapped tensors).
"""
from __future__ import annotations

import torch

__all__ = ["is_functorch_wrapped", "in_functorch_transform", "tensor_version"]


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
