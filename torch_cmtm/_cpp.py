"""Loader of the C++ extension ``torch_cmtm._C`` (built by setup.py from csrc/).

``available()`` says whether it loaded; ``TORCH_CMTM_FORCE_TORCH=1`` (or
:func:`torch_cmtm.set_backend("torch")`) forces the pure-torch path.
"""
from __future__ import annotations

import os

try:  # pragma: no cover - depends on the build
    from . import _C  # type: ignore[attr-defined]
    _LOAD_ERROR = None
except Exception as e:  # noqa: BLE001
    _C = None
    _LOAD_ERROR = e

_forced_torch = os.environ.get("TORCH_CMTM_FORCE_TORCH", "0") not in ("", "0")


def available() -> bool:
    return _C is not None and not _forced_torch


def load_error():
    return _LOAD_ERROR
