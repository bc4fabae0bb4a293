"""The multitask (ICM) exact GP (``isps_torch.gp.multitask``): closed forms first.

* posterior mean, marginal variance and the ``n x n`` covariance against the dense Kronecker closed form
  ``mu = (B ⊗ k(x, X)) (B ⊗ K + Sigma)^{-1} y`` and against GPyTorch's ``MultitaskMultivariateNormal``;
* ``B`` diagonal: the independent posterior exactly;
* files of the other kind; fitting (noise setting, correlation learned, rank, errors); ``n = 1`` says so;
  ``rho_bar`` and the controller's Taylor path take the multitask posterior.

What both kinds share (mean and variance against the closed form and GPyTorch, jets, gradcheck, batch
invariance, save/load, fit restarts and rollback) is tested once for both in ``tests/test_gp_contract.py``.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from conftest import assert_allclose

from isps_torch import BacksteppingController
from isps_torch.bounds import max_posterior_std
from isps_torch.gp import DriftGP, ExactPosterior, GPFileError, GPHyperparameters, fit_gp
from isps_torch.gp.multitask import (
    MultitaskDriftGP,
    MultitaskHyperparameters,
    MultitaskPosterior,
    MultitaskWarning,
    fit_drift_gp,
    fit_multitask_gp,
    load_drift_gp,
    multitask_log_marginal_likelihood,
    validate_task_rank,
)
from isps_torch.systems.base import StrictFeedbackSystem

DT = torch.float64


def _data(num: int = 40, dim: int = 2, seed: int = 0, noise: float = 0.05):
    g = torch.Generator().manual_seed(seed)
    x = 2.0 * torch.rand(num, dim, generator=g, dtype=DT) - 1.0
    base = torch.sin(2.0 * x[:, 0]) + 0.5 * x[:, -1]
    f = torch.stack([base, 0.8 * base - 0.3 * x[:, 0] ** 2, -base + 0.2 * x[:, -1]], -1)
    return x, f + noise * torch.randn(f.shape, generator=g, dtype=DT), f


def _hp(n: int = 3, dim: int = 2) -> MultitaskHyperparameters:
    b = torch.tensor([[1.0, 0.7, -0.5], [0.7, 0.8, -0.3], [-0.5, -0.3, 1.2]], dtype=DT)[:n, :n]
    ls = (0.7, 1.1, 0.9)[:dim]
    return MultitaskHyperparameters(b, ls, (0.05, 0.08, 0.1)[:n])


def _dense(x, y, hp: MultitaskHyperparameters, q):
    """The closed form with the Kronecker products built densely (task-major), via a dense LU solve."""
    ls, b, nv = hp.lengthscale_tensor(), hp.task_covariance_tensor(), hp.noise_variance()
    n, num, m = b.shape[0], x.shape[0], q.shape[0]

    def k(a, c):
        d = (a[:, None, :] - c[None]) / ls
        return torch.exp(-0.5 * (d * d).sum(-1))

    a = torch.kron(b, k(x, x)) + torch.diag(nv.repeat_interleave(num))
    ks = torch.kron(b, k(q, x))  # row j*M + m
    mean = (ks @ torch.linalg.solve(a, y.T.reshape(-1))).reshape(n, m).T
    cov = torch.kron(b, k(q, q)) - ks @ torch.linalg.solve(a, ks.T)
    c4 = cov.reshape(n, m, n, m)
    blocks = torch.stack([c4[:, i, :, i] for i in range(m)])
    return mean, blocks.diagonal(dim1=-2, dim2=-1), blocks


def _queries(dim: int, x: torch.Tensor) -> torch.Tensor:
    g = torch.Generator().manual_seed(7)
    q = 2.4 * torch.rand(25, dim, generator=g, dtype=DT) - 1.2
    return torch.cat([q, x[:3], x[3:5] + 1e-7])


# ---------------------------------------------------------------------------------------------- closed forms
@pytest.mark.parametrize("n", [2, 3])
def test_posterior_covariance_equals_the_dense_kronecker_closed_form(n):
    """The ``n x n`` covariance (the mean and the variance of both kinds: ``tests/test_gp_contract.py``)."""
    x, y, _ = _data()
    y = y[:, :n]
    hp = _hp(n)
    post = MultitaskPosterior.from_data(x, y, hp)
    q = _queries(2, x)
    mean, var, cov = _dense(x, y, hp, q)
    assert_allclose(post.mean(q), mean, atol=1e-10, msg="mean")
    assert_allclose(post.covariance(q), cov, atol=1e-10, msg="covariance")
    assert_allclose(
        post.covariance(q).diagonal(dim1=-2, dim2=-1), post.variance(q), atol=1e-14, msg="diagonal"
    )
    assert post.covariance(q[:24].reshape(4, 6, 2)).shape == (4, 6, n, n)


def test_files_of_the_other_kind(tmp_path):
    """``DriftGP.load`` and ``load_drift_gp`` load either kind (the file's tag decides, through ``GP_KINDS``);
    ``MultitaskDriftGP.load`` refuses an independent model's file."""
    x, y, _ = _data(num=20)
    mt = MultitaskDriftGP(x, y, _hp(3)).save(tmp_path / "mt.pt")
    ind = DriftGP(x, y, GPHyperparameters((1.0,) * 3, ((0.5, 0.5),) * 3, (0.05,) * 3)).save(tmp_path / "i.pt")
    assert isinstance(DriftGP.load(mt), MultitaskDriftGP) and isinstance(load_drift_gp(mt), MultitaskDriftGP)
    assert type(load_drift_gp(ind)) is DriftGP
    with pytest.raises(GPFileError, match="not a MultitaskDriftGP"):
        MultitaskDriftGP.load(ind)


def test_posterior_equals_gpytorch_multitask_multivariate_normal():
    x, y, _ = _data(num=50)
    hp = _hp(3)
    model = MultitaskDriftGP(x, y, hp)
    q = _queries(2, x)
    g_mean, g_var, g_cov = model.model.predict(q)
    assert_allclose(model.mean(q), g_mean, atol=1e-10, msg="mean vs GPyTorch")
    assert_allclose(model.variance(q), g_var.clamp_min(0), atol=1e-10, msg="variance vs GPyTorch")
    assert_allclose(model.posterior.covariance(q), g_cov, atol=1e-10, msg="covariance vs GPyTorch")
    mean2, var2 = model.predict_gpytorch(q)
    assert torch.equal(mean2, g_mean) and torch.equal(var2, g_var)
    # the GPyTorch model carries exactly B and the per-output noise, no global noise
    lik = model.model.likelihood
    assert not lik.has_global_noise and lik.has_task_noise and lik.rank == 0
    assert_allclose(lik.task_noises, hp.noise_variance(), rtol=1e-5, msg="task noises")
    assert_allclose(
        model.model.covar_module.task_covar_module.covar_matrix.to_dense(),
        hp.task_covariance_tensor(),
        atol=1e-12,
        msg="B",
    )
    # and GPyTorch's marginal log likelihood is the joint MLL we maximise
    model.model.train()
    mll = gpytorch_mll(model)
    assert math.isclose(mll, multitask_log_marginal_likelihood(x, y, hp), rel_tol=1e-8)


def gpytorch_mll(model: MultitaskDriftGP) -> float:
    import gpytorch

    from isps_torch.gp import exact_gpytorch_settings

    m = model.model
    with torch.no_grad(), exact_gpytorch_settings():
        out = m(*m.train_inputs)
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(m.likelihood, m)(out, m.train_targets)
    m.eval()
    return float(mll) * m.train_targets.numel()


def test_diagonal_task_covariance_is_the_independent_posterior():
    x, y, _ = _data(num=60)
    ind = GPHyperparameters((1.3, 0.7, 2.0), ((0.6, 0.9),) * 3, (0.05, 0.02, 0.1))
    mt = MultitaskHyperparameters.from_independent(ind)
    assert mt.task_covariance[0][1] == 0.0 and mt.signal_std == pytest.approx(ind.signal_std)
    post = MultitaskPosterior.from_data(x, y, mt)
    ref = ExactPosterior.from_data(x, y, ind)
    q = _queries(2, x)
    assert_allclose(post.mean(q), ref.mean(q), atol=1e-10, msg="mean")
    assert_allclose(post.variance(q), ref.variance(q), atol=1e-10, msg="variance")
    v = torch.randn(q.shape, dtype=DT)
    for a, b in zip(post.mean_jet([q, v, v]), ref.mean_jet([q, v, v]), strict=True):
        assert_allclose(a, b, atol=1e-9, msg="jets")
    assert_allclose(post.covariance(q).diagonal(dim1=-2, dim2=-1), ref.variance(q), atol=1e-10, msg="diag")
    off = post.covariance(q)[:, 0, 1]
    assert_allclose(off, torch.zeros_like(off), atol=1e-10, msg="uncorrelated outputs")
    # the MLL separates over the outputs
    from isps_torch.gp import log_marginal_likelihood

    assert math.isclose(
        multitask_log_marginal_likelihood(x, y, mt), sum(log_marginal_likelihood(x, y, ind)), rel_tol=1e-10
    )


# ---------------------------------------------------------------------------------------------- derivatives
# ---------------------------------------------------------------------------------------------- persistence
# ---------------------------------------------------------------------------------------------- fitting
def test_fit_respects_the_noise_setting_and_learns_the_correlation():
    x, y, f = _data(num=60, noise=0.02)
    y = y[:, :2]
    model = fit_multitask_gp(x, y, noise_std=0.02, restarts=2, max_iter=80, progress=False, seed=1)
    hp = model.hyperparameters
    assert hp.noise_std == (0.02, 0.02) and hp.task_rank == 2
    assert model.fit_result.method == "lbfgsb" and model.fit_result.best_restart[0] in (0, 1)
    assert all(r.output == -1 for r in model.fit_result.restarts)
    # the two outputs share most of their signal: the fitted prior correlation says so
    assert float(hp.task_correlation()[0, 1]) > 0.8
    # the signal cap of the independent fit holds per output
    assert all(s <= 10 * float(y[:, j].abs().max()) * (1 + 1e-9) for j, s in enumerate(hp.signal_std))
    assert math.isclose(model.fit_result.mll, multitask_log_marginal_likelihood(x, y, hp), rel_tol=1e-12)
    # the model is good: error well below the data's scale
    assert float((model.mean(x) - f[:, :2]).abs().max()) < 0.1
    learned = fit_multitask_gp(x, y, learn_noise=True, restarts=1, max_iter=80, progress=False)
    assert learned.fit_result.learn_noise and len(set(learned.hyperparameters.noise_std)) == 2
    assert all(1e-5 <= s < 0.5 for s in learned.hyperparameters.noise_std)


def test_low_rank_fit_and_task_rank_validation():
    x, y, _ = _data(num=40)
    model = fit_multitask_gp(x, y, task_rank=1, noise_std=0.05, restarts=1, max_iter=40, progress=False)
    assert model.hyperparameters.task_rank == 1 and model.fit_result.task_rank == 1
    for bad in (0, 4, 1.5, True):
        with pytest.raises(ValueError, match="gp.task_rank"):
            fit_multitask_gp(x, y, task_rank=bad, progress=False)
    assert validate_task_rank(None, 3) == 3
    with pytest.raises(ValueError, match="gp.kind"):
        fit_drift_gp(x, y, kind="correlated")
    with pytest.raises(ValueError, match="task_rank"):
        fit_drift_gp(x, y, kind="independent", task_rank=1)


def test_fixed_hyperparameters_and_dispatch():
    x, y, _ = _data(num=30)
    hp = _hp(3)
    model = fit_drift_gp(x, y, kind="multitask", hyperparameters=hp, progress=False)
    assert isinstance(model, MultitaskDriftGP) and model.fit_result.method == "fixed"
    assert model.hyperparameters == hp
    ind = GPHyperparameters((1.0, 1.0, 1.0), ((0.5, 0.5),) * 3, (0.05,) * 3)
    as_mt = fit_drift_gp(x, y, kind="multitask", hyperparameters=ind, progress=False)
    q = _queries(2, x)
    assert_allclose(as_mt.mean(q), DriftGP(x, y, ind).mean(q), atol=1e-10, msg="diagonal B from independent")
    with pytest.raises(ValueError, match="shares one kernel"):
        fit_drift_gp(
            x,
            y,
            kind="multitask",
            hyperparameters=GPHyperparameters((1.0,) * 3, ((0.5, 0.5), (1, 1), (2, 2)), (0.1,) * 3),
        )


def test_one_output_says_so_and_is_the_independent_model():
    x, y, _ = _data(num=30)
    y1 = y[:, :1]
    with pytest.warns(MultitaskWarning, match="n = 1"):
        model = fit_multitask_gp(x, y1, noise_std=0.05, restarts=1, max_iter=20, progress=False)
    ref = fit_gp(x, y1, noise_std=0.05, restarts=1, max_iter=20, progress=False)
    assert isinstance(model, DriftGP) and model.hyperparameters == ref.hyperparameters
    with pytest.warns(MultitaskWarning, match="n = 1"):
        fit_drift_gp(x, y1, kind="multitask", hyperparameters=ref.hyperparameters, progress=False)


def test_hyperparameter_validation():
    with pytest.raises(ValueError, match="symmetric"):
        MultitaskHyperparameters(((1.0, 0.5), (0.4, 1.0)), (1.0,), (0.1, 0.1))
    with pytest.raises(ValueError, match="semi-definite"):
        MultitaskHyperparameters(((1.0, 2.0), (2.0, 1.0)), (1.0,), (0.1, 0.1))
    with pytest.raises(ValueError, match="positive diagonal"):
        MultitaskHyperparameters(((0.0, 0.0), (0.0, 1.0)), (1.0,), (0.1, 0.1))
    with pytest.raises(ValueError, match="noise_std"):
        MultitaskHyperparameters(((1.0, 0.0), (0.0, 1.0)), (1.0,), (0.1, 0.1, 0.1))
    hp = _hp(3)
    assert MultitaskHyperparameters.from_dict(hp.to_dict()) == hp
    # a singular B (perfectly correlated outputs) is a valid ICM prior: the noise keeps A positive definite
    x, y, _ = _data(num=20)
    sing = MultitaskHyperparameters(((1.0, 1.0), (1.0, 1.0)), (0.7, 0.7), (0.05, 0.05))
    m = MultitaskDriftGP(x, y[:, :2], sing)
    q = _queries(2, x)
    mean, var, _ = _dense(x, y[:, :2], sing, q)
    assert_allclose(m.mean(q), mean, atol=1e-9, msg="singular B mean")
    g_mean, g_var, _ = m.model.predict(q)
    assert_allclose(g_mean, mean, atol=1e-8, msg="singular B GPyTorch")


# ---------------------------------------------------------------------------------------------- consumers
def test_rho_bar_and_the_controller_take_the_multitask_posterior():
    # a 2-output chain (h = 2, n = 2) whose f_2 is learned by the multitask GP
    def f2(nu):
        s = torch.sin(nu[..., 0]) + 0.3 * nu[..., 3]
        return torch.stack([s - 0.2 * nu[..., 1], 0.7 * s + 0.1 * nu[..., 2] ** 2], -1)

    system = StrictFeedbackSystem(
        n=2,
        couplings=[1.0],
        input_gain=1.0,
        drifts=[lambda nu: torch.zeros_like(nu), f2],
        unknown=[False, True],
        lower=[-1.0] * 4,
        upper=[1.0] * 4,
        name="coupled",
    )
    g = torch.Generator().manual_seed(0)
    x = 2 * torch.rand(60, 4, generator=g, dtype=DT) - 1
    y = f2(x) + 0.01 * torch.randn(60, 2, generator=g, dtype=DT)
    hp = MultitaskHyperparameters(((1.0, 0.7), (0.7, 0.6)), (1.0, 1.5, 2.0, 2.0), (0.01, 0.01))
    post = MultitaskDriftGP(x, y, hp).posterior
    lo, hi = system.subsystem_box(2)
    rb = max_posterior_std(post, lo, hi, starts=256, ascent_steps=10, seed=0)
    sample = post.std(lo + (hi - lo) * torch.rand(2000, 4, generator=g, dtype=DT)).amax(0)
    assert all(r >= float(s) * (1 - 1e-9) for r, s in zip(rb.rho_bar, sample, strict=True))
    models = [system.drifts[0], post]
    xs = 2 * torch.rand(16, 4, generator=g, dtype=DT) - 1
    v = torch.tensor([0.3, -0.2], dtype=DT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        taylor = BacksteppingController(system, models, [2.0, 3.0], derivatives="taylor")
        forward = BacksteppingController(system, models, [2.0, 3.0], derivatives="forward")
        assert taylor._mode_for(xs) == "taylor"
        scale = float(post.mean_model.alpha.abs().sum())
        assert_allclose(taylor(xs, v), forward(xs, v), atol=1e-11 * scale, msg="u taylor vs jvp")


def test_equal_noise_same_inputs_is_independent_gps_on_the_rotated_outputs():
    """With every output observed at the same inputs and the same noise ``sigma^2``, ``B = Q Lambda Q^T``
    decouples the ICM posterior: ``mu = Q mu_z``, ``Sigma(x) = Q diag(rho_z^2) Q^T`` with ``z = Q^T y``
    independent GPs of the shared kernel and signal variances ``lambda_k`` (Bonilla, Chai & Williams, NIPS
    2007: noise-free observations on a block design cancel the inter-task transfer). This is why the case studies, whose data hold
    every output at every input with one small ``rho_f``, gain only through the shared hyperparameters."""
    x, y, _ = _data(num=50)
    b = _hp(3).task_covariance_tensor()
    hp = MultitaskHyperparameters(b, (0.7, 1.1), (0.05,) * 3)
    lam, q = torch.linalg.eigh(b)
    rot = ExactPosterior.from_data(
        x, y @ q, GPHyperparameters(lam.sqrt().tolist(), ((0.7, 1.1),) * 3, (0.05,) * 3)
    )
    post = MultitaskPosterior.from_data(x, y, hp)
    p = _queries(2, x)
    assert_allclose(post.mean(p), rot.mean(p) @ q.T, atol=1e-10, msg="mean")
    cov = q @ torch.diag_embed(rot.variance(p)) @ q.T
    assert_allclose(post.covariance(p), cov, atol=1e-10, msg="covariance")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_multitask_posterior_and_fit_on_cuda_match_cpu():
    x, y, _ = _data(num=80)
    model = MultitaskDriftGP(x, y, _hp(3))
    q = _queries(2, x)
    ref = (model.mean(q), model.variance(q), model.mean_jet([q, q])[1])
    model.to("cuda")
    qc = q.to("cuda")
    got = (model.mean(qc), model.variance(qc), model.mean_jet([qc, qc])[1])
    for a, b in zip(got, ref, strict=True):
        assert a.device.type == "cuda"
        assert_allclose(a.cpu(), b, atol=1e-10, msg="cuda vs cpu")
    fitted = fit_multitask_gp(x.cuda(), y.cuda(), noise_std=0.05, restarts=1, max_iter=10, progress=False)
    assert fitted.posterior.joint_cholesky.device.type == "cuda"
