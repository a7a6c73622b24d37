"""The public surface: every public module has ``__all__`` and docstrings on everything it exports (the
API reference is generated from them), the docstring examples run, the subpackages are attributes of
the package, and the diagnostics (``show_config``, the extension warning) say what they should."""
from __future__ import annotations

import doctest
import importlib
import importlib.util
import inspect
import io
import os
import pkgutil
import subprocess
import sys

import pytest
import torch

import torch_cmtm as tc

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _is_public(name: str) -> bool:
    return not any(part.startswith("_") for part in name.split("."))


# the Python modules of the package (the compiled extensions torch_cmtm._C* have no docstring examples)
ALL_MODULES = ["torch_cmtm"] + sorted(m.name for m in pkgutil.walk_packages(tc.__path__, "torch_cmtm.")
                                      if importlib.util.find_spec(m.name).origin.endswith(".py"))
PUBLIC_MODULES = [m for m in ALL_MODULES if _is_public(m)]


def _exported():
    """``(qualified name, object)`` of every object exported by a public module's ``__all__``, each once
    (under its first exporting module), modules and plain constants left out."""
    seen, out = set(), []
    for modname in PUBLIC_MODULES:
        mod = importlib.import_module(modname)
        for name in getattr(mod, "__all__", []):
            obj = getattr(mod, name)
            if inspect.ismodule(obj) or isinstance(obj, (bool, int, float, str, bytes, dict, list, tuple)):
                continue
            if id(obj) not in seen:
                seen.add(id(obj))
                out.append((f"{modname}.{name}", obj))
    return out


def _members(cls):
    """Public methods and properties defined by ``cls`` itself (inherited ones are documented where defined)."""
    for k, v in vars(cls).items():
        if k.startswith("_"):
            continue
        if isinstance(v, property):
            yield k, v.fget
        elif isinstance(v, (staticmethod, classmethod)):
            yield k, v.__func__
        elif inspect.isfunction(v):
            yield k, v


@pytest.mark.parametrize("modname", PUBLIC_MODULES)
def test_public_module_has_all_and_docstring(modname):
    mod = importlib.import_module(modname)
    assert (mod.__doc__ or "").strip(), f"module {modname} has no docstring"
    assert hasattr(mod, "__all__"), f"module {modname} has no __all__ (the API reference is generated from it)"
    for name in mod.__all__:
        assert hasattr(mod, name), f"{modname}.__all__ lists {name!r}, which the module does not define"


def test_every_exported_name_has_docstrings():
    """Functions, classes and every public method/property of the exported classes (the issue listed
    ModelBuilder.build, get_backend, Model.dtype, FKResult.twist, Context, Capsule, Fourier members...)."""
    missing = []
    for qual, obj in _exported():
        own = obj.__doc__ if inspect.isclass(obj) else getattr(obj, "__doc__", None)
        if not (own or "").strip():
            missing.append(qual)
        if inspect.isclass(obj):
            for k, f in _members(obj):
                if not (getattr(f, "__doc__", None) or "").strip():
                    missing.append(f"{qual}.{k}")
    assert not missing, "missing docstrings: " + ", ".join(missing)


def test_package_all_and_subpackages():
    subs = ("costs", "optim", "trajectory", "algorithms", "loaders", "spatial", "so3")
    # in a fresh interpreter: attributes right after `import torch_cmtm`, nothing else imported first
    code = "import torch_cmtm as tc; print(' '.join(getattr(tc, s).__name__ for s in %r))" % (subs,)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=_env())
    assert out.stdout.split() == [f"torch_cmtm.{s}" for s in subs]
    for name in tc.__all__:
        assert hasattr(tc, name), name
    for name in ("forward_kinematics", "inverse_dynamics", "load_urdf", "ModelBuilder", "show_config",
                 "use_backend", "gradient_mode", "ExtensionWarning"):
        assert name in tc.__all__, name
    assert inspect.ismodule(tc.backend)  # the dispatch module stays reachable under its own name


