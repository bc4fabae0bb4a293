"""fit_gp: L-BFGS-B on the exact marginal likelihood, restarts, jitter, fixed hyperparameters (the restart
and rollback behaviour of both kinds: ``tests/test_gp_contract.py``)."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch

from isps_torch.gp import (
    CholeskyError,
    Float32InputWarning,
    GPHyperparameters,
    RestartStatus,
    exact_gpytorch_settings,
    fit_gp,
    log_marginal_likelihood,
)
from isps_torch.gp.linalg import se_kernel

DT = torch.float64


def _draw_from_gp(num: int, hp: GPHyperparameters, seed: int):
    """Inputs uniform in [-2, 2]^D and targets drawn from the GP prior with ``hp`` plus its noise."""
    g = torch.Generator().manual_seed(seed)
    x = 4.0 * torch.rand(num, hp.input_dim, generator=g, dtype=DT) - 2.0
    k = se_kernel(x, x, hp.lengthscale_tensor(), hp.signal_variance())
    L = torch.linalg.cholesky(k + 1e-10 * torch.eye(num, dtype=DT))
    f = (L @ torch.randn(hp.num_outputs, num, 1, generator=g, dtype=DT)).squeeze(-1).T
    noise = torch.tensor(hp.noise_std, dtype=DT) * torch.randn(num, hp.num_outputs, generator=g, dtype=DT)
    return x, f + noise


TRUE = GPHyperparameters(signal_std=(2.0,), lengthscales=((0.5, 1.5),), noise_std=(0.05,))


@pytest.fixture(scope="module")
def gp_data():
    return _draw_from_gp(200, TRUE, seed=0)


def test_fit_recovers_known_hyperparameters(gp_data):
    """Data from a GP with known hyperparameters: lengthscales within 20 %, signal std within 35 % (N = 200;
    the signal std of one draw is the least identifiable), and a marginal likelihood at least the true
    one's."""
    x, y = gp_data
    model = fit_gp(x, y, noise_std=0.05, restarts=2, progress=False)
    hp = model.hyperparameters
    ls = np.array(hp.lengthscales[0])
    assert np.all(np.abs(ls / np.array(TRUE.lengthscales[0]) - 1.0) < 0.2), ls
    assert abs(hp.signal_std[0] / TRUE.signal_std[0] - 1.0) < 0.35, hp.signal_std
    assert hp.noise_std == (0.05,)
    result = model.fit_result
    assert result.method == "lbfgsb" and not result.learn_noise
    assert result.mll >= log_marginal_likelihood(x, y, TRUE)[0] - 1e-6
    assert result.mll == pytest.approx(max(r.mll for r in result.restarts if r.ok), abs=1e-6)
    assert [r.init for r in result.restarts] == ["data-driven", "sampled"]
    assert all(r.status != RestartStatus.FAILED.value for r in result.restarts)
    assert result.duration_s > 0 and result.jitter == (0.0,)
    # the exact MLL agrees with GPyTorch's ExactMarginalLogLikelihood (which divides by N)
    gp = model.model
    gp.train()
    with exact_gpytorch_settings(), torch.no_grad():
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(gp.likelihood, gp)
        value = mll(gp(*gp.train_inputs), gp.train_targets).sum() * x.shape[0]
    gp.eval()
    assert float(value) == pytest.approx(result.mll, rel=1e-9)


def test_learned_noise_below_gpytorch_floor():
    """Nearly noiseless data: the learned noise variance goes far below GPyTorch's default floor 1e-4."""
    g = torch.Generator().manual_seed(1)
    x = 4.0 * torch.rand(60, 1, generator=g, dtype=DT) - 2.0
    y = torch.sin(2.0 * x) + 1e-4 * torch.randn(60, 1, generator=g, dtype=DT)
    model = fit_gp(x, y, learn_noise=True, restarts=2, progress=False)
    noise_var = model.hyperparameters.noise_std[0] ** 2
    assert noise_var < 1e-6
    assert float(model.model.likelihood.noise.detach()) == pytest.approx(
        noise_var + model.jitter[0], rel=1e-6
    )
    assert all(
        math.isfinite(v) for v in model.hyperparameters.signal_std + model.hyperparameters.lengthscales[0]
    )
    # a fixed noise of 1e-3 (variance 1e-6 < 1e-4) is honoured too
    fixed = fit_gp(x, y, noise_std=1e-3, restarts=1, progress=False)
    assert float(fixed.model.likelihood.noise.detach()) == pytest.approx(1e-6, rel=1e-6)


