"""Bad input to every public function gives a clear Python error that names the problem."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_cmtm as tc
import oracles as O


@pytest.fixture(scope="module")
def panda():
    return tc.load_urdf(O.erd_path(O.ROBOTS["panda"][0]))


@pytest.fixture(scope="module")
def talos():
    return tc.load_urdf(O.erd_path(O.ROBOTS["talos"][0]), floating_base=True)


def z(*shape, dtype=torch.float64, device="cpu"):
    return torch.zeros(shape, dtype=dtype, device=device)


# every public function taking (model, q, qd, qdd), with the arguments it needs
FUNCS = {
    "forward_kinematics": lambda m, q, qd, qdd: tc.forward_kinematics(m, q, qd, qdd),
    "inverse_dynamics": lambda m, q, qd, qdd: tc.inverse_dynamics(m, q, qd, qdd),
    "joint_forces": lambda m, q, qd, qdd: tc.joint_forces(m, q, qd, qdd),
    "external_wrench": lambda m, q, qd, qdd: tc.external_wrench(m, q, qd, qdd),
    "zmp": lambda m, q, qd, qdd: tc.zmp(m, q, qd, qdd),
    "center_of_mass": lambda m, q, qd, qdd: tc.center_of_mass(m, q, qd, qdd),
    "bias_forces": lambda m, q, qd, qdd: tc.bias_forces(m, q, qd),
}
Q_ONLY = {"mass_matrix": lambda m, q: tc.mass_matrix(m, q), "center_of_mass": lambda m, q: tc.center_of_mass(m, q),
          "forward_kinematics": lambda m, q: tc.forward_kinematics(m, q)}
ALL = list(FUNCS)


def name(fn):
    """The function name an error message starts with."""
    return fn


@pytest.mark.parametrize("fn", ALL)
def test_valid_call_runs(talos, fn):
    """The baseline every error case below perturbs is accepted (so the errors come from the perturbation)."""
    FUNCS[fn](talos, z(4, 38), z(4, 38), z(4, 38) + 0.0)


@pytest.mark.parametrize("fn", ALL)
def test_wrong_q_length(panda, fn):
    with pytest.raises(ValueError, match=rf"{name(fn)}: q has shape \(7,\), expected \(\.\.\., 9\).*'panda'.*nq = 9"):
        FUNCS[fn](panda, z(7), z(9), z(9))


@pytest.mark.parametrize("fn", ALL)
def test_wrong_qd_length(panda, fn):
    with pytest.raises(ValueError, match=rf"{name(fn)}: qd has shape \(2, 10\), expected \(\.\.\., 9\).*nv = 9"):
        FUNCS[fn](panda, z(2, 9), z(2, 10), z(2, 9))


@pytest.mark.parametrize("fn", [f for f in ALL if f != "bias_forces"])
def test_wrong_qdd_length(panda, fn):
    with pytest.raises(ValueError, match=rf"{name(fn)}: qdd has shape \(8,\), expected \(\.\.\., 9\)"):
        FUNCS[fn](panda, z(9), z(9), z(8))


def test_scalar_q(panda):
    with pytest.raises(ValueError, match=r"q has shape \(\), expected \(\.\.\., 9\)"):
        tc.mass_matrix(panda, torch.tensor(0.0, dtype=torch.float64))


@pytest.mark.parametrize("fn", ALL)
def test_mismatched_batch_shapes(panda, fn):
    with pytest.raises(ValueError, match=rf"{name(fn)}: batch shapes differ: q is \(3, 9\), qd is \(4, 9\)"):
        FUNCS[fn](panda, z(3, 9), z(4, 9), z(3, 9))
    if fn != "bias_forces":
        with pytest.raises(ValueError, match=r"batch shapes differ: q is \(2, 3, 9\), qdd is \(3, 9\)"):
            FUNCS[fn](panda, z(2, 3, 9), z(2, 3, 9), z(3, 9))


@pytest.mark.parametrize("fn", ALL)
def test_mixed_dtypes(panda, fn):
    with pytest.raises(TypeError, match=r"mixed dtypes: q is torch.float64 but qd is torch.float32"):
        FUNCS[fn](panda, z(9), z(9, dtype=torch.float32), z(9))
    if fn != "bias_forces":
        with pytest.raises(TypeError, match=r"mixed dtypes: q is torch.float32 but qdd is torch.float64"):
            FUNCS[fn](panda, z(9, dtype=torch.float32), z(9, dtype=torch.float32), z(9))


@pytest.mark.parametrize("fn", ALL)
def test_mixed_devices(panda, fn):
    """Simulated with "meta" tensors (no data), or CUDA when there is one."""
    other = "cuda" if torch.cuda.is_available() else "meta"
    with pytest.raises(ValueError, match=rf"mixed devices: q is on cpu but qd is on {other}"):
        FUNCS[fn](panda, z(9), z(9, device=other), z(9))


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool, torch.float16, torch.complex128])
def test_bad_dtypes(panda, dtype):
    with pytest.raises(TypeError, match=rf"inverse_dynamics: q must be float32 or float64, got {dtype}"):
        tc.inverse_dynamics(panda, z(9, dtype=dtype), z(9), z(9))
    with pytest.raises(TypeError, match=rf"mass_matrix: q must be float32 or float64, got {dtype}"):
        tc.mass_matrix(panda, z(9, dtype=dtype))


def test_python_sequences_are_accepted(panda):
    """Lists / numpy arrays become tensors of the model's dtype (not an error)."""
    tau = tc.inverse_dynamics(panda, [0.0] * 9, np.zeros(9), [0.0] * 9)
    assert tau.dtype == torch.float64 and tau.shape == (9,)
    with pytest.raises(TypeError, match="q: expected a tensor, got str"):
        tc.inverse_dynamics(panda, "abc", z(9), z(9))


