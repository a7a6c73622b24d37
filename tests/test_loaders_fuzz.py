"""Seeded mutation fuzzing of the loaders on real files (Panda, Talos, ANYmal, HyQ as URDF; Panda as SDF;
the seed paper's spherical arm and gymnasium's ant as MJCF): truncation, deleted and duplicated elements, garbage bytes,
NaN/inf/garbage attribute values and numbers. Every case must either load with finite numbers (a finite
model whose inverse dynamics and kinematics on a random state are finite) or raise ModelError: never
another exception type, never a NaN."""
from __future__ import annotations

import copy
import os
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

import oracles as O
import torch_cmtm as tc

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
URDFS = {"panda": "panda_description/urdf/panda.urdf", "talos": "talos_data/robots/talos_reduced.urdf",
         "anymal": "anymal_b_simple_description/robots/anymal.urdf", "hyq": "hyq_description/robots/hyq_no_sensors.urdf"}
N_CASES = 60  # per file
BAD_VALUES = ["nan", "NaN", "inf", "-inf", "1e400", "-1e400", "", "abc", "1 2", "1 2 3 4", "-1", "0", "0 0 0", "nan nan nan",
              "1,2,3", "0x10", "${x}", "1e-400"]
_NUM = re.compile(rb"-?\d+\.?\d*(?:[eE][+-]?\d+)?")


def _mutate(data: bytes, rng) -> bytes:
    """One random mutation of a valid XML document."""
    kind = rng.choice(["truncate", "garbage", "delete", "duplicate", "attribute", "attribute", "attribute", "number"])
    if kind == "truncate":
        return data[:int(rng.integers(0, len(data)))]
    if kind == "garbage":
        i = int(rng.integers(0, len(data)))
        n = int(rng.integers(1, 20))
        return data[:i] + bytes(rng.integers(0, 256, n, dtype=np.uint8)) + data[i + n:]
    if kind == "number":
        hits = list(_NUM.finditer(data))
        h = hits[int(rng.integers(len(hits)))]
        return data[:h.start()] + rng.choice(BAD_VALUES).encode() + data[h.end():]
    root = ET.fromstring(data)
    parents = {c: p for p in root.iter() for c in p}
    elems = list(parents)
    if kind == "attribute":
        elems = [e for e in elems if e.attrib] or elems
    el = elems[int(rng.integers(len(elems)))]
    par = parents[el]
    if kind == "delete":
        par.remove(el)
    elif kind == "duplicate":
        par.insert(list(par).index(el), copy.deepcopy(el))
    elif el.attrib:
        key = rng.choice(sorted(el.attrib))
        el.set(key, rng.choice(BAD_VALUES))
    return ET.tostring(root)


def _check_finite(model):
    for k in ("R0", "p0", "axis", "M", "link_R", "link_p", "gravity"):
        assert bool(torch.isfinite(getattr(model, k)).all()), f"loaded with a non-finite {k}"
    for k in ("lower", "upper", "velocity_limit", "effort_limit"):
        assert not bool(torch.isnan(getattr(model, k)).any()), f"loaded with a NaN {k}"
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, model.nq, generator=g, dtype=torch.float64) * 0.5
    qd, qdd = (torch.randn(2, model.nv, generator=g, dtype=torch.float64) for _ in range(2))
    assert bool(torch.isfinite(tc.inverse_dynamics(model, q, qd, qdd)).all()), "non-finite torques"
    fk = tc.forward_kinematics(model, q, qd, qdd)
    assert all(bool(torch.isfinite(x).all()) for x in fk), "non-finite kinematics"


def _fuzz(load, data: bytes, seed: int):
    rng = np.random.default_rng(seed)
    loaded = errors = 0
    for i in range(N_CASES):
        case = _mutate(data, rng)
        try:
            model = load(case)
        except tc.ModelError:
            errors += 1
            continue
        except Exception as e:  # noqa: BLE001 - the point of the test
            raise AssertionError(f"case {i} (seed {seed}) raised {type(e).__name__}: {e}") from e
        _check_finite(model)
        loaded += 1
    return loaded, errors


@pytest.mark.parametrize("name", list(URDFS))
def test_fuzz_urdf(name):
    with open(O.erd_path(URDFS[name]), "rb") as fh:
        data = fh.read()
    loaded, errors = _fuzz(lambda b: tc.load_urdf(b, floating_base=True), data, seed=sum(map(ord, name)))
    assert loaded > N_CASES // 10 and errors > N_CASES // 10, (loaded, errors)  # both outcomes exercised


@pytest.mark.parametrize("path", [os.path.join(ROOT, "models", "spherical_arm.xml"), "ant"])
def test_fuzz_mjcf(path, tmp_path, monkeypatch):
    import mujoco  # noqa: F401
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory
    if path == "ant":
        import gymnasium as gym
        path = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets", "ant.xml")
    with open(path, "rb") as fh:
        data = fh.read()
    load = lambda b: tc.load_mjcf(b)
    loaded, errors = _fuzz(load, data, seed=len(path))
    assert loaded > N_CASES // 10 and errors > N_CASES // 10, (loaded, errors)


def test_fuzz_sdf():
    from test_loaders_sdf import sdf_twin

    data = sdf_twin(O.erd_path(URDFS["panda"]), "relative").encode()
    loaded, errors = _fuzz(lambda b: tc.load_sdf(b), data, seed=7)
    assert loaded > N_CASES // 10 and errors > N_CASES // 10, (loaded, errors)
