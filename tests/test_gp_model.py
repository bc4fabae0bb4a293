"""GPHyperparameters (validation, dict round trip, the paper's values) and the batched GPyTorch model."""

from __future__ import annotations

import math

import pytest
import torch

from isps_torch.gp import PAPER_HYPERPARAMETERS, BatchedExactGP, GPHyperparameters


def test_paper_values_load_exactly():
    maglev = GPHyperparameters.from_dict(
        {"signal_std": 119, "lengthscales": [6, 1.45e4, 14.3], "noise_std": 0.01}
    )
    assert maglev.signal_std == (119.0,)
    assert maglev.lengthscales == ((6.0, 14500.0, 14.3),)
    assert maglev.noise_std == (0.01,)
    assert maglev == PAPER_HYPERPARAMETERS["maglev_f3"]
    manip = GPHyperparameters.from_dict(
        {
            "signal_std": [178, 287],
            "lengthscales": [[2.11, 0.516, 190, 356], [2.28, 0.494, 142, 458]],
            "noise_std": 0.01,
        }
    )
    assert manip.signal_std == (178.0, 287.0)
    assert manip.lengthscales == ((2.11, 0.516, 190.0, 356.0), (2.28, 0.494, 142.0, 458.0))
    assert manip.noise_std == (0.01, 0.01)
    assert manip == PAPER_HYPERPARAMETERS["manipulator_f2"]
    assert (manip.num_outputs, manip.input_dim) == (2, 4)
    # tensors are exact float64 copies
    assert manip.signal_variance().tolist() == [178.0**2, 287.0**2]
    assert manip.lengthscale_tensor()[1, 3].item() == 458.0


def test_dict_round_trip_is_exact():
    hp = GPHyperparameters((1.0 / 3.0, math.pi), ((0.1, 1e-7), (2.0, 3e5)), (1e-5, 0.02))
    assert GPHyperparameters.from_dict(hp.to_dict()) == hp
    assert hp.with_noise_std(0.5).noise_std == (0.5, 0.5)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"signal_std": (-1.0,), "lengthscales": ((1.0,),), "noise_std": (0.01,)}, "signal_std"),
        (
            {"signal_std": (1.0,), "lengthscales": ((float("nan"),),), "noise_std": (0.01,)},
            r"lengthscales\[0\]",
        ),
        ({"signal_std": (1.0,), "lengthscales": ((1.0,),), "noise_std": (0.0,)}, "noise_std"),
        ({"signal_std": (1.0,), "lengthscales": ((1.0,),), "noise_std": (float("inf"),)}, "noise_std"),
        ({"signal_std": (1.0, 2.0), "lengthscales": ((1.0,),), "noise_std": (0.01, 0.01)}, "lengthscales"),
        (
            {"signal_std": (1.0, 2.0), "lengthscales": ((1.0,), (1.0, 2.0)), "noise_std": (0.1, 0.1)},
            "lengthscales",
        ),
        ({"signal_std": (1.0,), "lengthscales": ((1.0,),), "noise_std": (0.01, 0.01)}, "noise_std"),
        ({"signal_std": (), "lengthscales": ((1.0,),), "noise_std": (0.01,)}, "signal_std"),
        ({"signal_std": ("a",), "lengthscales": ((1.0,),), "noise_std": (0.01,)}, "signal_std"),
    ],
)
def test_invalid_hyperparameters_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        GPHyperparameters(**kwargs)


def test_from_dict_errors():
    with pytest.raises(ValueError, match="missing 'lengthscales'"):
        GPHyperparameters.from_dict({"signal_std": 1.0, "noise_std": 0.01})
    with pytest.raises(ValueError, match="noise_std"):
        GPHyperparameters.from_dict({"signal_std": 1.0, "lengthscales": [1.0]})
    with pytest.raises(ValueError, match="unknown"):
        GPHyperparameters.from_dict({"signal_std": 1.0, "lengthscales": [1.0], "noise_std": 0.1, "mean": 0})
    hp = GPHyperparameters.from_dict({"signal_std": 1.0, "lengthscales": [1.0, 2.0]}, noise_std=0.01)
    assert hp.noise_std == (0.01,)
    shared = GPHyperparameters.from_dict(
        {"signal_std": [1.0, 2.0], "lengthscales": [1.0, 2.0], "noise_std": 0.1}
    )
    assert shared.lengthscales == ((1.0, 2.0), (1.0, 2.0))


def test_frozen():
    hp = PAPER_HYPERPARAMETERS["maglev_f3"]
    with pytest.raises(AttributeError):
        hp.signal_std = (1.0,)  # type: ignore[misc]


def test_batched_model_structure_and_hyperparameters():
    x = torch.rand(30, 4, dtype=torch.float64)
    y = torch.rand(30, 2, dtype=torch.float64)
    model = BatchedExactGP(x, y)
    assert model.train_inputs[0].shape == (2, 30, 4)
    assert model.train_targets.shape == (2, 30)
    assert model.covar_module.base_kernel.lengthscale.shape == (2, 1, 4)
    assert model.likelihood.noise.shape == (2, 1)
    hp = PAPER_HYPERPARAMETERS["manipulator_f2"]
    model.set_hyperparameters(hp)
    with torch.no_grad():
        torch.testing.assert_close(model.covar_module.outputscale, hp.signal_variance(), rtol=1e-12, atol=0)
        torch.testing.assert_close(
            model.covar_module.base_kernel.lengthscale.squeeze(-2),
            hp.lengthscale_tensor(),
            rtol=1e-12,
            atol=0,
        )
        torch.testing.assert_close(model.likelihood.noise.squeeze(-1), hp.noise_variance(), rtol=1e-9, atol=0)
    with pytest.raises(ValueError, match="do not fit"):
        model.set_hyperparameters(PAPER_HYPERPARAMETERS["maglev_f3"])
    mean, var = model.predict(torch.rand(7, 4, dtype=torch.float64))
    assert mean.shape == var.shape == (7, 2)
