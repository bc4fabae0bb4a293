"""Model-error bounds along each tube (docs/theory.md, "Local model-error bounds", *Along each tube*): the error
map's lookup against brute force, the proven map of the posterior std against dense sampling, the path check's
step coefficients against closed forms, its agreement with the check over X under a constant map, and its
soundness in simulation with plants whose model error meets the map."""

from __future__ import annotations

import math

import pytest
import torch

import isps_torch as ip
from isps_torch.bounds import SEKernel
from isps_torch.bounds.sigma_box import _Factor
from isps_torch.bounds.sigma_map import map_shape, proven_sigma_map
from isps_torch.certify.error_map import ErrorBoundMap
from isps_torch.certify.local_bounds import local_ball_region
from isps_torch.certify.tube_path import PathTubeCheck, _step_enclosures
from isps_torch.sim import TrajectoryStatus, simulate_pairs

F64 = torch.float64
LAMBDA = (1.5, 3.5)
LO, HI = [-2.0, -2.0], [2.0, 2.0]


# ---------------------------------------------------------------------------------------------- the error map
@pytest.mark.parametrize("shape", [(4, 8), (2, 1, 8), (16,), (3, 5, 6)])
def test_map_lookup_is_the_largest_cell_the_box_meets(shape):
    g = torch.Generator().manual_seed(len(shape))
    D = len(shape)
    cells = torch.rand(shape, generator=g, dtype=F64)
    emap = ErrorBoundMap([0.0] * D, [2.0] * D, D, [cells], [10.0])
    a = 2 * torch.rand(600, D, generator=g, dtype=F64)
    b = a + torch.rand(600, D, generator=g, dtype=F64) * torch.rand(600, 1, generator=g, dtype=F64)
    got = emap.bounds(a, b)[:, 0]
    sides = torch.tensor(shape, dtype=F64)
    ia = torch.minimum((a / 2 * sides).floor(), sides - 1).long()
    ib = torch.minimum((b.clamp(max=2.0) / 2 * sides).floor(), sides - 1).long()
    exact = torch.stack([
        cells[tuple(slice(int(ia[m, d]), int(ib[m, d]) + 1) for d in range(D))].max() for m in range(600)
    ])  # fmt: skip
    # exact: every cell the box meets is counted (the located faces are widened by a hair, so a face within
    # 1e-7 cells of a boundary may add a neighbour: never fewer)
    assert bool((got >= exact).all()) and float((got == exact).double().mean()) > 0.99
    # a box on a cell boundary sees both cells
    one = ErrorBoundMap([0.0], [2.0], 1, [torch.tensor([1.0, 3.0], dtype=F64)], [5.0])
    assert one.bounds(torch.tensor([[0.5]]), torch.tensor([[1.0]])).item() == 3.0
    assert ErrorBoundMap.from_dict(emap.to_dict()).bounds(a, b).equal(emap.bounds(a, b))


def test_map_caps_known_blocks_and_bad_shapes():
    c = torch.full((2, 2), 7.0, dtype=F64)
    emap = ErrorBoundMap([0.0, 0.0], [1.0, 1.0], 1, [None, c], [None, 4.0])
    out = emap.bounds(torch.zeros(1, 2, dtype=F64), torch.ones(1, 2, dtype=F64))
    assert out.tolist() == [[0.0, 4.0]]  # known: 0; capped by the bound over X
    with pytest.raises(ValueError, match="sides"):
        ErrorBoundMap([0.0, 0.0], [1.0, 1.0], 1, [None, torch.ones(2, dtype=F64)], [None, 1.0])
    with pytest.raises(ValueError, match="finite"):
        ErrorBoundMap([0.0, 0.0], [1.0, 1.0], 1, [None, torch.full((2, 2), math.nan, dtype=F64)], [None, 1.0])


# ---------------------------------------------------------------------------------------------- the sigma map
def test_sigma_map_is_above_the_sampled_std_of_every_cell():
    g = torch.Generator().manual_seed(5)
    x = -2 + 4 * torch.rand(60, 2, generator=g, dtype=F64)
    kern = SEKernel((0.9, 1.4), 2.0)
    shape = map_shape([kern.lengthscales], LO, HI, rho_max=0.3, max_cells=256)
    assert math.prod(shape) <= 256 and all(s & (s - 1) == 0 for s in shape)
    sm = proven_sigma_map(x, kern, 1e-3, LO, HI, shape=shape, tol=0.1, order=4, max_boxes=20_000)
    dense = -2 + 4 * torch.rand(40_000, 2, generator=g, dtype=F64)
    s = _Factor(x, kern, 1e-3).std(dense)
    sides = torch.tensor(shape, dtype=F64)
    idx = torch.minimum(((dense + 2) / 4 * sides).floor(), sides - 1).long()
    ub = sm.upper_bounds[tuple(idx.T)]
    assert bool((s <= ub).all())  # proven: above every sampled std of its cell
    assert bool((sm.lower_bounds <= sm.upper_bounds).all())
    # tight: within the tolerance of the cell's own sampled sup where converged
    cell_max = torch.zeros(shape, dtype=F64)
    flat = idx[:, 0] * shape[1] + idx[:, 1]
    cell_max = cell_max.flatten().scatter_reduce(0, flat, s, "amax").reshape(shape)
    ratio = sm.upper_bounds / cell_max
    assert float(ratio.median()) < 1.3
    assert sm.summary()["cells"] == math.prod(shape)


