"""Sphinx configuration of the torch_cmtm documentation.

Build from the repository root, with torch_cmtm importable (installed, as CI does, or
``PYTHONPATH=<checkout>`` during development)::

    python -m sphinx -W --keep-going -b html docs docs/_build/html

The API reference is generated at build time (``generate_api_pages`` below) from the ``__all__`` of
every public module of the package (any module whose dotted name has no component starting with
``_``), so a module or a name added to an ``__all__`` shows up without editing these files. Each object
is documented once, on the page of the module that defines it; other modules that re-export it list it
with a link. A public function, class, method or property without a docstring is a warning (an error
under ``-W``), as is any reST a docstring gets wrong. Nothing is fetched from the network (no
intersphinx).
"""
from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import pkgutil

import torch_cmtm
from sphinx.util import logging

HERE = os.path.dirname(os.path.abspath(__file__))

project = "torch_cmtm"
author = "the torch_cmtm developers"
copyright = "the torch_cmtm developers"
release = version = torch_cmtm.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "requirements.txt"]
templates_path = []

html_theme = "furo"
html_title = f"torch_cmtm {release}"
html_static_path = ["_static"]

myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_default_options = {"undoc-members": True}  # so a missing docstring reaches the check below
napoleon_google_docstring = True
napoleon_numpy_docstring = True
napoleon_use_rtype = False

# ---------------------------------------------------------------------------------------------------------
# API reference: one page per public module, generated from its __all__
# ---------------------------------------------------------------------------------------------------------
API_DIR = os.path.join(HERE, "api")


def _public(name: str) -> bool:
    return not any(part.startswith("_") for part in name.split("."))


def public_modules():
    """Dotted names of torch_cmtm's public Python modules, the package first."""
    names = [m.name for m in pkgutil.walk_packages(torch_cmtm.__path__, "torch_cmtm.") if _public(m.name)]
    out = ["torch_cmtm"]
    for name in sorted(names):
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.origin and spec.origin.endswith(".py"):
            out.append(name)
    return out


def _documented_elsewhere(obj, name: str, modname: str):
    """``"<module>.<name>"`` where ``obj`` exported by ``modname`` is documented, when that is another public
    module listing it in its ``__all__``; else None (documented here). Classes and functions live where
    they are defined; constants in the most specific public module exporting them (``torch_cmtm.FIXED``
    is documented as ``torch_cmtm.model.FIXED``, where its ``#:`` comment is)."""
    if not (inspect.isclass(obj) or inspect.isfunction(obj)):
        if inspect.ismodule(obj) or callable(obj):
            return None
        same = [m for m in public_modules()
                if m != modname and name in getattr(importlib.import_module(m), "__all__", ())
                and getattr(importlib.import_module(m), name) is obj]
        deeper = [m for m in same if m.count(".") > modname.count(".")]
        return f"{max(deeper, key=lambda m: m.count('.'))}.{name}" if deeper else None
    home = getattr(obj, "__module__", "")
    if home == modname or not home.startswith("torch_cmtm") or not _public(home):
        return None
    home_mod = importlib.import_module(home)
    if obj.__name__ not in getattr(home_mod, "__all__", ()):
        return None
    return f"{home}.{obj.__name__}"


def _directive(obj) -> str:
    if inspect.isclass(obj):
        return "autoexception" if issubclass(obj, BaseException) else "autoclass"
    if callable(obj):
        return "autofunction"
    return "autodata"


def _page(modname: str) -> str:
    """The reST of one module's page: its docstring, then every name of its ``__all__``."""
    mod = importlib.import_module(modname)
    title = f"``{modname}``"
    lines = [title, "=" * len(title), "", f".. automodule:: {modname}", "   :no-members:", ""]
    elsewhere, submodules = [], []
    for name in getattr(mod, "__all__", []):
        obj = getattr(mod, name)
        if inspect.ismodule(obj):
            submodules.append(obj.__name__)
            continue
        target = _documented_elsewhere(obj, name, modname)
        if target is not None:
            elsewhere.append((name, target))
            continue
        lines.append(f".. {_directive(obj)}:: {modname}.{name}")
        if inspect.isclass(obj) and not issubclass(obj, BaseException):
            lines += ["   :members:", "   :show-inheritance:"]
        lines.append("")
    if elsewhere:
        lines += [".. rubric:: Also exported here", ""]
        lines += [f"- :py:obj:`{name} <{target}>`" for name, target in elsewhere] + [""]
    if submodules:
        lines += [".. rubric:: Submodules", ""]
        lines += [f"- :doc:`{s}`" for s in submodules] + [""]
    return "\n".join(lines)


def generate_api_pages(app) -> None:
    """Write ``docs/api/<module>.rst`` for every public module and ``docs/api/index.rst`` listing them."""
    os.makedirs(API_DIR, exist_ok=True)
    mods = public_modules()
    wanted = {f"{m}.rst" for m in mods} | {"index.rst"}
    for f in os.listdir(API_DIR):  # pages of modules that no longer exist
        if f.endswith(".rst") and f not in wanted:
            os.remove(os.path.join(API_DIR, f))
    for m in mods:
        _write(os.path.join(API_DIR, f"{m}.rst"), _page(m))
    index = ["API reference", "=============", "",
             "Generated from the ``__all__`` of every public module. The names most code needs are exported by",
             "the package itself (``import torch_cmtm as tc``); the pages below document each object where it",
             "is defined.", "", ".. toctree::", "   :maxdepth: 1", ""]
    index += [f"   {m}" for m in mods]
    _write(os.path.join(API_DIR, "index.rst"), "\n".join(index) + "\n")


def _write(path: str, text: str) -> None:
    """Write only when changed (keeps Sphinx's incremental builds incremental)."""
    if os.path.exists(path):
        with open(path, encoding="utf-8") as fh:
            if fh.read() == text:
                return
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


# ---------------------------------------------------------------------------------------------------------
# a public object without a docstring is a warning (-W: an error)
# ---------------------------------------------------------------------------------------------------------
_logger = logging.getLogger("torch_cmtm.docs")
_NEEDS_DOC = {"module", "class", "exception", "function", "method", "property", "classmethod", "staticmethod"}


def check_docstring(app, what, name, obj, options, lines) -> None:
    short = name.rsplit(".", 1)[-1]
    if short.startswith("_"):
        return
    missing = what in _NEEDS_DOC and not any(line.strip() for line in lines)
    # a module-level constant without a "#:" comment would show its type's docstring (int's, dict's, ...)
    if what == "data" and not missing:
        own = "\n".join(lines).strip()
        missing = not own or own == inspect.cleandoc(type(obj).__doc__ or "")
    if missing:
        _logger.warning(f"{what} {name} has no docstring (every public name needs one; constants a '#:' "
                        "comment)", type="torch_cmtm", subtype="docstring")


def setup(app):
    app.connect("builder-inited", generate_api_pages)
    app.connect("autodoc-process-docstring", check_docstring)
    return {"parallel_read_safe": True}
