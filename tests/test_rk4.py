"""RK4 against expm, convergence order, batching, decimation, grid errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import assert_allclose
from scipy.linalg import expm

from isps_torch import odeint_rk4
from isps_torch.sim import TimeGridError, save_indices

F64 = torch.float64
A = torch.tensor([[-0.5, 2.0, 0.0], [-2.0, -0.5, 1.0], [0.0, -1.0, -0.2]], dtype=F64)


def linear(t, x):
    return x @ A.T


def test_rk4_matches_expm_at_small_step():
    x0 = torch.tensor([[1.0, -0.5, 2.0]], dtype=F64)
    sol = odeint_rk4(linear, x0, t_final=2.0, dt=1e-3)
    exact = x0.numpy() @ expm(2.0 * A.numpy()).T
    err = float(np.abs(sol.y[-1].numpy() - exact).max())
    assert err < 1e-10, err


def test_rk4_convergence_order_is_four():
    x0 = torch.tensor([[1.0, -0.5, 2.0]], dtype=F64)
    exact = x0.numpy() @ expm(2.0 * A.numpy()).T
    dts = np.array([0.2, 0.1, 0.05, 0.025, 0.0125])
    errs = [
        float(np.abs(odeint_rk4(linear, x0, t_final=2.0, dt=float(dt)).y[-1].numpy() - exact).max())
        for dt in dts
    ]
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert abs(slope - 4.0) < 0.3, (slope, errs)


def test_batched_equals_loop_and_leading_shape():
    def f(t, x):
        return torch.stack([x[..., 1], -torch.sin(x[..., 0]) - 0.1 * x[..., 1] + 0.3 * math.cos(t)], -1)

    x0 = torch.randn(4, 3, 2, dtype=F64)
    sol = odeint_rk4(f, x0, t_final=1.0, dt=0.01)
    assert sol.y.shape == (101, 4, 3, 2)
    for i in range(4):
        for j in range(3):
            single = odeint_rk4(f, x0[i, j], t_final=1.0, dt=0.01).y
            assert_allclose(sol.y[:, i, j], single, atol=1e-12)


def test_decimation_keeps_endpoints_and_observe_reduces():
    x0 = torch.ones(5, 3, dtype=F64)
    full = odeint_rk4(linear, x0, t_final=1.0, dt=0.01)
    dec = odeint_rk4(linear, x0, t_final=1.0, dt=0.01, save_every=30, observe=lambda t, x: x.norm(dim=-1))
    assert dec.t.tolist()[0] == 0.0 and dec.t.tolist()[-1] == pytest.approx(1.0)
    assert dec.y.shape == (len(save_indices(100, 30)), 5)
    assert_allclose(dec.y[-1], full.y[-1].norm(dim=-1), atol=1e-15)
    ends = odeint_rk4(linear, x0, t_final=1.0, dt=0.01, save_every=None)
    assert ends.y.shape == (2, 5, 3)


@pytest.mark.parametrize(
    "t_final, dt", [(1.0, 0.3), (1.0, 0.0), (1.0, -0.1), (0.0, 0.1), (1.0, float("nan"))]
)
def test_bad_time_grid_is_an_error(t_final, dt):
    with pytest.raises(TimeGridError):
        odeint_rk4(linear, torch.ones(1, 3, dtype=F64), t_final=t_final, dt=dt)


def test_gradients_flow_through_the_saved_grid():
    """The saved grid is one preallocated tensor written step by step: autograd must see through it,
    for states and for observations, and match the closed form d/dx0 of expm(A t) x0 (linear field)."""
    x0 = torch.tensor([[0.3, -0.2, 0.5], [1.0, 0.1, -0.4]], dtype=F64, requires_grad=True)

    def saved(x):
        return odeint_rk4(lambda t, z: torch.sin(z) @ A.T, x, t_final=0.1, dt=0.01, save_every=3).y

    def observed(x):
        return odeint_rk4(linear, x, t_final=0.1, dt=0.01, observe=lambda t, z: z.norm(dim=-1)).y

    assert torch.autograd.gradcheck(saved, (x0,))
    assert torch.autograd.gradcheck(observed, (x0,))
    y = odeint_rk4(linear, x0, t_final=0.5, dt=1e-3).y[-1]
    (jac,) = torch.autograd.grad(y[0].sum(), x0)
    expect = expm(A.numpy() * 0.5).sum(0)  # d/dx0 of sum_i (e^{At} x0)_i
    assert_allclose(jac[0], torch.from_numpy(expect), atol=1e-10)
    assert float(jac[1].abs().max()) == 0.0
