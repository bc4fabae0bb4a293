"""Data design (``docs/theory.md``, "Data design"): grid, Sobol and greedy maximum-variance inputs."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
import torch
from conftest import assert_allclose
from torch import Tensor

from isps_torch import maglev_system, manipulator_system
from isps_torch.bounds.rho_bar import max_posterior_std
from isps_torch.data import DataError, collect_data
from isps_torch.data.design import (
    Design,
    DesignError,
    DesignSettings,
    design_candidates,
    greedy_variance_design,
    grid_counts,
    grid_design,
    posterior_from_design,
    sobol_design,
)
from isps_torch.experiment.config import ConfigError, config_from_dict
from isps_torch.gp import PAPER_HYPERPARAMETERS, ExactPosterior, GPHyperparameters
from isps_torch.gp.linalg import se_kernel

F64 = torch.float64
REPO = Path(__file__).resolve().parents[1]

#: Two outputs with different kernels on a 2-D box (a small multi-output problem).
HP2 = GPHyperparameters(signal_std=(1.5, 0.7), lengthscales=((0.3, 0.8), (0.6, 0.25)), noise_std=(0.01, 0.02))
LO2, HI2 = [-1.0, 0.0], [1.0, 2.0]


def _greedy_from_scratch(hp: GPHyperparameters, cand: Tensor, count: int, prior: Tensor | None = None):
    """The greedy choice with a fresh Cholesky of ``K + rho_f^2 I`` at every step (the reference)."""
    ls, sv, nv = hp.lengthscale_tensor(), hp.signal_variance(), hp.noise_variance()
    x = prior.clone() if prior is not None else torch.zeros(0, cand.shape[1], dtype=F64)
    chosen, values = [], []
    for _ in range(count):
        if x.shape[0] == 0:
            var = sv[:, None].expand(-1, cand.shape[0])
        else:
            k = se_kernel(x, x, ls, sv) + nv[:, None, None] * torch.eye(x.shape[0], dtype=F64)
            L = torch.linalg.cholesky(k)
            v = torch.linalg.solve_triangular(L, se_kernel(x, cand, ls, sv), upper=False)
            var = sv[:, None] - (v * v).sum(-2)
        score = var.sum(0)
        j = int(score.argmax())
        chosen.append(j)
        values.append(float(score[j]))
        x = torch.cat([x, cand[j : j + 1]])
    return chosen, torch.tensor(values, dtype=F64)


@pytest.mark.parametrize("with_prior", [False, True])
def test_rank_one_updates_equal_refactorized_greedy(with_prior):
    prior = sobol_design(LO2, HI2, 5, seed=3).points if with_prior else None
    kw = {"interior": 300, "face_points": 16, "edge_points": 3, "seed": 7}
    cand = design_candidates(LO2, HI2, **kw)
    d = greedy_variance_design(
        HP2,
        LO2,
        HI2,
        25,
        prior_inputs=prior,
        candidates=kw["interior"],
        face_points=kw["face_points"],
        edge_points=kw["edge_points"],
        seed=kw["seed"],
        ascent_steps=0,
    )
    idx, values = _greedy_from_scratch(HP2, cand, 25, prior)
    assert d.candidates == cand.shape[0]
    assert torch.equal(d.points, cand[idx]), (
        "the rank-one greedy chose other points than the refactorized one"
    )
    assert_allclose(d.variance, values, rtol=1e-9, atol=1e-13, msg="summed variance at the chosen points")
    assert d.prior_points == (5 if with_prior else 0)


def test_exact_posterior_as_kernel_conditions_on_its_data():
    x0 = sobol_design(LO2, HI2, 6, seed=1).points
    post = ExactPosterior.from_data(x0, torch.zeros(6, 2, dtype=F64), HP2)
    a = greedy_variance_design(post, LO2, HI2, 10, candidates=200, ascent_steps=0, seed=2)
    b = greedy_variance_design(HP2, LO2, HI2, 10, prior_inputs=x0, candidates=200, ascent_steps=0, seed=2)
    assert torch.equal(a.points, b.points)
    assert a.prior_points == 6


@pytest.mark.parametrize("ascent_steps", [0, 8])
def test_variance_at_each_chosen_point_is_the_candidate_maximum(ascent_steps):
    kw = {"interior": 256, "face_points": 16, "edge_points": 2, "seed": 5}
    cand = design_candidates(LO2, HI2, **kw)
    d = greedy_variance_design(
        HP2,
        LO2,
        HI2,
        12,
        candidates=kw["interior"],
        face_points=kw["face_points"],
        edge_points=kw["edge_points"],
        seed=kw["seed"],
        ascent_steps=ascent_steps,
        top_k=3,
    )
    for t in range(1, d.count):
        post = ExactPosterior.from_data(d.points[:t], torch.zeros(t, 2, dtype=F64), HP2)
        cand_max = float(post.variance(cand).sum(-1).max())
        at_point = float(post.variance(d.points[t : t + 1]).sum())
        # the recorded value is the summed posterior variance at the chosen point, recomputed independently
        assert at_point == pytest.approx(float(d.variance[t]), rel=1e-8, abs=1e-12)
        if ascent_steps == 0:
            assert at_point == pytest.approx(cand_max, rel=1e-8, abs=1e-12)
        else:  # the ascent only ever improves on the best candidate
            assert at_point >= cand_max * (1 - 1e-9)
    assert 0 < d.max_variance_after < float(d.variance[-1]) + 1e-12


@pytest.mark.parametrize(("count", "lengthscale"), [(10, 0.1), (20, 0.1), (10, 0.3)])
def test_1d_se_greedy_rho_bar_close_to_equispaced_grid(count, lengthscale):
    # On an interval the max-variance-optimal design is (by symmetry) close to equispaced: the greedy one
    # must be within a small factor of the equispaced grid's rho_bar.
    hp = GPHyperparameters(signal_std=(1.0,), lengthscales=((lengthscale,),), noise_std=(1e-3,))
    lo, hi = torch.tensor([0.0], dtype=F64), torch.tensor([1.0], dtype=F64)
    greedy = greedy_variance_design(hp, lo, hi, count)
    grid = grid_design(lo, hi, count)
    assert grid.count == count
    rb_greedy = max_posterior_std(posterior_from_design(greedy, hp), lo, hi).norm
    rb_grid = max_posterior_std(posterior_from_design(grid, hp), lo, hi).norm
    assert rb_greedy <= 1.5 * rb_grid, (rb_greedy, rb_grid)
    # and far below the prior std, which a random design of the same size leaves near its gaps
    assert rb_greedy < 0.5


def test_greedy_beats_uniform_with_the_paper_manipulator_kernel():
    hp = PAPER_HYPERPARAMETERS["manipulator_f2"]
    sys_ = manipulator_system()
    lo, hi = sys_.subsystem_box(2)
    d = greedy_variance_design(hp, lo, hi, 60, candidates=1024, face_points=64, ascent_steps=0)
    assert bool(((d.points >= lo) & (d.points <= hi)).all())
    x_uni = sys_.sample_uniform(60, generator=torch.Generator().manual_seed(0))
    unif = Design(points=x_uni, method="uniform", lower=(), upper=(), duration_s=0.0)
    kw = {"starts": 1024, "ascent_steps": 30}
    rb_greedy = max_posterior_std(posterior_from_design(d, hp), lo, hi, **kw).norm
    rb_unif = max_posterior_std(posterior_from_design(unif, hp), lo, hi, **kw).norm
    assert rb_greedy < 0.5 * rb_unif, (rb_greedy, rb_unif)


# ---------------------------------------------------------------------------------------------- grid
@pytest.mark.parametrize(("dim", "count"), [(1, 7), (2, 10), (3, 50), (4, 400), (4, 16)])
def test_grid_is_the_largest_even_grid_and_covers_every_face(dim, count):
    lo = torch.arange(dim, dtype=F64) - 1.0
    hi = lo + torch.linspace(0.5, 2.0, dim, dtype=F64)
    d = grid_design(lo, hi, count)
    counts = d.grid_counts
    assert d.count == int(torch.tensor(counts).prod()) <= count
    assert max(counts) - min(counts) <= 1 and min(counts) >= 2
    m = min(counts)
    # no grid with counts in {m, m+1} (or all m+1) and more points fits within count
    for extra in range(dim + 1):
        size = m ** (dim - extra) * (m + 1) ** extra
        assert size <= d.count or size > count
    for k in range(dim):
        for side, value in ((0, lo[k]), (1, hi[k])):
            on_face = d.points[d.points[:, k] == value]
            others = [c for j, c in enumerate(counts) if j != k]
            # the face holds a whole (D-1)-grid of points, corners included
            assert on_face.shape[0] == int(torch.tensor(others, dtype=torch.long).prod()), (k, side)
    for corner in itertools.product(*zip(lo.tolist(), hi.tolist(), strict=True)):
        assert bool((d.points == torch.tensor(corner, dtype=F64)).all(-1).any())


def test_grid_extra_points_follow_the_weights():
    assert grid_counts(3, 50) == (4, 4, 3)
    assert grid_counts(3, 50, weights=[0.1, 5.0, 3.0]) == (3, 4, 4)


def test_grid_too_few_samples_is_an_error_naming_the_key():
    with pytest.raises(DataError, match=r"data\.samples = 10 is too small .* 2\^4 = 16"):
        collect_data(manipulator_system(), source="grid", samples=10)
    with pytest.raises(DesignError, match="count = 3"):
        grid_design([0.0, 0.0], [1.0, 1.0], 3, key="count")


def test_grid_source_reports_the_actual_n_per_subsystem():
    ds = collect_data(maglev_system(), source="grid", samples=200, noise_std=0.0)
    assert ds.meta["design"]["2"]["grid_counts"] == [14, 14] and ds[2].size == 196
    assert ds.meta["design"]["3"]["grid_counts"] == [6, 6, 5] and ds[3].size == 180


# ---------------------------------------------------------------------------------------------- sobol
def test_sobol_is_reproducible_by_seed():
    sys_ = manipulator_system()
    a = collect_data(sys_, source="sobol", samples=64, generator=torch.Generator().manual_seed(4))
    b = collect_data(sys_, source="sobol", samples=64, generator=torch.Generator().manual_seed(4))
    c = collect_data(sys_, source="sobol", samples=64, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a[2].inputs, b[2].inputs) and torch.equal(a[2].targets, b[2].targets)
    assert not torch.equal(a[2].inputs, c[2].inputs)
    assert torch.equal(sobol_design(LO2, HI2, 9, seed=2).points, sobol_design(LO2, HI2, 9, seed=2).points)
    assert not torch.equal(sobol_design(LO2, HI2, 9, seed=2).points, sobol_design(LO2, HI2, 9, seed=3).points)


# ---------------------------------------------------------------------------------------------- sources
@pytest.mark.parametrize("source", ["sobol", "grid", "greedy_variance"])
@pytest.mark.parametrize("make", [maglev_system, manipulator_system])
def test_designed_targets_follow_the_measurement_model(source, make):
    sys_ = make()
    hps = {
        i: GPHyperparameters.from_dict(
            {"signal_std": 5.0, "lengthscales": [2.0] * (i * sys_.n)}, noise_std=0.01
        )
        for i in range(1, sys_.h + 1)
        if sys_.unknown[i - 1]
    }
    design = {"candidates": 256, "face_points": 8, "ascent_steps": 2}
    ds = collect_data(sys_, source=source, samples=40, noise_std=0.0, hyperparameters=hps, design=design)
    ds_noisy = collect_data(
        sys_,
        source=source,
        samples=40,
        noise_std=0.01,
        hyperparameters=hps,
        design=design,
        generator=torch.Generator().manual_seed(0),
    )
    assert ds.source == source
    for i, sub in ds.subsystems.items():
        lo, hi = sys_.subsystem_box(i)
        assert bool(((sub.inputs >= lo) & (sub.inputs <= hi)).all())
        assert_allclose(sub.targets, sys_.drifts[i - 1](sub.inputs), atol=1e-12, msg=f"f_{i}")
        resid = ds_noisy[i].targets - sys_.drifts[i - 1](ds_noisy[i].inputs)
        assert 0.002 < float(resid.std()) < 0.03


def test_greedy_with_fitted_hyperparameters_pilot_and_batches():
    sys_ = maglev_system()
    design = DesignSettings(pilot=8, batches=2, restarts=1, max_iter=20, candidates=256, face_points=8)
    ds = collect_data(
        sys_, source="greedy_variance", samples=24, design=design, generator=torch.Generator().manual_seed(1)
    )
    for i in (2, 3):
        info = ds.meta["design"][str(i)]
        assert ds[i].size == 24 and info["pilot"] == 8 and info["batches"] == [8, 8]
        assert info["hyperparameters"] == "fitted" and len(info["refits"]) == 2
        assert_allclose(ds[i].inputs, ds[i].inputs.clamp(*sys_.subsystem_box(i)))
    with pytest.raises(DataError, match=r"data\.design\.pilot = 30 exceeds data\.samples = 24"):
        collect_data(sys_, source="greedy_variance", samples=24, design={"pilot": 30})


def test_design_settings_errors_name_the_key():
    with pytest.raises(DesignError, match=r"data\.design\.batches"):
        DesignSettings(batches=0)
    with pytest.raises(DesignError, match=r"data\.design\.pilot"):
        DesignSettings(pilot=1)
    with pytest.raises(DataError, match="unknown data source 'greedy'"):
        collect_data(maglev_system(), source="greedy")


# ---------------------------------------------------------------------------------------------- config
def _cfg(**data):
    return {
        "name": "t",
        "system": {"kind": "maglev"},
        "data": data,
        "bounds": {"error_bound": 0.1},
        "sim": {"v_hat": [1.0]},
    }


def test_config_accepts_the_design_sources():
    cfg = config_from_dict(_cfg(source="greedy_variance", samples=100, design={"pilot": 20, "batches": 2}))
    assert cfg.data.source == "greedy_variance" and cfg.data.design.pilot == 20
    assert config_from_dict(_cfg(source="grid")).data.design.batches == 4


@pytest.mark.parametrize(
    ("data", "pattern"),
    [
        ({"source": "greedy"}, r"data\.source"),
        ({"source": "greedy_variance", "design": {"pilot": 1}}, r"data\.design\.pilot"),
        ({"source": "greedy_variance", "design": {"batches": 0}}, r"data\.design\.batches"),
        ({"source": "greedy_variance", "design": {"pilots": 3}}, r"data\.design\.pilots"),
        ({"source": "greedy_variance", "design": {"lr": "fast"}}, r"data\.design\.lr"),
        ({"source": "greedy_variance", "samples": 50, "design": {"pilot": 60}}, r"data\.design\.pilot = 60"),
    ],
)
def test_config_validation_errors_name_the_key(data, pattern):
    with pytest.raises(ConfigError, match=pattern):
        config_from_dict(_cfg(**data))


# ---------------------------------------------------------------------------------------------- data stage
def test_data_stage_designs_with_the_gp_sections_fixed_hyperparameters():
    from isps_torch.experiment.config import load_config
    from isps_torch.experiment.stages import StageContext, build_system
    from isps_torch.experiment.stages.collect_data import collect

    overrides = [
        "data.source=greedy_variance",
        "data.samples=30",
        "data.design.candidates=256",
        "data.design.face_points=8",
        "data.design.pilot=10",
        "data.design.batches=2",
        "gp.restarts=1",
        "gp.max_iter=20",
    ]
    cfg = load_config(REPO / "configs" / "maglev_paper.yaml", overrides=overrides)
    ctx = StageContext(cfg=cfg, system=build_system(cfg), run=None, log=lambda m: None, progress=False)
    data = collect(ctx)
    subs = data.design["subsystems"]
    # f_3 has the paper's kernel (fixed: designed directly), f_2 none (pilot fit + refits)
    assert subs["3"]["hyperparameters"] == "fixed" and subs["3"]["N"] == 30
    assert subs["2"]["hyperparameters"] == "fitted" and subs["2"]["pilot"] == 10 and subs["2"]["N"] == 30
    assert "duration_s" not in subs["3"] and "data_design_f3" in ctx.timings  # wall times only in timings_s
    # uniform is called as before: no design record
    cfg_u = load_config(REPO / "configs" / "maglev_paper.yaml", overrides=["data.samples=30"])
    ctx_u = StageContext(cfg=cfg_u, system=build_system(cfg_u), run=None, log=lambda m: None, progress=False)
    assert collect(ctx_u).design is None
