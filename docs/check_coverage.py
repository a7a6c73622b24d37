"""After a docs build: every public name of torch_cmtm is in the built API reference.

Reads the Sphinx inventory (``docs/_build/html/objects.inv``) and checks that every public module, every
name in a public module's ``__all__`` and every public method and property of an exported class is a
documented Python object there (under the name it is exported as, or where it is defined). CI runs it
after ``python -m sphinx -W ... docs docs/_build/html``; it exits 1 listing what is missing.

    python docs/check_coverage.py [docs/_build/html/objects.inv]
"""
from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import pkgutil
import sys
import zlib


def inventory_names(path: str) -> set:
    """The ``py:`` object names in a Sphinx (version 2) ``objects.inv``."""
    with open(path, "rb") as fh:
        header = [fh.readline() for _ in range(4)]
        if not header[0].startswith(b"# Sphinx inventory version 2"):
            raise SystemExit(f"{path}: not a Sphinx version 2 inventory")
        body = zlib.decompress(fh.read()).decode("utf-8")
    names = set()
    for line in body.splitlines():
        parts = line.split(" ", 2)
        if len(parts) == 3 and parts[1].startswith("py:"):
            names.add(parts[0])
    return names


def public_modules(pkg):
    names = ["torch_cmtm"] + sorted(m.name for m in pkgutil.walk_packages(pkg.__path__, "torch_cmtm.")
                                    if not any(p.startswith("_") for p in m.name.split(".")))
    return [n for n in names if n == "torch_cmtm" or importlib.util.find_spec(n).origin.endswith(".py")]


def missing_names(inv: set) -> list:
    import torch_cmtm

    out = []
    mods = public_modules(torch_cmtm)
    for modname in mods:
        if modname not in inv:
            out.append(modname)
        mod = importlib.import_module(modname)
        for name in getattr(mod, "__all__", []):
            obj = getattr(mod, name)
            if inspect.ismodule(obj):
                continue
            where = [f"{modname}.{name}"]
            if inspect.isclass(obj) or inspect.isfunction(obj):
                where.append(f"{obj.__module__}.{obj.__qualname__}")
            else:  # constants: documented in one of the public modules exporting them
                where += [f"{m}.{name}" for m in mods]
            found = next((w for w in where if w in inv), None)
            if found is None:
                out.append(f"{modname}.{name}")
                continue
            if inspect.isclass(obj):
                for k, v in vars(obj).items():
                    if k.startswith("_") or not (isinstance(v, (property, staticmethod, classmethod))
                                                 or inspect.isfunction(v)):
                        continue
                    if f"{found}.{k}" not in inv:
                        out.append(f"{found}.{k}")
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    here = os.path.dirname(os.path.abspath(__file__))
    path = argv[0] if argv else os.path.join(here, "_build", "html", "objects.inv")
    missing = missing_names(inventory_names(path))
    if missing:
        print("not in the API reference:\n  " + "\n  ".join(missing))
        return 1
    print(f"API reference covers every public name ({path})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