@pytest.mark.parametrize("fn", ALL)
@pytest.mark.parametrize("which,bad", [("q", float("nan")), ("qd", float("inf")), ("qdd", -float("inf"))])
def test_non_finite(panda, fn, which, bad):
    if fn == "bias_forces" and which == "qdd":
        pytest.skip("bias_forces takes no qdd")
    args = {"q": z(2, 9), "qd": z(2, 9), "qdd": z(2, 9)}
    args[which][1, 3] = bad
    with pytest.raises(ValueError, match=rf"{name(fn)}: {which} contains non-finite values"):
        FUNCS[fn](panda, args["q"], args["qd"], args["qdd"])


@pytest.mark.parametrize("fn", ["inverse_dynamics", "external_wrench", "bias_forces", "joint_forces"])
def test_missing_required(panda, fn):
    with pytest.raises(TypeError, match=rf"{name(fn)}: qd is required"):
        FUNCS[fn](panda, z(9), None, z(9))


def test_missing_optional_become_zeros(panda):
    q = torch.linspace(-1, 1, 9, dtype=torch.float64)
    a = tc.forward_kinematics(panda, q)
    b = tc.forward_kinematics(panda, q, z(9), z(9))
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert isinstance(tc.center_of_mass(panda, q), torch.Tensor)
    assert len(tc.center_of_mass(panda, q, z(9))) == 2 and len(tc.center_of_mass(panda, q, z(9), z(9))) == 3


@pytest.mark.parametrize("fn", list(FUNCS) + ["mass_matrix"])
def test_not_a_model(fn):
    f = FUNCS.get(fn) or (lambda m, q, qd, qdd: tc.mass_matrix(m, q))
    with pytest.raises(TypeError, match=r"first argument must be a torch_cmtm.Model, got dict"):
        f({}, z(9), z(9), z(9))


def test_zmp_undefined_without_vertical_force(talos):
    """Zero gravity, robot at rest: F_ex = 0, so the ZMP is undefined."""
    with pytest.raises(ValueError, match=r"zmp: the vertical component of the external wrench is \(close to\) zero"):
        tc.zmp(talos, z(38), z(38), z(38), gravity=(0.0, 0.0, 0.0))
    # one sample of a batch is enough to be refused
    qdd = z(3, 38)
    qdd[:, 2] = torch.tensor([9.81, 9.81, 0.0])  # base accelerating upwards in two samples
    with pytest.raises(ValueError, match="ZMP is undefined"):
        tc.zmp(talos, z(3, 38), z(3, 38), qdd, gravity=(0.0, 0.0, 0.0))
    assert tc.zmp(talos, z(2, 38), z(2, 38), qdd[:2], gravity=(0.0, 0.0, 0.0)).shape == (2, 2)


@pytest.mark.parametrize("g", [(0.0, -9.81), (1.0, 2.0, 3.0, 4.0)])
def test_bad_gravity_shape(panda, g):
    with pytest.raises(ValueError, match=r"gravity must have shape \(3,\)"):
        tc.inverse_dynamics(panda, z(9), z(9), z(9), gravity=g)


def test_non_finite_gravity(panda):
    with pytest.raises(ValueError, match="gravity contains non-finite values"):
        tc.bias_forces(panda, z(9), z(9), gravity=(0.0, float("nan"), -9.81))
