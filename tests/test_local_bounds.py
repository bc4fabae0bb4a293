"""Local model-error bounds (docs/theory.md, "Local model-error bounds"): the sup of the posterior std over a
sub-box, the error bound it gives against the true error of a drift with a known RKHS norm, the ball's
enclosure, the ball region with its own bound, and the ladder of boxes in the tube certificate."""

from __future__ import annotations

import math

import pytest
import torch

import isps_torch as ip
from isps_torch.bounds import SEKernel, proven_sigma_bar, uniform_error_bound
from isps_torch.certify.coordinates import phi_inverse
from isps_torch.certify.local_bounds import LocalBox, ball_enclosure, local_ball_region, nested_boxes
from isps_torch.experiment.config import ConfigError, load_config

F64 = torch.float64
LAMBDA = (1.5, 3.5)


def _se(a: torch.Tensor, b: torch.Tensor, ell: float, var: float) -> torch.Tensor:
    return var * torch.exp(-0.5 * torch.cdist(a / ell, b / ell) ** 2)


def test_local_bound_holds_on_a_drift_with_known_rkhs_norm():
    """f = sum_m a_m k(., z_m) has ||f||_k = sqrt(a^T K_z a); with bounded noise, eta sup_S sigma bounds
    |f - mu| on the sub-box S (dense states), the sup over S is above the sampled std there and below X's."""
    g = torch.Generator().manual_seed(3)
    ell, var = 0.8, 1.0
    z = torch.linspace(-2.5, 2.5, 7, dtype=F64).unsqueeze(-1)
    a = torch.randn(7, generator=g, dtype=F64)
    B = float(torch.sqrt(a @ _se(z, z, ell, var) @ a))
    x = -3 + 6 * torch.rand(40, 1, generator=g, dtype=F64)
    f = lambda s: _se(s, z, ell, var) @ a  # noqa: E731
    y = f(x) + 0.01 * (2 * torch.rand(40, generator=g, dtype=F64) - 1)
    kern = SEKernel((ell,), var)
    cheap = dict(samples=256, ascent_steps=5)
    ub = uniform_error_bound(x, y.unsqueeze(-1), kern, {"bound": 0.01}, B, 1e-3, [-3.0], [3.0],
                             noise_variance=[1e-4], regularization=1e-4, **cheap)  # fmt: skip
    eta, lam = ub.eta[0], ub.regularization[0]
    s_lo, s_hi = [-1.0], [1.0]
    local = proven_sigma_bar(x, kern, lam, s_lo, s_hi, tol=0.05, **cheap)
    dense = torch.linspace(-1, 1, 4001, dtype=F64).unsqueeze(-1)
    kx = _se(dense, x, ell, var)
    A = _se(x, x, ell, var) + lam * torch.eye(40, dtype=F64)
    mu = kx @ torch.linalg.solve(A, y)
    sd = torch.sqrt((var - (kx * torch.linalg.solve(A, kx.T).T).sum(-1)).clamp_min(0))
    assert local.upper >= float(sd.max())  # the proven sup is above every sampled std of S
    err = (f(dense) - mu).abs().max()
    assert float(err) <= eta * local.upper  # the local bound holds on S
    assert eta * local.upper <= ub.e_bar * (1 + 1e-9)  # and is no larger than the bound over X


def _chain():
    plant = ip.StrictFeedbackSystem(
        n=1, couplings=[1.0], input_gain=1.0,
        drifts=[lambda nu: 0.0 * nu, lambda nu: -torch.sin(nu[..., :1]) - 0.5 * nu[..., 1:2]],
        unknown=[False, True], lower=[-2.0, -2.0], upper=[2.0, 2.0], name="chain",
    )  # fmt: skip
    mu2 = lambda nu: -0.8 * torch.sin(nu[..., :1]) - 0.5 * nu[..., 1:2]  # noqa: E731
    return ip.BacksteppingController(plant, [plant.drifts[0], mu2], LAMBDA)


def _region(ctrl, e2: float):
    return ip.certified_region(
        ctrl, LAMBDA, [None, e2], [[LAMBDA[0]]], v_hat=[0.5], face_points=64, grid_evaluations=2**10,
        lipschitz_samples=256, volume_samples=500, gain_samples=64,
    )  # fmt: skip


def test_ball_enclosure_contains_the_ball():
    ctrl = _chain()
    reg = _region(ctrl, 0.2)
    r = reg.radius
    lo, hi = ball_enclosure(reg.x_star, r, [[LAMBDA[0]]], 1, [-2.0, -2.0], [2.0, 2.0])
    ang = torch.linspace(0, 2 * math.pi, 721, dtype=F64)
    ring = torch.tensor(reg.zeta_star, dtype=F64) + r * torch.stack([ang.cos(), ang.sin()], -1)
    pts = phi_inverse(ctrl, ring)
    assert bool(((pts >= lo) & (pts <= hi)).all())
    # tight: block 2's reach r sqrt(1 + lambda_1^2) is attained on the ring (phi is linear)
    assert float(pts[:, 1].max()) >= float(hi[1]) - 1e-3 * r or bool(hi[1] == 2.0)


