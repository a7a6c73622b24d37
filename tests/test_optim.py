"""Penalty method and augmented Lagrangian on small problems with known answers, batched."""
import math

import pytest
import torch

from torch_cmtm.optim import augmented_lagrangian, penalty_method

torch.set_num_threads(1)
D = torch.float64


def _qp(batch_targets):
    """min |x - a|^2 s.t. x1 + x2 <= 1: answer a - relu(a1 + a2 - 1)/2 (1, 1)."""
    a = torch.tensor(batch_targets, dtype=D)
    x = torch.zeros_like(a, requires_grad=True)
    fun = lambda: ((x - a).square().sum(-1), {"lin": x.sum(-1, keepdim=True) - 1.0})
    excess = torch.relu(a.sum(-1) - 1.0)
    answer = a - 0.5 * excess[:, None]
    return x, fun, answer


@pytest.mark.parametrize("solver", [penalty_method, augmented_lagrangian])
def test_qp_active_linear_constraint_batched(solver):
    x, fun, answer = _qp([[1.0, 1.0], [0.0, 0.0], [2.0, 0.0], [0.2, 0.3]])
    res = solver(fun, [x], batch_shape=(4,), tol=1e-8, max_outer=30, progress=False)
    assert res.converged.all()
    assert torch.allclose(x.detach(), answer, atol=1e-6)
    assert len(res.history) == res.n_outer and res.history[-1]["violation"].shape == (4,)
    # inactive problems (inside the feasible set) stop after one outer iteration at the unconstrained optimum
    assert torch.allclose(x.detach()[1], torch.zeros(2, dtype=D), atol=1e-10)


def test_al_multiplier_is_kkt():
    """min |x - a|^2 s.t. x1 + x2 <= 1: for a = (1, 1) the constraint is active, x* = (0.5, 0.5) and the KKT
    condition 2 (x - a) + lam (1, 1) = 0 gives lam* = 1; for a = (0, 0.2) it is inactive, lam* = 0.
    Measured at tol = 1e-10: |x - x*| 2.1e-10, |lam - lam*| 4.1e-10, stationarity 6.5e-13, complementary
    slackness 4.2e-10 (asserted ~100x above)."""
    x, fun, answer = _qp([[1.0, 1.0], [0.0, 0.2]])
    res = augmented_lagrangian(fun, [x], batch_shape=(2,), tol=1e-10, max_outer=30, progress=False)
    assert res.converged.all()
    lam = res.multipliers["lin"]
    assert lam.shape == (2, 1)
    x_err = float((x.detach() - torch.tensor([[0.5, 0.5], [0.0, 0.2]], dtype=D)).abs().max())
    lam_err = float((lam - torch.tensor([[1.0], [0.0]], dtype=D)).abs().max())
    assert x_err < 2e-8, x_err
    assert lam_err < 5e-8, lam_err
    # stationarity of the Lagrangian and complementary slackness at the returned point
    a = torch.tensor([[1.0, 1.0], [0.0, 0.2]], dtype=D)
    grad_L = 2 * (x.detach() - a) + lam
    assert float(grad_L.abs().max()) < 1e-10
    assert float((lam[:, 0] * (x.detach().sum(-1) - 1.0)).abs().max()) < 5e-8
    # the penalty method reports no multipliers
    x2, fun2, _ = _qp([[1.0, 1.0]])
    assert penalty_method(fun2, [x2], batch_shape=(1,), tol=1e-6, progress=False).multipliers == {}


@pytest.mark.parametrize("solver", [penalty_method, augmented_lagrangian])
def test_rosenbrock_in_disk(solver):
    """min (1-x)^2 + 100 (y - x^2)^2 s.t. x^2 + y^2 <= r^2. For r = 1 the optimum is on the circle near
    (0.7864, 0.6177) (known reference); for r = 2 it is the unconstrained (1, 1)."""
    r = torch.tensor([1.0, 2.0], dtype=D)
    xy = torch.zeros(2, 2, dtype=D, requires_grad=True)

    def fun():
        x, y = xy[:, 0], xy[:, 1]
        f = (1 - x) ** 2 + 100 * (y - x * x) ** 2
        return f, {"disk": (xy.square().sum(-1) - r * r)[:, None]}

    res = solver(fun, [xy], batch_shape=(2,), tol=1e-9, max_outer=40, progress=False)
    assert res.converged.all()
    sol = xy.detach()
    assert torch.allclose(sol[1], torch.ones(2, dtype=D), atol=1e-5)
    assert abs(float(sol[0].norm()) - 1.0) < 1e-6
    # stationarity on the circle: grad f parallel to the normal, pointing inwards
    x, y = sol[0]
    gf = torch.stack((-2 * (1 - x) - 400 * x * (y - x * x), 200 * (y - x * x)))
    cross = gf[0] * y - gf[1] * x
    # (the penalty method's inner solves at large weights are ill-conditioned: stationarity to 1e-3)
    rel = 1e-4 if solver is augmented_lagrangian else 1e-3
    assert abs(float(cross)) < rel * float(gf.norm()) and float(gf @ sol[0]) < 0
    assert torch.allclose(sol[0], torch.tensor([0.7864, 0.6177], dtype=D), atol=2e-4)


def test_feasibility_problem_and_module_params():
    lin = torch.nn.Linear(3, 1, bias=False).double()
    with torch.no_grad():
        lin.weight.fill_(5.0)

    def fun():
        w = lin.weight[0]
        return None, {"box": torch.cat((w - 1.0, -1.0 - w))[None]}

    res = penalty_method(fun, lin, batch_shape=(1,), tol=1e-6, progress=False)
    assert res.converged.all() and float(lin.weight.detach().max()) <= 1.0 + 1e-6


def test_bad_input():
    x = torch.zeros(2, 2, dtype=D, requires_grad=True)
    with pytest.raises(ValueError, match="shape"):
        penalty_method(lambda: (x.sum(), {}), [x], batch_shape=(2,), progress=False)
    with pytest.raises(ValueError, match="return"):
        penalty_method(lambda: x.sum(-1), [x], batch_shape=(2,), progress=False)
    with pytest.raises(ValueError, match="constraint 'g'"):
        penalty_method(lambda: (x.sum(-1), {"g": x.sum()}), [x], batch_shape=(2,), progress=False)
    with pytest.raises(ValueError, match="leaf"):
        penalty_method(lambda: (x.sum(-1), {}), [x * 2], batch_shape=(2,), progress=False)
    with pytest.raises(ValueError, match="growth"):
        penalty_method(lambda: (x.sum(-1), {}), [x], batch_shape=(2,), growth=0.5, progress=False)
    with pytest.raises(ValueError, match="batch_shape"):
        augmented_lagrangian(lambda: (x.sum(-1), {}), [x], batch_shape=(3,), progress=False)
