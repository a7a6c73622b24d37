"""Build and install torch_cmtm with its C++ extension ``torch_cmtm._C``.

torch is deliberately NOT in ``install_requires``: pip would otherwise be free to pull a (huge) CUDA
build. Install the CPU torch first, then build against it without build isolation::

    pip install torch==2.13.0   # the CPU build; pin it
    pip install --no-build-isolation -e .            # or: pip install --no-build-isolation -e .[test]

``TORCH_CMTM_NO_EXT=1`` skips the extension (pure-torch install); ``MAX_JOBS`` bounds the parallel
compile jobs (default 2); ``TORCH_CMTM_VARIANTS=avx2`` (or ``portable``) builds only one of the two
variants, for quicker development builds.
"""
import glob
import os

from setuptools import find_packages, setup

HERE = os.path.dirname(os.path.abspath(__file__))


def _ext_modules():
    if os.environ.get("TORCH_CMTM_NO_EXT", "0") not in ("", "0"):
        return [], {}
    try:
        from torch.utils.cpp_extension import BuildExtension, CppExtension
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise RuntimeError(
            "torch_cmtm's C++ extension is built against the installed torch: install torch first "
            "(pip install torch==2.13.0, the CPU build), then run "
            "pip install --no-build-isolation -e . (or set TORCH_CMTM_NO_EXT=1 for a pure-torch install)"
        ) from e
    os.environ.setdefault("MAX_JOBS", "2")
    sources = sorted(os.path.relpath(p, HERE) for p in glob.glob(os.path.join(HERE, "csrc", "*.cpp")))
    common = ["-O3", "-g0", "-fopenmp", "-fno-math-errno"]
    # The same sources twice: a portable build, and one with AVX2 + FMA that torch_cmtm/_cpp.py loads
    # instead when torch reports the CPU capable of it (only one of the two is ever imported).
    variants = (("portable", "torch_cmtm._C", []), ("avx2", "torch_cmtm._C_avx2", ["-mavx2", "-mfma"]))
    wanted = os.environ.get("TORCH_CMTM_VARIANTS", "portable,avx2").split(",")
    unknown = set(wanted) - {v[0] for v in variants}
    if unknown:
        raise RuntimeError(f"TORCH_CMTM_VARIANTS: unknown variant(s) {sorted(unknown)} (known: portable, avx2)")
    exts = [CppExtension(name=name, sources=sources, include_dirs=[os.path.join(HERE, "csrc")],
                         extra_compile_args=common + flags, extra_link_args=["-fopenmp"])
            for key, name, flags in variants if key in wanted]
    return exts, {"build_ext": BuildExtension.with_options(use_ninja=True)}


ext_modules, cmdclass = _ext_modules()

setup(
    name="torch_cmtm",
    version="0.1.0",
    description="Batched, differentiable robot kinematics and dynamics with the comprehensive motion "
                "transformation matrix (CMTM)",
    packages=find_packages(include=["torch_cmtm", "torch_cmtm.*"]),
    python_requires=">=3.9",
    install_requires=[  # torch: install it first (see the docstring), never from here
        "numpy",
        "pytorch-kinematics",
        "trimesh",
        "python-fcl",
        "mujoco",
        "tqdm",
        "matplotlib",
        "scipy",
        "threadpoolctl",
    ],
    extras_require={"test": ["pytest", "pin", "example-robot-data", "scipy"]},
    ext_modules=ext_modules,
    cmdclass=cmdclass,
    zip_safe=False,
)
