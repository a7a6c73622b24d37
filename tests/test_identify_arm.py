"""The identification example (examples/identify_arm.py), shortened (``--quick``): the optimised excitation
trajectory has a lower condition number, identifies the base parameters better and predicts the torques of
a validation trajectory better than the non-optimised one of the same length, within the Panda's real
limits; the fitted models are physically consistent. The example asserts all of this itself; the test
repeats the comparisons on its returned numbers."""

import pytest

from example_modules import load_example

import mujoco  # noqa: F401


def _example():
    return load_example("identify_arm")


def test_identify_arm_quick(tmp_path):
    out = _example().main(["--quick", "--fig-dir", str(tmp_path)])
    opt, non = out["optimised"], out["non-optimised"]
    assert out["cond"]["optimised"] < 0.5 * out["cond"]["non-optimised"]
    assert opt["err_ls"] < non["err_ls"]                       # base parameters closer to the real robot's
    assert opt["val_ls"] < non["val_ls"] and opt["val_fit"] < non["val_fit"]  # better torque prediction
    assert opt["consistent"] and non["consistent"]
    assert opt["val_fit"] < 0.1 * out["cad_val"]               # far better than the CAD model
    for lim in out["violation"].values():                      # the real limits hold on 2001 samples
        assert lim["position"] > 0 and lim["velocity"] < 1 and lim["torque"] < 1
    assert {p.name for p in tmp_path.iterdir()} == {"identify_arm_singular_values.png", "identify_arm_torques.png"}