# ---- docstring examples ------------------------------------------------------------------------------
@pytest.mark.parametrize("modname", ALL_MODULES)
def test_doctests(modname):
    """Every ``>>>`` example in the package's docstrings runs and prints what it shows."""
    mod = importlib.import_module(modname)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    out = io.StringIO()
    for test in finder.find(mod, modname, globs=dict(vars(mod))):
        runner.run(test, out=out.write)
    res = runner.summarize(verbose=False)
    assert res.failed == 0, out.getvalue()


def test_model_builder_example_is_tested():
    """The ModelBuilder docstring example (broken once) is among the doctests above."""
    tests = doctest.DocTestFinder().find(tc.ModelBuilder, "ModelBuilder")
    assert sum(len(t.examples) for t in tests) >= 4


# ---- diagnostics ----------------------------------------------------------------------------------------
def test_show_config_prints_what_a_bug_report_needs():
    buf = io.StringIO()
    tc.show_config(file=buf)
    text = buf.getvalue()
    for key in ("torch_cmtm:", "backend:", "gradient mode:", "C++ extension:", "CPU capability:", "torch:",
                "numpy:", "python:", "threads:"):
        assert key in text, key
    assert torch.__version__ in text
    assert f"{torch.get_num_threads()} intra-op" in text
    cfg = tc.config()
    assert cfg["backend"] == tc.get_backend() and cfg["gradient mode"] == tc.get_gradient_mode()
    with tc.use_backend("torch"), tc.gradient_mode("autograd"):
        cfg = tc.config()
        assert (cfg["backend"], cfg["gradient mode"], cfg["CPU calls take"]) == ("torch", "autograd", "pure torch")


def _env(**extra):
    env = dict(os.environ)
    for k in ("TORCH_CMTM_FORCE_TORCH", "TORCH_CMTM_NO_EXT"):
        env.pop(k, None)
    env.update(extra)
    return env


# importing torch_cmtm with the extension made unloadable (an ImportError from the import system itself)
_BROKEN_EXT = """
import importlib, warnings, sys
real = importlib.import_module
def fake(name, *a, **k):
    if name.startswith("torch_cmtm._C"):
        raise ImportError("undefined symbol: _ZN3c104impl_fake (simulated ABI mismatch)")
    return real(name, *a, **k)
importlib.import_module = fake
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    import torch_cmtm as tc
    m = tc.ModelBuilder().add_link("a").add_link("b", mass=1.0).add_joint("j", "revolute", "a", "b").build()
    tc.inverse_dynamics(m, [0.1], [0.2], [0.3])  # calls do not warn again
got = [x for x in w if issubclass(x.category, tc.ExtensionWarning)]
print(len(got))
for x in got:
    print(issubclass(x.category, RuntimeWarning), str(x.message))
print("available", tc._cpp.available())
"""


def test_extension_load_failure_warns_once_and_says_why():
    out = subprocess.run([sys.executable, "-c", _BROKEN_EXT], capture_output=True, text=True, check=True,
                         env=_env()).stdout.splitlines()
    assert out[0] == "1", out
    assert out[1].startswith("True "), out
    msg = out[1]
    assert "simulated ABI mismatch" in msg  # why
    assert "pip install --no-build-isolation -e ." in msg  # how to build it
    assert "TORCH_CMTM_FORCE_TORCH=1" in msg  # how to silence it
    assert out[-1] == "available False"


@pytest.mark.parametrize("flag", ["TORCH_CMTM_FORCE_TORCH", "TORCH_CMTM_NO_EXT"])
def test_no_extension_warning_when_torch_path_is_chosen(flag):
    out = subprocess.run([sys.executable, "-c", _BROKEN_EXT], capture_output=True, text=True, check=True,
                         env=_env(**{flag: "1"})).stdout.splitlines()
    assert out[0] == "0", out


def test_no_extension_warning_when_it_loads():
    if tc._cpp._C is None:
        pytest.skip(f"the extension is not built here: {tc._cpp.load_error()}")
    code = ("import warnings; warnings.simplefilter('error', RuntimeWarning); import torch_cmtm as tc; "
            "print(tc._cpp.available())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=_env())
    assert out.stdout.strip() == "True"
