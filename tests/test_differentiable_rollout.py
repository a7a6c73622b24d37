"""The differentiable-rollout example (examples/differentiable_rollout.py) in --quick mode: the shooting
problem solved through the analytic forward-dynamics backward reaches its target and holds every limit."""
from __future__ import annotations


import pytest
import torch

from example_modules import load_example

import pinocchio  # noqa: F401



def _example():
    return load_example("differentiable_rollout")


def test_quick_run_reaches_the_target_within_the_limits(tmp_path):
    ex = _example()
    out = tmp_path / "traj.npz"
    res = ex.main(["--quick", "--out", str(out)])
    torch.set_num_threads(1)
    assert res["error"] < 1e-3            # tool point within 1 mm of the target at the end
    assert res["error_fine"] < 1e-3       # and still so when re-simulated with a 4x finer step
    assert res["speed"] < 0.02            # at rest (rad/s)
    assert res["torque_ratio"] <= 1.0     # |tau| <= the torque limits (half the rated torques)
    assert res["limit_margin"] > 0.0      # inside the joint limits along the whole trajectory
    assert res["grad_rel_diff"] < 1e-6    # analytic gradient = central differences
    # the saved trajectory re-simulates to the same end point, and its torques respect the limits
    import numpy as np
    d = np.load(out)
    prob = ex.Problem(ex.panda_arm(), d["tau"].shape[0], float(d["t"][-1]))
    assert (np.abs(d["tau"]) <= prob.tau_max.numpy() + 1e-12).all()
    qs, _ = ex.tc.rollout(prob.m, prob.q0, prob.v0, torch.as_tensor(d["tau"]), prob.dt)
    p = ex.tc.forward_kinematics(prob.m, qs[-1]).p[prob.li]
    assert float((p - prob.target).norm()) < 1e-3
