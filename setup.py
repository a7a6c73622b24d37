"""Build and install torch_cmtm with its C++ extension ``torch_cmtm._C``.

torch is deliberately NOT in ``install_requires``: pip would otherwise be free to pull a (huge) CUDA
build. Install the CPU torch first, then build against it without build isolation::

    pip install torch==2.13.0   # the CPU build; pin it
    pip install --no-build-isolation -e .            # or: pip install --no-build-isolation -e .[test]

``TORCH_CMTM_NO_EXT=1`` skips the extension (pure-torch install); ``MAX_JOBS`` bounds the parallel
compile jobs (default 2); ``TORCH_CMTM_VARIANTS=avx2`` (or ``portable``, ``avx512``, comma-separated)
builds only some of the variants, for quicker development builds.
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
    # The same sources three times: a portable build (scalar kernels), one with AVX2 + FMA (4 / 8 lanes of
    # float64 / float32, csrc/lanes.h) and one with AVX-512 (8 / 16 lanes); torch_cmtm/_cpp.py loads the
    # widest that torch reports the CPU capable of (only one of them is ever imported).
    variants = (("portable", "torch_cmtm._C", []), ("avx2", "torch_cmtm._C_avx2", ["-mavx2", "-mfma"]),
                ("avx512", "torch_cmtm._C_avx512", ["-mavx512f", "-mavx512dq", "-mavx512vl", "-mavx512bw", "-mfma",
                                                    "-mprefer-vector-width=512"]))
    wanted = os.environ.get("TORCH_CMTM_VARIANTS", "portable,avx2,avx512").split(",")
    unknown = set(wanted) - {v[0] for v in variants}
    if unknown:
        raise RuntimeError(f"TORCH_CMTM_VARIANTS: unknown variant(s) {sorted(unknown)} "
                           "(known: portable, avx2, avx512)")
    exts = [CppExtension(name=name, sources=sources, include_dirs=[os.path.join(HERE, "csrc")],
                         extra_compile_args=common + flags, extra_link_args=["-fopenmp"])
            for key, name, flags in variants if key in wanted]
    base = BuildExtension.with_options(use_ninja=True)

    class BuildVariants(base):
        """One object folder per variant (the same sources are compiled with different flags), kept in the
        checkout's build/ folder even when pip builds an editable install in a temporary one: ninja then
        recompiles only what changed (a repeated `pip install --no-build-isolation -e .` takes seconds, not
        the three minutes of a full build)."""

        def build_extension(self, ext):
            temp = self.build_temp
            self.build_temp = os.path.join(HERE, "build", "objects", ext.name.rsplit(".", 1)[-1])
            try:
                super().build_extension(ext)
            finally:
                self.build_temp = temp

    return exts, {"build_ext": BuildVariants}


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
        "pycollada",
        "scipy",
        "trimesh",
        "python-fcl",
        "mujoco",
        "tqdm",
        "matplotlib",
        "scipy",
        "threadpoolctl",
    ],
    extras_require={"test": ["pytest", "pin", "example-robot-data", "gymnasium", "pytorch-kinematics"]},
    ext_modules=ext_modules,
    cmdclass=cmdclass,
    zip_safe=False,
)
