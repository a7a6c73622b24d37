"""Shared helpers of the benchmarks: best-of-N timing, random states, Pinocchio models and state mapping.

Run the scripts from the repository root (``python benchmarks/bench_inverse_dynamics.py``) with torch_cmtm
installed (``pip install --no-build-isolation -e .``, or ``PYTHONPATH=<checkout>`` in development); the
script's own folder is on ``sys.path`` as for any script, so ``import common`` works.
"""
from __future__ import annotations

import importlib.util
import os
import sys
import time
from typing import Callable, List, Sequence, Tuple

import numpy as np
import torch

import torch_cmtm as tc

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load_oracles():
    """The oracle helpers of the test suite (``tests/oracles.py``: robot paths, Pinocchio state mapping by
    joint name), imported from their file (the tests folder is not a package)."""
    if "oracles" in sys.modules:
        return sys.modules["oracles"]
    spec = importlib.util.spec_from_file_location("oracles", os.path.join(ROOT, "tests", "oracles.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules["oracles"] = mod
    spec.loader.exec_module(mod)
    return mod


oracles = _load_oracles()
ROBOTS, erd_path, load_pair, random_state = oracles.ROBOTS, oracles.erd_path, oracles.load_pair, oracles.random_state
to_pin, v_perm = oracles.to_pin, oracles.v_perm


def best_of(fn: Callable[[], object], repeat: int = 5, number: int = 1, clock=time.perf_counter) -> float:
    """Best (minimum) over ``repeat`` runs of the mean time of ``number`` calls of ``fn``, in seconds of
    ``clock`` (wall time unless given, e.g. ``time.thread_time``). One untimed warm-up call first."""
    return best_alternately([fn], repeat, number, clock)[0]


def best_alternately(fns: Sequence[Callable[[], object]], repeat: int = 5, number: int = 1,
                     clock=time.perf_counter) -> List[float]:
    """:func:`best_of` for several callables measured in turn (f, g, f, g, ...), so that a change of the
    machine's load hits each alike: the best (minimum) over ``repeat`` rounds of the mean time of
    ``number`` calls of each, in seconds of ``clock``. One untimed warm-up call of each first."""
    for fn in fns:
        fn()
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for k, fn in enumerate(fns):
            t = clock()
            for _ in range(number):
                fn()
            best[k] = min(best[k], (clock() - t) / number)
    return best


def random_states(model: "tc.Model", n: int, seed: int = 0, dtype=torch.float64) -> Tuple[torch.Tensor, ...]:
    """``n`` random (q, qd, qdd) as tensors (see ``tests/oracles.random_state``)."""
    return tuple(torch.as_tensor(x, dtype=dtype) for x in random_state(model, n, seed=seed))


def to_pinocchio(model: "tc.Model", pm, q, qd, qdd):
    """Batched :func:`oracles.to_pin`: Pinocchio arrays (n, pm.nq), (n, pm.nv), (n, pm.nv)."""
    rows = [to_pin(model, pm, *(x[i].detach().double().cpu().numpy() for x in (q, qd, qdd)))
            for i in range(q.shape[0])]
    return tuple(np.stack(c) for c in zip(*rows))


def backend_name(like: torch.Tensor = None) -> str:
    """Which implementation torch_cmtm runs: whether the C++ extension loaded (``_cpp.available()``)
    and, when the dispatcher can say so, which path inputs like ``like`` take."""
    from torch_cmtm import _cpp, backend

    if _cpp.available():
        s = f"C++ extension loaded ({_cpp._C.__name__}, {_cpp.variant()} build)"
    else:
        why = _cpp.load_error()
        s = "C++ extension not available" + (f" ({type(why).__name__}: {why})" if why is not None else " (forced off)")
    if hasattr(backend, "get_backend"):
        s += f"; set_backend({backend.get_backend()!r})"
    uses = getattr(backend, "uses_cpp", None)
    if like is not None and uses is not None:
        try:
            s += "; dispatch for these inputs: " + ("C++" if uses(like) else "pure torch")
        except Exception:  # noqa: BLE001 - the dispatcher's signature may change
            pass
    return s
