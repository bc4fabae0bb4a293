"""One contract for every GP kind (GPyTorch's ``BaseKernelTestCase`` habit): the interface's tests, written once.

:class:`BaseGPKindTestCase` holds the tests; each kind of :data:`isps_torch.gp.GP_KINDS` runs them through one
subclass that gives its data sizes, hyperparameters and closed-form posterior:

* the posterior mean and variance are the closed forms (mean_i)/(variance_i) computed densely, and GPyTorch's
  own predictive mean and variance agree with the exported ones to ``~1e-10``;
* batched equals looped and flattened, bit for bit for the mean (its GEMMs are fixed-shape tiles); the fast and
  the differentiable paths of the mean agree; ``mean_jet`` equals nested ``torch.func.jvp``; gradcheck;
* save/load: the file holds plain tensors only, every buffer comes back bit-identical and so do the
  predictions (in this process and in a new one); altered, foreign and unsafe files are refused;
* fitting: restarts are recorded and the best kept, fixed hyperparameters are used exactly, an optimizer that
  fails every restart builds no model (rollback), a non-finite end point is a failed restart, not a model.
"""

from __future__ import annotations

import math
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import assert_allclose
from torch.func import jacrev, jvp, vmap

import isps_torch.gp.optimize as optimize_module
from isps_torch.gp import (
    GP_KINDS,
    RELATIVE_JITTERS,
    DriftGP,
    Float32InputWarning,
    GPFileError,
    GPHyperparameters,
    ModelFittingError,
    MultitaskDriftGP,
    MultitaskHyperparameters,
    RestartStatus,
    fit_drift_gp,
    load_drift_gp,
)

DT = torch.float64


def _data(num: int, dim: int, n: int, seed: int = 0, noise: float = 0.05):
    """Inputs in ``[-1, 1]^dim`` and ``n <= 3`` correlated outputs with noise."""
    g = torch.Generator().manual_seed(seed)
    x = 2.0 * torch.rand(num, dim, generator=g, dtype=DT) - 1.0
    base = torch.sin(2.0 * x[:, 0]) + 0.5 * x[:, -1]
    f = torch.stack([base, 0.8 * base - 0.3 * x[:, 0] ** 2, -base + 0.2 * x[:, -1]], -1)[:, :n]
    return x, f + noise * torch.randn(f.shape, generator=g, dtype=DT)


def _queries(x: torch.Tensor, count: int = 25) -> torch.Tensor:
    """Points in and around the data's box, training inputs and points within 1e-7 of them."""
    g = torch.Generator().manual_seed(7)
    q = 2.4 * torch.rand(count, x.shape[1], generator=g, dtype=DT) - 1.2
    return torch.cat([q, x[:3], x[3:5] + 1e-7])


def _dense_independent(x, y, hp: GPHyperparameters, q):
    """(mean_i), (variance_i) of ``n`` independent GPs from the dense formulas (difference form, LU solves)."""
    ls, sv, nv = hp.lengthscale_tensor(), hp.signal_variance(), hp.noise_variance()

    def k(a, b):
        d = (a[None, :, None, :] - b[None, None, :, :]) / ls[:, None, None, :]
        return sv[:, None, None] * torch.exp(-0.5 * (d * d).sum(-1))

    kxx = k(x, x) + nv[:, None, None] * torch.eye(x.shape[0], dtype=DT)
    kq = k(q, x)  # (n, M, N)
    # one unbatched solve per output (batched torch.linalg.solve with >1 thread trips an MKL bug here)
    sol_y = torch.stack([torch.linalg.solve(kxx[j], y[:, j : j + 1]) for j in range(kxx.shape[0])])
    sol_k = torch.stack([torch.linalg.solve(kxx[j], kq[j].T) for j in range(kxx.shape[0])])
    mean = (kq @ sol_y).squeeze(-1).T
    var = (sv[:, None] - (kq * sol_k.transpose(-1, -2)).sum(-1)).T
    return mean, var


def _dense_multitask(x, y, hp: MultitaskHyperparameters, q):
    """The ICM posterior with the Kronecker products built densely (task-major), via a dense LU solve."""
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
    var = torch.stack([c4[:, i, :, i] for i in range(m)]).diagonal(dim1=-2, dim2=-1)
    return mean, var