# ---------------------------------------------------------------------------------------------- the check
def test_step_coefficients_enclose_the_closed_forms():
    M = torch.tensor([[-1.5, 1.0], [1.0, -3.5]], dtype=F64)
    taus = torch.tensor([1.0, 0.25, 1e-3], dtype=F64)
    em, g = _step_enclosures(M, taus)
    for j, t in enumerate(taus.tolist()):
        e = torch.linalg.matrix_exp(M * t)
        integral = torch.linalg.solve(
            M, e - torch.eye(2, dtype=F64)
        )  # int_0^t e^{Ms} ds = M^{-1}(e^{Mt} - I)
        assert bool((em[j] >= e).all()) and float((em[j] - e).abs().max()) < 1e-12
        assert bool((g[j] >= integral - 1e-15).all()) and float((g[j] - integral).abs().max()) < 1e-12


def _chain():
    plant = ip.StrictFeedbackSystem(
        n=1, couplings=[1.0], input_gain=1.0,
        drifts=[lambda nu: 0.0 * nu, lambda nu: -torch.sin(nu[..., :1]) - 0.5 * nu[..., 1:2]],
        unknown=[False, True], lower=LO, upper=HI, name="chain",
    )  # fmt: skip
    mu2 = lambda nu: -0.8 * torch.sin(nu[..., :1]) - 0.5 * nu[..., 1:2]  # noqa: E731
    return plant, ip.BacksteppingController(plant, [plant.drifts[0], mu2], LAMBDA)


def _region(ctrl, e2: float):
    return ip.certified_region(
        ctrl, LAMBDA, [None, e2], [[LAMBDA[0]]], v_hat=[0.5], face_points=64, grid_evaluations=2**10,
        lipschitz_samples=256, volume_samples=500, gain_samples=64,
    )  # fmt: skip


def _sin_map(shape=(16, 4), scale: float = 0.2) -> torch.Tensor:
    """The exact sup over each cell of ``|scale sin(xi_1)|`` (the chain's model error), per cell of ``X``."""
    edges = torch.linspace(-2.0, 2.0, shape[0] + 1, dtype=F64)
    a, b = edges[:-1], edges[1:]
    # |sin| on [a, b] within [-2, 2]: its largest value at an end, or 1 where the cell holds +-pi/2
    top = torch.maximum(a.sin().abs(), b.sin().abs())
    holds = ((a <= math.pi / 2) & (b >= math.pi / 2)) | ((a <= -math.pi / 2) & (b >= -math.pi / 2))
    top = torch.where(holds, torch.ones_like(top), top)
    return (scale * top).unsqueeze(-1).expand(shape).clone()


@pytest.fixture(scope="module")
def chain_sets():
    plant, ctrl = _chain()
    wide = _region(ctrl, 3.0)
    region, _ = local_ball_region(wide, lambda lo, hi: [None, 0.2], lambda eb: _region(ctrl, eb[1]), 1)
    kw = dict(lipschitz=[[LAMBDA[0]]], v_hat=[0.5], region=region)
    emap = ErrorBoundMap(LO, HI, 1, [None, _sin_map()], [None, 3.0])
    plain = ip.CertifiedSet(ctrl, error_bounds=[None, 3.0], **kw)
    path = ip.CertifiedSet(ctrl, error_bounds=[None, 3.0], error_map=emap, **kw)
    return plant, ctrl, plain, path, kw


def test_a_constant_map_certifies_what_the_bounds_over_x_certify(chain_sets):
    _, ctrl, _, _, kw = chain_sets
    # the map's cells all at the bound over X: the forcing is W_X on every interval, the radii those of X's
    flat = ErrorBoundMap(LO, HI, 1, [None, torch.full((2, 2), 0.6, dtype=F64)], [None, 0.6])
    base = ip.CertifiedSet(ctrl, error_bounds=[None, 0.6], **kw)
    g = torch.Generator().manual_seed(1)
    x0 = -2 + 4 * torch.rand(300, 2, generator=g, dtype=F64)
    c0 = base.certify(x0)
    assert base.path_check is None  # no map given
    c2 = PathTubeCheck(base.check, flat, [None, 0.6], [[LAMBDA[0]]], 0.0).certify(x0)
    agree = float((c0.certified == c2.certified).double().mean())
    assert agree >= 0.99 and int(c0.certified.sum()) > 30


def test_path_bounds_certify_more_and_the_certified_states_stay(chain_sets):
    plant, ctrl, plain, path, _ = chain_sets
    g = torch.Generator().manual_seed(0)
    x0 = -2 + 4 * torch.rand(200, 2, generator=g, dtype=F64)
    c0 = plain.certify(x0)
    c1, level = path.certify_levels(x0)
    assert bool((c1.certified | ~c0.certified).all())  # never fewer
    by_path = level == len(path.local_sets) + 1
    assert int(by_path.sum()) > 20 and bool((level[c0.certified] == 0).all())
    back = ip.CertifiedSet.from_dict(path.to_dict(), ctrl)
    assert back.path_check is not None and bool(back.certify(x0).certified.equal(c1.certified))
    # simulated with plants whose model error meets the map (the chain's own, and its mirror image)
    won = x0[by_path]
    v = torch.tensor([0.5], dtype=F64)
    mirror = ip.StrictFeedbackSystem(
        n=1, couplings=[1.0], input_gain=1.0,
        drifts=[lambda nu: 0.0 * nu, lambda nu: -0.6 * torch.sin(nu[..., :1]) - 0.5 * nu[..., 1:2]],
        unknown=[False, True], lower=LO, upper=HI, name="mirror",
    )  # fmt: skip
    for p in (plant, mirror):
        sim = simulate_pairs(p, ctrl, won, won, v, t_final=8.0, dt=0.01, progress=False)
        assert bool((sim.status_a == int(TrajectoryStatus.OK)).all())
