"""Acceptance walk of the loaders: every URDF shipped in example-robot-data that Pinocchio's
``buildModelFromUrdf`` loads (fixed and floating base) against Pinocchio, and every MJCF shipped with
gymnasium that MuJoCo compiles against ``mj_inverse``.

URDF oracle: Pinocchio ``rnea`` and ``forwardKinematics`` + ``getFrameVelocity/Acceleration(LOCAL)`` on the
same states (continuous joints in Pinocchio's ``(cos, sin)`` coordinates, ``oracles.to_pin``); ``nv`` must
equal Pinocchio's; torques, link poses, LOCAL link velocities and accelerations within 1e-10 of the
largest magnitude of each quantity. MJCF oracle: ``mj_inverse`` with springs, dampers, friction loss,
armature, fluid forces, gravity compensation and constraints switched off (pure rigid-body inverse
dynamics). Each file is read once; a few random states each.
"""
from __future__ import annotations

import glob
import os

import numpy as np
import pytest
import torch

import oracles as O
import torch_cmtm as tc

import pinocchio as pin
import mujoco

RTOL = 1e-10
N_STATES = 2


def _erd_urdfs():
    root = os.path.dirname(O.erd_path("panda_description"))
    return root, sorted(glob.glob(os.path.join(root, "**", "*.urdf"), recursive=True))


def _gym_mjcfs():
    import gymnasium as gym
    return sorted(glob.glob(os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets", "*.xml")))


def _pin_quietly(path, *args):
    """``buildModelFromUrdf``; None if Pinocchio refuses the file (urdfdom prints to stderr: silenced)."""
    fd = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            return pin.buildModelFromUrdf(path, *args)
    except Exception:  # noqa: BLE001 - Pinocchio raises assorted types for files it cannot read
        return None
    finally:
        os.dup2(fd, 2)
        os.close(fd)


def test_walk_example_robot_data_urdfs():
    """Every URDF that Pinocchio loads: loads here, same nv, same torques, torque gradients (the analytic
    backward against computeRNEADerivatives), poses, LOCAL velocities and accelerations (fixed and floating
    base)."""
    root, files = _erd_urdfs()
    tried, matched, failures = 0, 0, []
    for k, path in enumerate(files):
        rel = os.path.relpath(path, root)
        pm_fixed = _pin_quietly(path)
        if pm_fixed is None:
            continue  # Pinocchio (urdfdom) refuses it: not part of the walk
        pm_free = _pin_quietly(path, pin.JointModelFreeFlyer())
        with open(path, "rb") as fh:
            data = fh.read()  # read once, built twice
        tried += 1
        ok = True
        for fb, pm in ((False, pm_fixed), (True, pm_free)):
            try:
                m = tc.load_urdf(data, floating_base=fb)
            except Exception as e:  # noqa: BLE001 - reported below with the file
                failures.append(f"{rel} (floating_base={fb}): {type(e).__name__}: {e}")
                ok = False
                continue
            if m.nv != pm.nv:
                failures.append(f"{rel} (floating_base={fb}): nv {m.nv} vs Pinocchio {pm.nv}")
                ok = False
                continue
            errs = O.compare_with_pinocchio(m, pm, N_STATES, seed=k)
            bad = {q: e for q, e in errs.items() if not e <= RTOL}
            if bad:
                failures.append(f"{rel} (floating_base={fb}): " + ", ".join(f"{q} {e:.2e}" for q, e in bad.items()))
                ok = False
        matched += ok
    print(f"example-robot-data URDF walk: {len(files)} files, {tried} loaded by Pinocchio, {matched} matched")
    assert tried >= 60, f"only {tried} URDFs found that Pinocchio loads"
    assert not failures, "\n".join(failures)


# ---------------------------------------------------------------------------------------------- MJCF
def _rigid_body_only(mj):
    """Switch off everything in MuJoCo that is not rigid-body inverse dynamics (in place).

    ``mj_setConst`` afterwards matters: MuJoCo's "simple" bodies (``body_simple``, e.g. pusher.xml's object
    and goal on axis-aligned slides) take their mass-matrix diagonal from ``dof_M0``, computed by the
    compiler with the armature included; without recomputing it, the zeroed armature (0.04 there) stays.
    """
    D = mujoco.mjtDisableBit
    mj.opt.disableflags |= (int(D.mjDSBL_CONSTRAINT) | int(D.mjDSBL_SPRING) | int(D.mjDSBL_DAMPER)
                            | int(D.mjDSBL_CONTACT))
    mj.opt.density, mj.opt.viscosity = 0.0, 0.0
    for name in ("dof_armature", "dof_damping", "dof_frictionloss", "jnt_stiffness", "body_gravcomp",
                 "actuator_armature", "tendon_armature"):
        if hasattr(mj, name):
            getattr(mj, name)[:] = 0
    mujoco.mj_setConst(mj, mujoco.MjData(mj))
    return mj


def test_walk_gymnasium_mjcfs(tmp_path, monkeypatch):
    """Every MJCF shipped with gymnasium that MuJoCo compiles: torques equal mj_inverse's, and the analytic
    gradients of the torques those of autograd through the torch reference."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory
    files = _gym_mjcfs()
    tried, matched, failures = 0, 0, []
    for k, path in enumerate(files):
        try:
            mj = mujoco.MjModel.from_xml_path(path)
        except ValueError:
            continue
        tried += 1
        model = tc.load_mjcf(mj)
        assert model.nv == mj.nv
        if "file=" not in open(path, encoding="utf-8").read():  # no files to find: text and bytes load too
            with open(path, "rb") as fh:
                data = fh.read()
            for other in (tc.load_mjcf(data), tc.load_mjcf(data.decode("utf-8"))):
                assert torch.equal(other.M, model.M) and other.link_names == model.link_names
        sm = tc.MujocoStateMap(model, mj)
        _rigid_body_only(mj)
        g = torch.Generator().manual_seed(k)
        q = torch.randn(3, model.nq, generator=g, dtype=torch.float64)
        qd = torch.randn(3, model.nv, generator=g, dtype=torch.float64)
        qdd = torch.randn(3, model.nv, generator=g, dtype=torch.float64)
        err = O.rel_err(tc.inverse_dynamics(model, q, qd, qdd).numpy(), O.mj_inverse(mj, sm, q, qd, qdd).numpy())
        # the analytic backward (C++ kernels) against autograd through the torch recursion (MuJoCo has no
        # analytic inverse-dynamics derivatives), relative to the largest gradient entry
        w = torch.randn(3, model.nv, generator=g, dtype=torch.float64)
        grads = []
        for mode, backend in (("analytic", "auto"), ("autograd", "torch")):
            with tc.use_backend(backend), tc.gradient_mode(mode):
                xs = [x.clone().requires_grad_() for x in (q, qd, qdd)]
                grads.append(torch.cat(torch.autograd.grad((tc.inverse_dynamics(model, *xs) * w).sum(), xs), -1))
        gerr = O.rel_error(grads[0], grads[1])
        if err <= RTOL and gerr <= RTOL:
            matched += 1
        else:
            failures.append(f"{os.path.basename(path)}: tau {err:.2e}, gradients {gerr:.2e}")
    print(f"gymnasium MJCF walk: {len(files)} files, {tried} compiled by MuJoCo, {matched} matched")
    assert tried >= 10
    assert not failures, "\n".join(failures)