def _tamper(path: Path, edit) -> Path:
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)
    return path


class _Malicious:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


class BaseGPKindTestCase:
    """The tests every GP kind passes. A subclass sets :attr:`kind`, :attr:`num_outputs`, :attr:`input_dim`
    and implements :meth:`hyperparameters`, :meth:`closed_form` and :meth:`tamper_hyperparameters`."""

    kind: type
    num_outputs: int
    input_dim: int = 2
    num_train: int = 40
    #: the name of the posterior's Cholesky buffer (scaled by 1/2 to make variances negative)
    cholesky_buffer: str

    @classmethod
    def hyperparameters(cls):
        raise NotImplementedError

    def closed_form(self, x, y, hp, q):
        """``(mean, variance)`` ``(M, n)`` each, computed densely and directly."""
        raise NotImplementedError

    def tamper_hyperparameters(self, payload) -> None:
        """Change the stored hyperparameters so that they no longer match the posterior buffers."""
        raise NotImplementedError

    # ------------------------------------------------------------------ fixtures
    @pytest.fixture(scope="class")
    @classmethod
    def data(cls):
        return _data(cls.num_train, cls.input_dim, cls.num_outputs)

    @pytest.fixture(scope="class")
    @classmethod
    def model(cls, data):
        return cls.kind(*data, cls.hyperparameters())

    @pytest.fixture(scope="class")
    @classmethod
    def fitted(cls, data):
        return fit_drift_gp(
            *data, kind=cls.kind.kind, noise_std=0.05, restarts=2, max_iter=15, progress=False
        )

    # ------------------------------------------------------------------ the registry
    def test_the_kind_is_registered_under_its_name(self, data):
        assert GP_KINDS[self.kind.kind] is self.kind
        fixed = fit_drift_gp(
            *data, kind=self.kind.kind, hyperparameters=self.hyperparameters(), progress=False
        )
        assert type(fixed) is self.kind and fixed.fit_result.method == "fixed"

    # ------------------------------------------------------------------ the posterior
    def test_posterior_is_the_closed_form(self, model, data):
        x, y = data
        q = _queries(x)
        mean, var = self.closed_form(x, y, self.hyperparameters(), q)
        assert model.jitter == (0.0,) * self.num_outputs
        assert_allclose(model.mean(q), mean, atol=1e-10, msg="mean")
        assert_allclose(model.variance(q), var.clamp_min(0), atol=1e-10, msg="variance")
        assert_allclose(model.std(q), model.variance(q).sqrt(), msg="std")
        assert torch.equal(model(q), model.mean(q)) and torch.equal(model.posterior(q), model.mean(q))

    def test_export_agrees_with_gpytorch(self, model, fitted, data):
        q = _queries(data[0])
        for m in (model, fitted):
            g_mean, g_var = m.predict_gpytorch(q)
            assert_allclose(m.mean(q), g_mean, atol=1e-10, msg="mean vs GPyTorch")
            assert_allclose(m.variance(q), g_var.clamp_min(0), atol=1e-10, msg="variance vs GPyTorch")

    def test_batched_equals_looped_and_flattened(self, model, data):
        post, d, n = model.posterior, self.input_dim, self.num_outputs
        qb = _queries(data[0])[:24].reshape(4, 6, d)
        flat = qb.reshape(24, d)
        assert post.mean(qb).shape == post.variance(qb).shape == (4, 6, n)
        # the mean's products are fixed-shape tiles: a row's value does not depend on its batch
        assert torch.equal(post.mean(qb).reshape(24, n), post.mean(flat))
        assert torch.equal(torch.cat([post.mean(p[None]) for p in flat]), post.mean(flat))
        looped = torch.cat([post.variance(p[None]) for p in flat])
        assert_allclose(looped, post.variance(flat), atol=1e-13, msg="variance looped")
        with pytest.raises(ValueError, match=rf"\(\.\.\., {d}\)"):
            post.mean(torch.rand(4, d + 1, dtype=DT))

    def test_fast_and_differentiable_mean_paths_agree(self, model, data):
        q = _queries(data[0], count=300)
        fast = model.mean(q)
        slow = model.mean(q.clone().requires_grad_(True)).detach()
        assert_allclose(slow, fast, atol=1e-12, rtol=1e-12, msg="fast vs differentiable")

    def test_mean_jet_equals_nested_jvp_to_order_3(self, model, data):
        post = model.posterior
        g = torch.Generator().manual_seed(3)
        p = torch.cat([2 * torch.rand(5, self.input_dim, generator=g, dtype=DT) - 1, data[0][:2]])
        d1, d2, d3 = (torch.randn(p.shape, generator=g, dtype=DT) for _ in range(3))

        def along(t):  # the curve nu(t) = p + t d1 + t^2/2 d2 + t^3/6 d3
            return post.mean(p + t * d1 + t**2 / 2 * d2 + t**3 / 6 * d3)

        t0, one = torch.zeros((), dtype=DT), torch.ones((), dtype=DT)
        refs, f = [along(t0)], along
        for _ in range(3):
            f = (lambda h: lambda t: jvp(h, (t,), (one,))[1])(f)
            refs.append(f(t0))
        jets = model.mean_jet([p, d1, d2, d3])
        for a, (got, ref) in enumerate(zip(jets, refs, strict=True)):
            assert_allclose(got, ref, atol=1e-9 * 10**a, rtol=1e-10, msg=f"order {a}")
        partial = model.mean_jet_partial([p, d1, d2])
        assert_allclose(partial.complete(d3), jets[3], atol=1e-12, rtol=1e-12, msg="partial jet")

    def test_autograd_and_torch_func_through_the_posterior(self, model, data):
        post = model.posterior
        pts = torch.cat([data[0][:2], 0.5 * torch.randn(3, self.input_dim, dtype=DT)]).requires_grad_(True)
        assert torch.autograd.gradcheck(post.mean, (pts,))
        assert torch.autograd.gradgradcheck(post.mean, (pts,))
        far = (torch.rand(3, self.input_dim, dtype=DT) + 2.0).requires_grad_(True)  # away from the clamp
        assert torch.autograd.gradcheck(post.variance, (far,))
        jac = vmap(jacrev(post.mean))(pts.detach())
        assert jac.shape == (5, self.num_outputs, self.input_dim)
        assert_allclose(jac[0], jacrev(post.mean)(pts.detach()[0]), msg="vmap(jacrev)")

    def test_negative_variance_is_clamped_and_counted(self, data):
        post = self.kind(*data, self.hyperparameters()).posterior
        getattr(post, self.cholesky_buffer).mul_(0.5)  # quadruples the subtracted term: negative near data
        post.reset_negative_variance_count()
        var = post.variance(data[0])
        assert (var >= 0).all()
        assert post.negative_variance_count == int((var == 0).sum()) > 0
        before = post.negative_variance_count
        vmap(post.variance)(data[0])  # not counted inside torch.func transforms
        post.count_negative = False
        post.variance(data[0])
        assert post.negative_variance_count == before

    def test_float32_data_are_converted_with_a_warning(self, data):
        x, y = data
        with pytest.warns(Float32InputWarning, match="float64"):
            m = self.kind(x.float(), y.float(), self.hyperparameters())
        assert m.train_x.dtype == DT and m.posterior.alpha.dtype == DT and m.mean(x[:3]).dtype == DT

    # ------------------------------------------------------------------ files
    def test_save_load_round_trip_is_bit_identical(self, fitted, data, tmp_path):
        path = fitted.save(tmp_path / "gp.pt")
        payload = torch.load(path, weights_only=True)  # plain tensors, strings and numbers only
        assert payload["format"] == self.kind.file_format
        q = _queries(data[0])
        for loaded in (self.kind.load(path), DriftGP.load(path), load_drift_gp(path)):
            assert type(loaded) is self.kind
            for name in self.kind.posterior_buffers:
                assert torch.equal(getattr(loaded.posterior, name), getattr(fitted.posterior, name)), name
            assert loaded.data_sha256 == fitted.data_sha256
            assert loaded.hyperparameters == fitted.hyperparameters
            assert loaded.fit_result == fitted.fit_result and repr(loaded) == repr(fitted)
            assert torch.equal(loaded.mean(q), fitted.mean(q))
            # the same buffers in another memory layout (LAPACK returns the factor column-major, the file
            # holds it row-major): the triangular solve may round differently by an ulp
            assert_allclose(loaded.variance(q), fitted.variance(q), atol=1e-15, rtol=1e-12, msg="variance")
            assert_allclose(loaded.predict_gpytorch(q)[0], fitted.predict_gpytorch(q)[0], atol=1e-12)
        again = self.kind.load(loaded.save(tmp_path / "again.pt"))
        assert torch.equal(again.variance(q), loaded.variance(q)) and torch.equal(
            again.mean(q), loaded.mean(q)
        )

    def test_round_trip_in_a_new_process_predicts_identically(self, fitted, data, tmp_path):
        path = fitted.save(tmp_path / "gp.pt")
        q = _queries(data[0])
        torch.save(q, tmp_path / "q.pt")
        script = textwrap.dedent(
            f"""
            import torch
            from isps_torch.gp import load_drift_gp
            m = load_drift_gp({str(path)!r})
            q = torch.load({str(tmp_path / "q.pt")!r}, weights_only=True)
            torch.save({{"mean": m.mean(q), "var": m.variance(q), "hp": m.hyperparameters.to_dict(),
                         "kind": m.kind, "restarts": len(m.fit_result.restarts)}},
                       {str(tmp_path / "out.pt")!r})
            """
        )
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        subprocess.run([sys.executable, "-c", script], check=True, env=env, timeout=120)
        out = torch.load(tmp_path / "out.pt", weights_only=True)
        loaded = self.kind.load(path)
        assert torch.equal(out["mean"], loaded.mean(q)) and torch.equal(out["mean"], fitted.mean(q))
        assert torch.equal(out["var"], loaded.variance(q))
        assert out["hp"] == fitted.hyperparameters.to_dict() and out["kind"] == self.kind.kind
        assert out["restarts"] == len(fitted.fit_result.restarts)

    def test_a_model_not_made_by_a_fit_round_trips(self, model, data, tmp_path):
        loaded = self.kind.load(model.save(tmp_path / "fixed.pt"))
        assert loaded.fit_result is None and loaded.hyperparameters == model.hyperparameters
        assert torch.equal(loaded.mean(data[0]), model.mean(data[0]))

    def test_altered_files_are_refused(self, model, tmp_path):
        def edit_data(p):
            p["train_y"][3, 0] += 1e-9

        def edit_alpha(p):
            p["posterior"]["alpha"][0, 0] *= 2.0

        for edit, match in (
            (edit_data, "training data do not match"),
            (edit_alpha, "posterior buffers"),
            (self.tamper_hyperparameters, "hyperparameters do not match"),
        ):
            path = model.save(tmp_path / f"{edit.__name__}.pt")
            with pytest.raises(GPFileError, match=match):
                self.kind.load(_tamper(path, edit))

    def test_foreign_and_unsafe_files_are_refused(self, tmp_path):
        name = self.kind.file_format.rsplit(".", 1)[-1]
        other = tmp_path / "other.pt"
        torch.save({"weights": torch.zeros(3)}, other)
        with pytest.raises(GPFileError, match=f"not a {name} file"):
            self.kind.load(other)
        text = tmp_path / "text.pt"
        text.write_text("hello")
        with pytest.raises(GPFileError):
            self.kind.load(text)
        with pytest.raises(FileNotFoundError):
            self.kind.load(tmp_path / "missing.pt")
        evil = tmp_path / "evil.pt"
        torch.save({"format": self.kind.file_format, "payload": _Malicious()}, evil)
        with pytest.raises(GPFileError, match="refused") as info:
            self.kind.load(evil)
        assert isinstance(info.value, ValueError) and isinstance(info.value.__cause__, pickle.UnpicklingError)

    # ------------------------------------------------------------------ fitting
    def test_fit_records_every_restart_and_keeps_the_best(self, fitted, data):
        fr = fitted.fit_result
        searches = len(fr.best_restart)
        assert fr.method == "lbfgsb" and len(fr.restarts) == 2 * searches
        assert [r.init for r in fr.restarts] == ["data-driven"] * searches + ["sampled"] * searches
        assert all(r.ok and math.isfinite(r.mll) for r in fr.restarts)
        for k, best in enumerate(fr.best_restart):
            mine = [r for r in fr.restarts if r.output == fr.restarts[k].output]
            assert max(mine, key=lambda r: r.mll).index == best
        mll = self.kind.fit_space.log_marginal_likelihood(
            *data, fitted.hyperparameters, relative_jitters=RELATIVE_JITTERS
        )
        assert fr.mll == pytest.approx(sum(mll), rel=1e-12) and fr.mll_per_output == pytest.approx(mll)
        assert fitted.hyperparameters.noise_std == (0.05,) * self.num_outputs and not fr.learn_noise

    def test_fixed_hyperparameters_are_used_exactly(self, data):
        hp = self.hyperparameters()
        m = self.kind.fit(*data, hyperparameters=hp, progress=False)
        assert m.hyperparameters is hp and m.fit_result.method == "fixed" and m.fit_result.restarts == ()
        for stored, given in zip(*self.kind._hyperparameter_buffers(m.posterior, hp), strict=True):
            assert torch.equal(stored, given)

    def test_every_restart_failing_raises_and_builds_no_model(self, data, monkeypatch):
        calls, built = [], []

        def failing_minimize(fun, x0, **kwargs):
            calls.append(np.array(x0))
            fun(x0)  # the objective is evaluated (as a real optimizer would) before the failure
            raise RuntimeError("mocked optimizer failure")

        monkeypatch.setattr(optimize_module, "minimize", failing_minimize)
        init = self.kind.__init__
        monkeypatch.setattr(self.kind, "__init__", lambda s, *a, **k: built.append(1) or init(s, *a, **k))
        with pytest.raises(ModelFittingError, match="mocked optimizer failure") as info:
            self.kind.fit(*data, restarts=3, progress=False)
        records = info.value.restarts
        assert len(records) == len(calls) and len(records) % 3 == 0
        assert all(r.status == RestartStatus.FAILED.value and r.mll is None for r in records)
        assert not built, "no model may be built when every restart fails"

    def test_a_non_finite_end_point_is_a_failed_restart(self, data, monkeypatch):
        real, count = optimize_module.minimize, {"n": 0}

        def flaky(fun, x0, **kwargs):
            count["n"] += 1
            res = real(fun, x0, **kwargs)
            if count["n"] == 1:  # the first restart's first stage ends at NaN
                res.x = np.full_like(res.x, np.nan)
            return res

        monkeypatch.setattr(optimize_module, "minimize", flaky)
        m = self.kind.fit(*data, noise_std=0.05, restarts=2, max_iter=10, progress=False)
        first = m.fit_result.restarts[0]
        assert first.status == RestartStatus.FAILED.value and "non-finite" in first.message
        assert m.fit_result.best_restart[0] == 1 and torch.isfinite(m.posterior.alpha).all()

    def test_invalid_fit_options_are_refused(self, data):
        with pytest.raises(ValueError, match="restarts"):
            self.kind.fit(*data, restarts=0, progress=False)
        with pytest.raises(ValueError, match="noise_std"):
            self.kind.fit(*data, noise_std=-1.0, progress=False)