def test_ball_region_with_its_own_bound_and_an_inconsistent_one():
    ctrl = _chain()
    wide = _region(ctrl, 3.0)  # r_inf >= r_X: no region with the bound over X
    assert not wide.certified and wide.r_X_bound is not None
    new, rec = local_ball_region(wide, lambda lo, hi: [None, 0.2], lambda eb: _region(ctrl, eb[1]), 1)
    assert rec["used"] and new.certified and new.error_bounds_scope == "ball"
    assert new.radius <= rec["enclosure_radius"] * (1 + 1e-12) and new.error_bounds[1] == 0.2
    assert ip.CertifiedRegion.from_dict(new.to_dict()).enclosure == new.enclosure
    # the tubes accept the ball with its own bound although theirs (3.0) would not keep it invariant
    cs = ip.CertifiedSet(ctrl, error_bounds=[None, 3.0], lipschitz=[[LAMBDA[0]]], v_hat=[0.5], region=new)
    assert cs.ball_invariant
    # a bound over the enclosure too large for the radius it was computed for is not used
    kept, rec2 = local_ball_region(wide, lambda lo, hi: [None, 2.5], lambda eb: _region(ctrl, eb[1]), 1)
    assert kept is wide and not rec2["used"] and "why_not" in rec2
    # a region of scope X computed with smaller bounds than the tubes' is still rejected
    small = _region(ctrl, 0.2)
    cs2 = ip.CertifiedSet(ctrl, error_bounds=[None, 3.0], lipschitz=[[LAMBDA[0]]], v_hat=[0.5], region=small)
    assert not cs2.ball_invariant and "not invariant" in cs2.why_none


def test_ladder_certifies_inside_its_box_and_leaves_the_global_path_alone():
    ctrl = _chain()
    wide = _region(ctrl, 3.0)
    region, _ = local_ball_region(wide, lambda lo, hi: [None, 0.2], lambda eb: _region(ctrl, eb[1]), 1)
    kw = dict(lipschitz=[[LAMBDA[0]]], v_hat=[0.5], region=region)
    g = torch.Generator().manual_seed(0)
    x0 = -2 + 4 * torch.rand(120, 2, generator=g, dtype=F64)
    plain = ip.CertifiedSet(ctrl, error_bounds=[None, 3.0], **kw)
    ((lo, hi),) = nested_boxes(region.x_star, [-2.0, -2.0], [2.0, 2.0], [0.8])
    box = LocalBox(tuple(lo.tolist()), tuple(hi.tolist()), (None, 0.2), 0.8)
    lad = ip.CertifiedSet(ctrl, error_bounds=[None, 3.0], local_boxes=[box], **kw)
    c0 = plain.certify(x0)
    c1, level = lad.certify_levels(x0)
    assert bool(((level == 0) == c0.certified).all())  # the bounds over X decide first, unchanged
    by_box = level == 1
    assert int(by_box.sum()) > 10
    assert bool(((x0[by_box] >= lo) & (x0[by_box] <= hi)).all())  # certified by the box: inside it
    alone = ip.CertifiedSet(ctrl, error_bounds=[None, 0.2], lower=lo, upper=hi, **kw).certify(x0)
    assert bool((c1.certified == (c0.certified | alone.certified)).all())
    assert int(c1.certified.sum()) > int(c0.certified.sum())
    back = ip.CertifiedSet.from_dict(lad.to_dict(), ctrl)
    assert back.local_boxes == lad.local_boxes
    bad = LocalBox((-3.0, -1.0), (1.0, 1.0), (None, 0.2))
    with pytest.raises(ValueError, match="local box must lie in X"):
        ip.CertifiedSet(ctrl, error_bounds=[None, 3.0], local_boxes=[bad], **kw)


def test_config_switch(tmp_path):
    cfg = load_config("configs/manipulator_region.yaml")
    assert cfg.certify.local_bounds.enabled
    off = load_config("configs/manipulator_region.yaml", overrides=["certify.local_bounds.enabled=false"])
    assert not off.certify.local_bounds.enabled
    with pytest.raises(ConfigError, match="certify.local_bounds"):
        load_config("configs/manipulator_region.yaml", overrides=["certify.local_bounds.scales=[1.5]"])


def test_along_tubes_config():
    cfg = load_config("configs/manipulator_region.yaml")
    at = cfg.certify.local_bounds.along_tubes
    assert at.enabled and at.rho_max > 0 and at.order >= 1
    off = load_config("configs/manipulator_region.yaml", overrides=["certify.local_bounds.along_tubes.enabled=false"])
    assert not off.certify.local_bounds.along_tubes.enabled
    for bad in ("rho_max=0", "order=0", "max_cells=0", "tol=-1"):
        with pytest.raises(ConfigError, match="certify.local_bounds.along_tubes"):
            load_config("configs/manipulator_region.yaml", overrides=[f"certify.local_bounds.along_tubes.{bad}"])
