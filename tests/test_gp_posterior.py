"""The independent kind's exported posterior: eqs (mean_i)/(variance_i) beyond GPyTorch's
``max_cholesky_size``, derivatives at training inputs, ill-conditioned kernels (what both kinds share:
``tests/test_gp_contract.py``)."""

from __future__ import annotations

import pytest
import torch
from torch.func import hessian, jacrev, jvp, vmap

from isps_torch.gp import (
    NOISE_VARIANCE_FLOOR,
    DriftGP,
    ExactPosterior,
    GPHyperparameters,
    exact_gpytorch_settings,
    make_likelihood,
)

DT = torch.float64


def _data(num: int, dim: int, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = 4.0 * torch.rand(num, dim, generator=g, dtype=DT) - 2.0
    w = torch.randn(dim, n, generator=g, dtype=DT)
    y = torch.sin(x @ w) + 0.1 * torch.randn(num, n, generator=g, dtype=DT)
    return x, y


def _hp(dim: int, n: int) -> GPHyperparameters:
    # Moderately conditioned K + sigma^2 I (cond ~ N sigma_k^2 / rho_f^2 ~ 1e5): round-off ~1e-12.
    return GPHyperparameters(
        signal_std=tuple(1.0 + 0.5 * j for j in range(n)),
        lengthscales=tuple(tuple(0.7 + 0.2 * d + 0.1 * j for d in range(dim)) for j in range(n)),
        noise_std=(0.1,) * n,
    )


def _dense_reference(x_train, y_train, hp: GPHyperparameters, x):
    """(mean_i), (variance_i) from the dense formulas with torch.linalg (scaled differences, no GEMM
    trick)."""
    ls, sv, nv = hp.lengthscale_tensor(), hp.signal_variance(), hp.noise_variance()

    def k(a, b):
        d = (a[None, :, None, :] - b[None, None, :, :]) / ls[:, None, None, :]
        return sv[:, None, None] * torch.exp(-0.5 * (d * d).sum(-1))

    kxx = k(x_train, x_train) + nv[:, None, None] * torch.eye(x_train.shape[0], dtype=DT)
    kx = k(x, x_train)  # (n, M, N)
    # One unbatched LU solve per output: batched torch.linalg.solve with >1 thread trips an MKL DLASWP bug
    # (error messages and a hang) on this torch 2.13 CPU build.
    sol_y = torch.stack([torch.linalg.solve(kxx[j], y_train[:, j : j + 1]) for j in range(kxx.shape[0])])
    sol_k = torch.stack([torch.linalg.solve(kxx[j], kx[j].T) for j in range(kxx.shape[0])])  # (n, N, M)
    mean = (kx @ sol_y).squeeze(-1).T
    var = (sv[:, None] - (kx * sol_k.transpose(-1, -2)).sum(-1)).T
    return mean, var


def test_mean_and_variance_match_the_equations_and_gpytorch_beyond_max_cholesky_size():
    # N = 1000 > GPyTorch's default max_cholesky_size (800): the exact path must still be taken.
    x, y = _data(1000, 3, 2)
    hp = _hp(3, 2)
    model = DriftGP(x, y, hp)
    assert model.jitter == (0.0, 0.0)
    xt = 4.0 * torch.rand(300, 3, generator=torch.Generator().manual_seed(1), dtype=DT) - 2.0
    xt = torch.cat([xt, x[:5], x[5:10] + 1e-7])  # include training inputs and near points
    mean_ref, var_ref = _dense_reference(x, y, hp, xt)
    mean, var = model.mean(xt), model.variance(xt)
    torch.testing.assert_close(mean, mean_ref, rtol=0, atol=1e-10)
    torch.testing.assert_close(var, var_ref.clamp_min(0), rtol=0, atol=1e-10)
    torch.testing.assert_close(model.std(xt), var.sqrt())
    mean_g, var_g = model.predict_gpytorch(xt)
    torch.testing.assert_close(mean, mean_g, rtol=0, atol=1e-10)
    torch.testing.assert_close(var, var_g, rtol=0, atol=1e-10)


def _analytic_grad_hess(x_train, alpha, hp: GPHyperparameters, x):
    """Gradient (n, D) and Hessian (n, D, D) of mu_j(x) = sum_k alpha_jk k_j(x, X_k) for the SE kernel."""
    ls, sv = hp.lengthscale_tensor(), hp.signal_variance()
    diff = x[None, None, :] - x_train[None, :, :]  # (1, N, D)
    s = diff / ls[:, None, :] ** 2  # (n, N, D)
    kv = sv[:, None] * torch.exp(-0.5 * ((diff / ls[:, None, :]) ** 2).sum(-1))  # (n, N)
    w = alpha * kv  # (n, N)
    grad = -(w[..., None] * s).sum(1)
    hess = (w[..., None, None] * (s[..., :, None] * s[..., None, :])).sum(1) - torch.diag_embed(
        w.sum(1)[:, None] / ls**2
    )
    return grad, hess


@pytest.mark.parametrize("offset", [0.0, 1e-12, 1e-9, 1e-6, 1e-3])
def test_jacrev_and_hessian_match_the_analytic_se_formulas_at_and_near_training_inputs(offset):
    x, y = _data(200, 3, 2, seed=3)
    hp = _hp(3, 2)
    post = ExactPosterior.from_data(x, y, hp)
    direction = torch.tensor([0.6, -0.8, 0.0], dtype=DT)
    for k in (0, 17, 101):
        p = x[k] + offset * direction
        g_ref, h_ref = _analytic_grad_hess(x, post.alpha, hp, p)
        scale_g = float(g_ref.abs().max()) + 1.0
        scale_h = float(h_ref.abs().max()) + 1.0
        torch.testing.assert_close(jacrev(post.mean)(p), g_ref, rtol=0, atol=1e-10 * scale_g)
        torch.testing.assert_close(hessian(post.mean)(p), h_ref, rtol=0, atol=1e-9 * scale_h)
        # plain autograd agrees too (first and second order)
        q = p.clone().requires_grad_(True)
        (g0,) = torch.autograd.grad(post.mean(q)[0], q, create_graph=True)
        torch.testing.assert_close(g0, g_ref[0], rtol=0, atol=1e-10 * scale_g)
        h0 = torch.stack([torch.autograd.grad(g0[d], q, retain_graph=True)[0] for d in range(3)])
        torch.testing.assert_close(h0, h_ref[0], rtol=0, atol=1e-9 * scale_h)


def test_torch_func_transforms_compose_to_third_order():
    x, y = _data(60, 2, 1, seed=5)
    post = ExactPosterior.from_data(x, y, _hp(2, 1))
    pts = torch.rand(7, 2, dtype=DT)
    jac_b = vmap(jacrev(post.mean))(pts)  # (7, 1, 2)
    jac_l = torch.stack([jacrev(post.mean)(p) for p in pts])
    torch.testing.assert_close(jac_b, jac_l)
    v = torch.tensor([1.0, -2.0], dtype=DT)
    _, tangent = jvp(post.mean, (pts[0],), (v,))
    torch.testing.assert_close(tangent, jac_l[0] @ v)
    third = jacrev(jacrev(jacrev(post.mean)))(pts[0])
    assert third.shape == (1, 2, 2, 2) and torch.isfinite(third).all()
    # symmetric in its derivative indices
    torch.testing.assert_close(third, third.permute(0, 2, 1, 3))
    torch.testing.assert_close(third, third.permute(0, 1, 3, 2))
    # the variance transforms too
    assert vmap(jacrev(post.variance))(pts + 3.0).shape == (7, 1, 2)


def test_from_gpytorch_exports_the_trained_model():
    x, y = _data(80, 2, 2, seed=7)
    hp = _hp(2, 2)
    model = DriftGP(x, y, hp)
    post = ExactPosterior.from_gpytorch(model.model)
    xt = torch.rand(20, 2, dtype=DT)
    torch.testing.assert_close(post.mean(xt), model.mean(xt), rtol=0, atol=1e-10)
    torch.testing.assert_close(post.variance(xt), model.variance(xt), rtol=0, atol=1e-10)


def test_likelihood_noise_floor_is_below_gpytorch_default():
    lik = make_likelihood(2)
    assert lik.noise_covar.raw_noise_constraint.lower_bound.item() == pytest.approx(NOISE_VARIANCE_FLOOR)
    lik.noise = torch.tensor([[1e-8], [1e-9]], dtype=DT)
    torch.testing.assert_close(lik.noise.squeeze(-1), torch.tensor([1e-8, 1e-9], dtype=DT), rtol=1e-6, atol=0)
    # GPyTorch's own default would have floored this at 1e-4
    x, y = _data(30, 1, 1)
    model = DriftGP(x, y, GPHyperparameters((1.0,), ((0.5,),), (1e-4,)))
    assert float(model.model.likelihood.noise.detach()) == pytest.approx(1e-8, rel=1e-6)


def test_exact_settings_disable_cg():
    import gpytorch

    with exact_gpytorch_settings():
        assert gpytorch.settings.max_cholesky_size.value() >= 10**9
        assert gpytorch.settings.fast_computations.solves.off()
        assert gpytorch.settings.fast_computations.log_prob.off()
        assert not gpytorch.settings.fast_pred_var.on()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_posterior_on_cuda_matches_cpu():
    x, y = _data(500, 3, 2)
    post = ExactPosterior.from_data(x, y, _hp(3, 2))
    xt = torch.rand(100, 3, dtype=DT)
    mean_cpu, var_cpu = post.mean(xt), post.variance(xt)
    post.to("cuda")
    assert post.alpha.is_cuda and post.cholesky.is_cuda and post.center.is_cuda
    xc = xt.cuda()
    torch.testing.assert_close(post.mean(xc).cpu(), mean_cpu, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.variance(xc).cpu(), var_cpu, rtol=0, atol=1e-10)
    assert jacrev(post.mean)(xc[0]).is_cuda


def test_training_kernel_from_differences_matches_gemm_form_and_is_symmetric():
    from isps_torch.gp.linalg import se_kernel, se_kernel_train

    x, _ = _data(57, 3, 2)
    hp = _hp(3, 2)
    ls, sv = hp.lengthscale_tensor(dtype=DT), hp.signal_variance(dtype=DT)
    k = se_kernel_train(x, ls, sv)
    assert torch.equal(k, k.transpose(-1, -2))
    assert torch.allclose(k, se_kernel(x, x, ls, sv, x.mean(0)), rtol=1e-12, atol=1e-14)
    # row blocks of any size give the same matrix, bit for bit
    assert torch.equal(se_kernel_train(x, ls, sv, max_elements=7), k)


def test_refined_alpha_is_closer_to_extended_precision_on_an_ill_conditioned_kernel():
    """With the paper's manipulator kernel (lengthscales 190 and 356 on velocities in [-0.1, 0.1]:
    cond(K + rho_f^2 I) ~ 1e10) a plain float64 Cholesky solve is ~1e-7 off in the mean; the exported
    posterior (difference-form K, refined alpha) must be closer to an 80-bit reference than that plain solve,
    and its residual no larger."""
    import numpy as np

    if np.finfo(np.longdouble).eps > 1e-18:
        pytest.skip("numpy's longdouble is not extended precision on this platform")
    from isps_torch.gp import PAPER_HYPERPARAMETERS
    from isps_torch.gp._reference import longdouble_cholesky_solve, longdouble_kernel
    from isps_torch.gp.linalg import se_kernel

    hp = PAPER_HYPERPARAMETERS["manipulator_f2"]
    g = torch.Generator().manual_seed(3)
    lo = torch.tensor([-3.0, -3.0, -0.1, -0.1], dtype=DT)
    x = lo + 2.0 * lo.abs() * torch.rand(300, 4, generator=g, dtype=DT)
    y = torch.stack([50.0 * torch.sin(x[:, 0]) * torch.cos(x[:, 1]), 20.0 * torch.cos(x[:, 0] + x[:, 1])], -1)
    y = y + 0.01 * torch.randn(300, 2, generator=g, dtype=DT)
    post = ExactPosterior.from_data(x, y, hp)
    q = lo + 2.0 * lo.abs() * torch.rand(200, 4, generator=g, dtype=DT)
    ls, sv, nv = post.lengthscales, post.signal_variance, post.noise_variance
    eye = torch.eye(300, dtype=DT)
    plain_k = se_kernel(x, x, ls, sv, x.mean(0)) + nv[:, None, None] * eye
    plain_alpha = torch.cholesky_solve(y.T.unsqueeze(-1), torch.linalg.cholesky(plain_k)).squeeze(-1)
    X = x.numpy()
    for j in range(2):
        ell = ls[j].numpy()
        a = longdouble_kernel(X, X, ell, float(sv[j])) + np.longdouble(float(nv[j])) * np.eye(
            300, dtype=np.longdouble
        )
        kq = longdouble_kernel(q.numpy(), X, ell, float(sv[j]))
        exact = kq @ longdouble_cholesky_solve(a, y[:, j].numpy())
        ld = np.longdouble
        scale = float(np.abs(exact).max())
        ours = float(np.abs(post.mean(q)[:, j].numpy() - exact).max()) / scale
        plain = float(np.abs(kq @ plain_alpha[j].numpy().astype(ld) - exact).max()) / scale
        assert ours <= plain, (j, ours, plain)
        assert ours < 1e-7, (j, ours)
        res_ours = float(np.abs(a @ post.alpha[j].numpy().astype(ld) - y[:, j].numpy()).max())
        res_plain = float(np.abs(a @ plain_alpha[j].numpy().astype(ld) - y[:, j].numpy()).max())
        assert res_ours <= res_plain, (j, res_ours, res_plain)


def test_mean_roundoff_is_eps_sigma2_alpha1_and_sizes_the_real_round_off():
    """``mean_roundoff`` is ``eps sigma_k^2 ||alpha||_1``; it is tiny for a well-conditioned kernel, large
    for the paper's manipulator kernel, and bounds (within 10x) how far two float64 evaluations of the same
    sum, in different orders, land apart."""
    from isps_torch.gp import PAPER_HYPERPARAMETERS

    x, y = _data(80, 3, 2)
    well = ExactPosterior.from_data(x, y, _hp(3, 2))
    eps = torch.finfo(DT).eps
    assert torch.equal(well.mean_roundoff(), eps * well.signal_variance * well.alpha.abs().sum(-1))
    assert float(well.mean_roundoff().max()) < 1e-11

    g = torch.Generator().manual_seed(5)
    lo = torch.tensor([-3.0, -3.0, -0.1, -0.1], dtype=DT)
    x4 = lo + 2.0 * lo.abs() * torch.rand(300, 4, generator=g, dtype=DT)
    y4 = torch.stack([torch.sin(x4[:, 0]), torch.cos(x4[:, 1])], -1) * 30.0
    ill = ExactPosterior.from_data(x4, y4, PAPER_HYPERPARAMETERS["manipulator_f2"])
    r = ill.mean_roundoff()
    assert float(r.min()) > 1e3 * float(well.mean_roundoff().max())
    q = lo + 2.0 * lo.abs() * torch.rand(500, 4, generator=g, dtype=DT)
    k = ill.cross_covariance(q)  # (n, M, N)
    fwd = (k * ill.alpha[:, None, :]).sum(-1)
    rev = (k.flip(-1) * ill.alpha.flip(-1)[:, None, :]).sum(-1)
    spread = (ill.mean(q).T - fwd).abs().amax(-1).maximum((fwd - rev).abs().amax(-1))
    assert bool((spread <= 10.0 * r).all()), (spread, r)