class TestDriftGP(BaseGPKindTestCase):
    kind = DriftGP
    num_outputs = 2
    cholesky_buffer = "cholesky"

    @classmethod
    def hyperparameters(cls) -> GPHyperparameters:
        return GPHyperparameters((1.0, 1.5), ((0.7, 0.9), (0.8, 1.0)), (0.05, 0.08))

    def closed_form(self, x, y, hp, q):
        return _dense_independent(x, y, hp, q)

    def tamper_hyperparameters(self, payload) -> None:
        payload["hyperparameters"]["lengthscales"][0][0] *= 1.5


class TestMultitaskDriftGP(BaseGPKindTestCase):
    kind = MultitaskDriftGP
    num_outputs = 3
    cholesky_buffer = "joint_cholesky"

    @classmethod
    def hyperparameters(cls) -> MultitaskHyperparameters:
        b = ((1.0, 0.7, -0.5), (0.7, 0.8, -0.3), (-0.5, -0.3, 1.2))
        return MultitaskHyperparameters(b, (0.7, 1.1), (0.05, 0.08, 0.1))

    def closed_form(self, x, y, hp, q):
        return _dense_multitask(x, y, hp, q)

    def tamper_hyperparameters(self, payload) -> None:
        payload["hyperparameters"]["lengthscales"][0] *= 1.5
