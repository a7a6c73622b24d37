"""The backend and gradient-mode switches are thread-local, and their context managers restore them."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

import torch_cmtm as tc


def _in_thread(fn):
    out, err = [], []

    def run():
        try:
            out.append(fn())
        except BaseException as e:  # noqa: BLE001 - reported in the main thread
            err.append(e)

    t = threading.Thread(target=run)
    t.start()
    t.join()
    if err:
        raise err[0]
    return out[0]


def test_defaults_and_context_managers_restore():
    assert (tc.get_backend(), tc.get_gradient_mode()) == ("auto", "analytic")
    with tc.use_backend("torch"):
        assert tc.get_backend() == "torch"
        with tc.gradient_mode("autograd"):
            assert tc.get_gradient_mode() == "autograd"
        assert tc.get_gradient_mode() == "analytic"
    assert tc.get_backend() == "auto"
    with pytest.raises(RuntimeError, match="boom"):
        with tc.use_backend("torch"), tc.gradient_mode("autograd"):
            raise RuntimeError("boom")
    assert (tc.get_backend(), tc.get_gradient_mode()) == ("auto", "analytic")
    with pytest.raises(ValueError, match="backend must be"):
        with tc.use_backend("numpy"):
            pass
    assert tc.get_backend() == "auto"


def test_switches_are_thread_local():
    """A switch set in one thread (plainly or in a with block) is invisible to other threads, and a new
    thread starts from the defaults."""
    tc.set_backend("torch")
    tc.set_gradient_mode("autograd")
    try:
        assert _in_thread(lambda: (tc.get_backend(), tc.get_gradient_mode())) == ("auto", "analytic")

        def other():
            with tc.use_backend("torch"), tc.gradient_mode("autograd"):
                pass
            tc.set_gradient_mode("analytic")
            return tc.get_gradient_mode()

        assert _in_thread(other) == "analytic"
        assert (tc.get_backend(), tc.get_gradient_mode()) == ("torch", "autograd")  # untouched here
    finally:
        tc.set_backend("auto")
        tc.set_gradient_mode("analytic")


def _arm():
    b = tc.ModelBuilder()
    b.add_link("base").add_link("l1", mass=1.0, com=(0, 0.05, 0.1), inertia=np.diag([0.01, 0.02, 0.005]))
    b.add_link("l2", mass=0.5, com=(0.05, 0, 0.1), inertia=np.diag([0.004, 0.003, 0.002]))
    b.add_joint("j1", "spherical", "base", "l1", xyz=(0, 0, 0.1))
    b.add_joint("j2", "revolute", "l1", "l2", xyz=(0, 0, 0.2), axis=(0, 1, 0))
    return b.build()


def test_threads_compute_with_their_own_switches(gen):
    """Two threads run with different switches at the same time (a barrier makes them overlap): each
    gets its own path's result, and both agree with the main thread's."""
    m = _arm()
    q, qd, qdd = (torch.randn(8, m.nv, generator=gen, dtype=torch.float64) for _ in range(3))
    ref_tau = tc.inverse_dynamics(m, q, qd, qdd)
    x = q.clone().requires_grad_()
    tc.inverse_dynamics(m, x, qd, qdd).square().sum().backward()
    ref_grad = x.grad
    barrier = threading.Barrier(2)
    res = {}

    def worker(backend, mode):
        with tc.use_backend(backend), tc.gradient_mode(mode):
            barrier.wait()
            for _ in range(20):
                xi = q.clone().requires_grad_()
                tau = tc.inverse_dynamics(m, xi, qd, qdd)
                tau.square().sum().backward()
                assert (tc.get_backend(), tc.get_gradient_mode()) == (backend, mode)
            res[backend, mode] = (tau.detach(), xi.grad, type(tau.grad_fn).__name__)

    threads = [threading.Thread(target=worker, args=a) for a in (("torch", "autograd"), ("auto", "analytic"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(res) == 2
    assert res["auto", "analytic"][2] == "RneaFnBackward"  # the analytic backward (the kernels' fast path) ...
    assert "Fn" not in res["torch", "autograd"][2]  # ... and autograd through the torch recursion
    for tau, g, _ in res.values():
        torch.testing.assert_close(tau, ref_tau, rtol=0, atol=1e-13)
        torch.testing.assert_close(g, ref_grad, rtol=0, atol=1e-12)
