"""StrictFeedbackSystem construction, validation and the two case-study vector fields."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import assert_allclose

from isps_torch import StrictFeedbackSystem, maglev_system, manipulator_system

F64 = torch.float64


def _toy(**over):
    kw = dict(
        n=2,
        couplings=[1.5],
        input_gain=2.0,
        drifts=[lambda nu: -nu, lambda nu: torch.sin(nu[..., :2]) * nu[..., 2:]],
        unknown=[False, True],
        lower=[-1] * 4,
        upper=[1] * 4,
        name="toy",
    )
    kw.update(over)
    return StrictFeedbackSystem(**kw)


def test_vector_field_batched_over_leading_shape():
    sys = _toy()
    x = torch.randn(3, 5, 4, dtype=F64)
    u = torch.randn(3, 5, 2, dtype=F64)
    dx = sys.vector_field(x, u)
    assert dx.shape == (3, 5, 4)
    expected = torch.cat([-x[..., :2] + 1.5 * x[..., 2:], torch.sin(x[..., :2]) * x[..., 2:] + 2.0 * u], -1)
    assert_allclose(dx, expected, atol=1e-15)


@pytest.mark.parametrize(
    "over, match",
    [
        ({"couplings": [0.0]}, r"b_1"),
        ({"couplings": [1.0, 2.0]}, r"h-1 = 1"),
        ({"lower": [0, 0, 1, 0], "upper": [1, 1, 1, 1]}, r"empty.*coordinate\(s\) \[2\]"),
        ({"lower": [0, 0, 0]}, r"lower must have d = h\*n = 4"),
        ({"drifts": [lambda nu: nu, lambda nu: nu]}, r"drift f_2 must map nu_2 .* returned \(2, 4\)"),
        ({"unknown": [True]}, r"unknown must hold h = 2"),
        ({"input_gain": 0.0}, r"input_gain must be finite and nonzero"),
        ({"input_gain": lambda x: torch.ones(x.shape[0], 3)}, r"input_gain must return"),
        ({"n": 0}, r"n must be a positive integer"),
        ({"upper": [1, 1, float("inf"), 1]}, r"upper must be finite"),
    ],
)
def test_construction_errors_are_clear(over, match):
    with pytest.raises((ValueError, TypeError), match=match):
        _toy(**over)


def test_matrix_gain_solve_and_apply_are_inverse():
    def gain(x):
        a = torch.stack([2 + torch.cos(x[..., 0]), 0.3 * x[..., 1]], -1)
        b = torch.stack([0.1 * x[..., 2], 1.5 + x[..., 3] ** 2], -1)
        return torch.stack([a, b], -2)

    sys = _toy(input_gain=gain)
    x = sys.sample_uniform(7, generator=torch.Generator().manual_seed(0))
    r = torch.randn(7, 2, dtype=F64)
    u = sys.solve_input_gain(x, r)
    assert_allclose(sys.apply_input_gain(x, u), r, atol=1e-13)


def test_maglev_vector_field_by_hand():
    sys = maglev_system()
    assert (sys.h, sys.n, sys.couplings, sys.unknown) == (3, 1, (1.0, 1.0), (False, True, True))
    M, g, R, a = 1.0, 9.81, 1.0, 0.5
    states = [(1.5, 0.5, 7.0, 200.0), (2.5, -0.5, 2.0, -3.0), (0.3, 4.0, 16.0, 0.7)]
    x = torch.tensor([s[:3] for s in states], dtype=F64)
    u = torch.tensor([[s[3]] for s in states], dtype=F64)
    expected = [
        [x2 / M, x3 / (2 * a) - M * g, -(2 * R / a) * (1 - x1) * x3 + 2 * math.sqrt(x3) * v]
        for x1, x2, x3, v in states
    ]
    assert_allclose(sys.vector_field(x, u), torch.tensor(expected, dtype=F64), atol=1e-12)


def test_maglev_gain_is_nan_outside_xi3_positive_with_finite_gradient():
    sys = maglev_system()
    x = torch.tensor([[1.0, 0.0, -0.5], [1.0, 0.0, 4.0]], dtype=F64, requires_grad=True)
    g = sys.input_gain(x)
    assert torch.isnan(g[0]) and float(g[1].detach()) == pytest.approx(4.0)
    g[1].backward()
    assert torch.isfinite(x.grad).all()
    assert float(x.grad[1, 2]) == pytest.approx(1 / math.sqrt(4.0))


def _manip_by_hand(t1, t2, w1, w2, tau1, tau2, m=1.0, l=1.0, ag=9.81):
    m11 = m * l * l * (5 / 3 + math.cos(t2))
    m12 = m * l * l * (1 / 3 + 0.5 * math.cos(t2))
    m22 = m * l * l / 3
    h1 = m * l * l * math.sin(t2) * (-0.5 * w2 * w2 - w1 * w2)
    h2 = m * l * l * math.sin(t2) * 0.5 * w1 * w1
    c1 = m * ag * l * (1.5 * math.cos(t1) + 0.5 * math.cos(t1 + t2))
    c2 = m * ag * l * 0.5 * math.cos(t1 + t2)
    r1, r2 = -h1 - c1 + tau1, -h2 - c2 + tau2
    det = m11 * m22 - m12 * m12
    a1 = (m22 * r1 - m12 * r2) / det
    a2 = (-m12 * r1 + m11 * r2) / det
    return [w1, w2, a1, a2]


@pytest.mark.parametrize("params", [{}, {"mass": 2.0, "length": 0.7, "gravity": 3.0}])
def test_manipulator_vector_field_by_hand(params):
    sys = manipulator_system(**params)
    kw = {"m": params.get("mass", 1.0), "l": params.get("length", 1.0), "ag": params.get("gravity", 9.81)}
    rows = [
        (3.0, -2.65, 0.1, 0.1, -1.0, 2.0),
        (-3.0, 1.65, -0.1, -0.1, 0.5, 0.0),
        (0.2, 0.4, 0.05, -0.07, 0.0, 0.0),
    ]
    x = torch.tensor([r[:4] for r in rows], dtype=F64)
    u = torch.tensor([r[4:] for r in rows], dtype=F64)
    expected = torch.tensor([_manip_by_hand(*r, **kw) for r in rows], dtype=F64)
    assert_allclose(sys.vector_field(x, u), expected, atol=1e-12)


def test_contains_and_uniform_samples_in_box(gen):
    sys = manipulator_system()
    x = sys.sample_uniform(1000, generator=gen)
    assert x.dtype == F64 and sys.contains(x).all()
    assert not sys.contains(torch.tensor([[0.0, 0.0, 0.2, 0.0]], dtype=F64)).any()