def test_given_hyperparameters_are_used_exactly(gp_data):
    x, y = gp_data
    hp = GPHyperparameters(signal_std=(1.234,), lengthscales=((0.77, 1.9),), noise_std=(0.0321,))
    model = fit_gp(x, y, hyperparameters=hp, progress=False)
    assert model.hyperparameters is hp
    assert model.fit_result.method == "fixed" and model.fit_result.restarts == ()
    assert torch.equal(model.posterior.lengthscales, hp.lengthscale_tensor())
    assert torch.equal(model.posterior.signal_variance, hp.signal_variance())
    assert torch.equal(model.posterior.noise_variance, hp.noise_variance())
    with pytest.raises(ValueError, match="D=2"):
        fit_gp(x, y, hyperparameters=GPHyperparameters((1.0,), ((1.0,),), (0.1,)), progress=False)


def test_duplicated_inputs_with_tiny_noise_use_a_recorded_jitter_or_fail_clearly():
    g = torch.Generator().manual_seed(2)
    base = torch.rand(40, 2, generator=g, dtype=DT)
    x = torch.cat([base, base, base + 1e-13])  # exact and near duplicates
    y = torch.sin(3 * x).sum(-1, keepdim=True)
    hp = GPHyperparameters(signal_std=(1e3,), lengthscales=((0.5, 0.5),), noise_std=(1e-5,))  # var 1e-10
    model = fit_gp(x, y, hyperparameters=hp, progress=False)
    assert model.jitter[0] > 0.0 and model.fit_result.jitter == model.jitter
    assert torch.isfinite(model.mean(base)).all() and torch.isfinite(model.variance(base)).all()
    with pytest.raises(CholeskyError, match="not positive definite"):
        fit_gp(x, y, hyperparameters=hp, jitter=(), progress=False)
    # fitting on such data succeeds with finite hyperparameters (jitter recorded where needed)
    fitted = fit_gp(x, y, learn_noise=True, restarts=1, progress=False, max_iter=50)
    values = fitted.hyperparameters.signal_std + fitted.hyperparameters.lengthscales[0]
    assert all(math.isfinite(v) and v > 0 for v in values + fitted.hyperparameters.noise_std)


def test_float32_input_is_converted_with_a_warning(gp_data):
    x, y = gp_data
    with pytest.warns(Float32InputWarning, match="float64"):
        model = fit_gp(x.float(), y.float(), hyperparameters=TRUE, progress=False)
    assert model.train_x.dtype == DT and model.posterior.alpha.dtype == DT
    assert model.mean(x[:3]).dtype == DT


def test_invalid_data_is_refused():
    with pytest.raises(ValueError, match="rows"):
        fit_gp(torch.rand(5, 2, dtype=DT), torch.rand(4, 1, dtype=DT), progress=False)
    with pytest.raises(ValueError, match="non-finite"):
        fit_gp(torch.full((5, 2), float("nan"), dtype=DT), torch.rand(5, 1, dtype=DT), progress=False)
    with pytest.raises(ValueError, match="restarts"):
        fit_gp(torch.rand(5, 2, dtype=DT), torch.rand(5, 1, dtype=DT), restarts=0, progress=False)


def test_signal_cap_keeps_the_maglev_f3_fit_out_of_the_flat_limit():
    """The maglev f_3 targets are nearly polynomial: uncapped, the likelihood pulls sigma_k and the
    lengthscales up together until float64 round-off in mu_3 is ~1e-2 (as large as the model error). The
    signal cap keeps sigma_k <= SIGNAL_STD_CAP max|y| and the round-off orders of magnitude below the error."""
    from isps_torch import maglev_system
    from isps_torch.data import collect_data
    from isps_torch.gp.fit import SIGNAL_STD_CAP

    system = maglev_system()
    sub = collect_data(system, samples=200, noise_std=0.01, generator=torch.Generator().manual_seed(1))[3]
    gp = fit_gp(sub.inputs, sub.targets, noise_std=0.01, restarts=2, max_iter=200, seed=5, progress=False)
    y_max = float(sub.targets.abs().max())
    assert gp.hyperparameters.signal_std[0] <= SIGNAL_STD_CAP * y_max * (1 + 1e-9)
    xs = system.sample_uniform(20000, generator=torch.Generator().manual_seed(7))
    xs[:, 2] = xs[:, 2].clamp_min(1e-3)
    err = float((gp.posterior.mean(system.nu(xs, 3)) - system.drift(3, xs)).abs().max())
    assert err < 0.05  # the model is as good as uncapped (max error ~2.4e-2 either way)
    assert float(gp.posterior.mean_roundoff().max()) < 1e-3 * err
