"""What this installation runs on, for bug reports: :func:`show_config`."""
from __future__ import annotations

import platform
import sys
from importlib import metadata
from typing import Dict, Optional, TextIO

import numpy as np
import torch

__all__ = ["config", "show_config"]

# packages whose versions matter for torch_cmtm's numbers (read from the installed metadata, not imported)
_PACKAGES = ("mujoco", "pin", "example-robot-data", "python-fcl", "trimesh", "pytorch-kinematics", "scipy")


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def config() -> Dict[str, str]:
    """The configuration :func:`show_config` prints, as an ordered ``dict`` of strings.

    >>> import torch_cmtm as tc
    >>> cfg = tc.config()
    >>> cfg["backend"] in ("auto", "torch", "cpp") and cfg["gradient mode"] in ("analytic", "autograd")
    True
    """
    from . import __version__, _cpp, _cpp_derivatives, backend

    if _cpp._C is None:
        ext = f"not loaded ({type(_cpp.load_error()).__name__}: {_cpp.load_error()})"
    else:
        ext = f"{_cpp._C.__name__} ({_cpp.variant()} build)"
        if _cpp._forced_torch:
            ext += ", disabled by TORCH_CMTM_FORCE_TORCH"
    out = {
        "torch_cmtm": __version__,
        "backend": backend.get_backend(),
        "gradient mode": backend.get_gradient_mode(),
        "C++ extension": ext,
        "C++ derivative kernels": "yes" if _cpp_derivatives.available() else "no",
        "CPU calls take": "C++ kernels" if _cpp.available() and backend.get_backend() != "torch" else "pure torch",
        "CPU capability": str(torch.backends.cpu.get_cpu_capability()),
        "CPU": _cpu_name(),
        "torch": torch.__version__,
        "CUDA": torch.version.cuda + (" (device available)" if torch.cuda.is_available() else " (no device)")
        if torch.version.cuda else "not built",
        "threads": f"{torch.get_num_threads()} intra-op, {torch.get_num_interop_threads()} inter-op",
        "numpy": np.__version__,
        "python": sys.version.split()[0] + f" ({platform.python_implementation()})",
        "platform": platform.platform(),
    }
    for dist in _PACKAGES:
        out[dist] = _version(dist)
    return out


def show_config(file: Optional[TextIO] = None) -> None:
    """Print backend, gradient mode, C++ extension build, CPU capability, thread count and the versions
    of torch, numpy, Python and the optional dependencies (include it in bug reports).

    Args:
        file: where to print (default ``sys.stdout``).

    The backend and gradient mode are those of the calling thread (see :func:`torch_cmtm.set_backend`).
    """
    cfg = config()
    width = max(len(k) for k in cfg)
    for k, v in cfg.items():
        print(f"{k + ':':<{width + 1}} {v}", file=file or sys.stdout)
