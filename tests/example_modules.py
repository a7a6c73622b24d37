"""Import an example script (``examples/<name>.py``) as a module, without touching ``sys.path``."""
from __future__ import annotations

import importlib.util
import os
import sys
from types import ModuleType

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")

__all__ = ["EXAMPLES", "load_example"]


def load_example(name: str) -> ModuleType:
    """``examples/<name>.py`` imported once as the module ``<name>`` (registered in ``sys.modules``, as an
    import would, so dataclasses and pickling inside it work)."""
    if name in sys.modules:
        return sys.modules[name]
    path = os.path.join(EXAMPLES, f"{name}.py")
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or not os.path.exists(path):
        raise FileNotFoundError(f"no example script {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        del sys.modules[name]
        raise
    return mod
