"""Make the pure-torch recursions raise, to prove that CPU calls take the C++ kernels and the analytic
backward (a broken build, or a caller that bypasses the dispatch, cannot hide behind the fallback).

``forbid_torch_recursion(monkeypatch)`` patches the module attributes every torch recursion goes
through, so it catches callers that imported the functions by name as well:
``kinematics.joint_transform`` (called once per body by ``body_states``, however it was imported),
``dynamics.body_forces`` / ``torques_from`` and the torch VJP / Jacobian references in
``algorithms.derivatives``.
"""
from __future__ import annotations


def forbid_torch_recursion(monkeypatch):
    from torch_cmtm.algorithms import derivatives, dynamics, kinematics

    def boom(name):
        def f(*a, **k):
            raise AssertionError(f"the pure-torch {name} ran for CPU tensors (expected the C++ kernels and the "
                                 "analytic backward)")
        return f

    monkeypatch.setattr(kinematics, "joint_transform", boom("forward recursion (body_states)"))
    monkeypatch.setattr(dynamics, "body_forces", boom("force recursion (body_forces)"))
    monkeypatch.setattr(dynamics, "torques_from", boom("torque projection of the torch path (torques_from)"))
    for name in ("fk_vjp", "dynamics_vjp", "dynamics_jacobians", "state_jacobians", "state_sweep_vjp"):
        monkeypatch.setattr(derivatives, name, boom(f"derivative reference ({name})"))
