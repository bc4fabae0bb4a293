"""DriftGP save/load: identical predictions in a new process; tampered or unsafe files are refused."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from isps_torch.gp import DriftGP, GPFileError, GPHyperparameters, fit_gp

DT = torch.float64


@pytest.fixture(scope="module")
def model() -> DriftGP:
    g = torch.Generator().manual_seed(0)
    x = 2.0 * torch.rand(80, 2, generator=g, dtype=DT) - 1.0
    y = torch.stack([torch.sin(3 * x[:, 0]), torch.cos(2 * x[:, 1])], -1) + 0.01 * torch.randn(
        80, 2, generator=g
    )
    return fit_gp(x, y, restarts=1, progress=False, max_iter=30)


def test_round_trip_in_a_new_process_predicts_identically(model, tmp_path):
    path = model.save(tmp_path / "f2.pt")
    xt = torch.rand(50, 2, generator=torch.Generator().manual_seed(1), dtype=DT)
    torch.save(xt, tmp_path / "xt.pt")
    script = textwrap.dedent(
        f"""
        import torch
        from isps_torch.gp import DriftGP
        m = DriftGP.load({str(path)!r})
        xt = torch.load({str(tmp_path / "xt.pt")!r}, weights_only=True)
        torch.save({{"mean": m.mean(xt), "var": m.variance(xt), "hp": m.hyperparameters.to_dict(),
                     "method": m.fit_result.method, "restarts": len(m.fit_result.restarts)}},
                   {str(tmp_path / "out.pt")!r})
        """
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", script], check=True, env=env, timeout=120)
    out = torch.load(tmp_path / "out.pt", weights_only=True)
    assert torch.equal(out["mean"], model.mean(xt))
    assert torch.equal(out["var"], model.variance(xt))
    assert out["hp"] == model.hyperparameters.to_dict()
    assert out["method"] == "lbfgsb" and out["restarts"] == len(model.fit_result.restarts)


def test_reload_in_process_restores_everything(model, tmp_path):
    loaded = DriftGP.load(model.save(tmp_path / "m.pt"))
    assert loaded.data_sha256 == model.data_sha256
    assert loaded.hyperparameters == model.hyperparameters
    assert loaded.fit_result == model.fit_result
    for name in (
        "train_x",
        "alpha",
        "cholesky",
        "lengthscales",
        "signal_variance",
        "noise_variance",
        "jitter",
    ):
        assert torch.equal(getattr(loaded.posterior, name), getattr(model.posterior, name)), name
    xt = torch.rand(10, 2, dtype=DT)
    torch.testing.assert_close(
        loaded.predict_gpytorch(xt)[0], model.predict_gpytorch(xt)[0], rtol=0, atol=1e-12
    )


def _tamper(path: Path, edit) -> Path:
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)
    return path


def test_tampered_training_data_are_refused(model, tmp_path):
    path = model.save(tmp_path / "t.pt")

    def edit(p):
        p["train_y"][3, 0] += 1e-9

    with pytest.raises(GPFileError, match="SHA-256"):
        DriftGP.load(_tamper(path, edit))


def test_tampered_posterior_or_hyperparameters_are_refused(model, tmp_path):
    path = model.save(tmp_path / "p.pt")

    def edit_alpha(p):
        p["posterior"]["alpha"][0, 0] *= 2.0

    with pytest.raises(GPFileError, match="posterior buffers"):
        DriftGP.load(_tamper(path, edit_alpha))
    path = model.save(tmp_path / "h.pt")

    def edit_hp(p):
        p["hyperparameters"]["signal_std"][0] *= 1.5

    with pytest.raises(GPFileError, match="hyperparameters"):
        DriftGP.load(_tamper(path, edit_hp))


class _Malicious:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_a_pickle_with_custom_reduce_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": "isps_torch.DriftGP", "payload": _Malicious()}, path)
    with pytest.raises(GPFileError, match="refused") as info:
        DriftGP.load(path)
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value.__cause__, pickle.UnpicklingError)


def test_files_that_are_not_ours_are_refused(tmp_path):
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(GPFileError, match="not a DriftGP file"):
        DriftGP.load(other)
    text = tmp_path / "text.pt"
    text.write_text("hello")
    with pytest.raises(GPFileError):
        DriftGP.load(text)
    with pytest.raises(FileNotFoundError):
        DriftGP.load(tmp_path / "missing.pt")


def test_fixed_hyperparameter_model_round_trips(tmp_path):
    x = torch.rand(20, 1, dtype=DT)
    y = torch.sin(x)
    m = DriftGP(x, y, GPHyperparameters((1.0,), ((0.4,),), (0.01,)))
    loaded = DriftGP.load(m.save(tmp_path / "fixed.pt"))
    assert loaded.fit_result is None
    assert torch.equal(loaded.mean(x), m.mean(x))
