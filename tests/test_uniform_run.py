"""``bounds.uniform`` in a run (``docs/theory.md``, model-error bounds from data alone): the refused combinations
(exit 2 naming the key, before any work), a tiny structure-only run end to end (the bounds, the proven
``sigma_bar`` as ``rho_bar``, the provenance, the tubes and the region on the uniform ``ē_i``, the coverage scan,
reuse), a spent ``sigma_bar`` budget, and a falsified ``B`` (exit 2, the folder marked failed).

The runs are ``configs/maglev_data_only.yaml`` (its shipped ``bounds.uniform``) on the gallery's small settings:
N = 30 per GP, a few seconds each.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch
from helpers import printed_run_dir, read_tensorboard, run_cli

from isps_torch import cli
from isps_torch.bounds import SEKernel
from isps_torch.experiment.config import ConfigError
from isps_torch.experiment.load import simulate_run
from isps_torch.experiment.stages.uniform_bounds import scan_error_bounds
from isps_torch.gp import DriftGP

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "maglev_data_only.yaml"


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


SCHEMA = _load("_uniform_run_schema", REPO / "docs" / "hooks" / "run_schema.py")
SMALL = [
    o
    for o in _load("_small_uniform", REPO / "examples" / "gallery" / "_small.py").SMALL
    if not o.startswith(("bounds.samples", "sim.t_final", "sim.pairs"))
] + ["sim.t_final=0.2", "sim.pairs=4", "bounds.uniform.coverage_scan=[1.0, 2.0, 4.0]"]


# ------------------------------------------------------------------------------------ refused before any work
@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["bounds.error_bound=0.1"], "bounds.error_bound: bounds.uniform gives the model-error bounds"),
        (["bounds.target_probability=0.9"], "bounds.target_probability: bounds.uniform gives"),
        (["certify.error_bound=sampled_max"], "certify.error_bound: 'sampled_max'"),
        (["bounds.uniform.noise=null"], "bounds.uniform.noise"),
        (["bounds.uniform.noise={gaussian_std: 0.01, bound: 0.02}"], "bounds.uniform.noise: give exactly one"),
        (["bounds.uniform.rkhs_norm={absolute: 1.0, relative: 2.0}"], "bounds.uniform.rkhs_norm: give exactly"),
        (["gp.kind=multitask"], "gp.kind: 'multitask': bounds.uniform needs"),
        (["bounds.deterministic={holder_constant: {2: 1.0, 3: 1.0}}"], "bounds.deterministic: bounds.uniform "
         "supersedes it"),
        (["model=zero"], "model: 'zero': bounds.uniform"),
        (["bounds.uniform.rkhs_norm={absolute: {2: 1.0}}"], "bounds.uniform.rkhs_norm.absolute: no value for "
         "unknown subsystem 3"),
        (["bounds.uniform.rkhs_norm={absolute: {2: [1.0, 2.0], 3: 1.0}}"], "one B per output of f_2 (1), got 2"),
        (["bounds.uniform.polynomial_drifts=[1]"], "bounds.uniform.polynomial_drifts: 1 is not an unknown"),
    ],
)  # fmt: skip
def test_conflicting_keys_are_exit_2_naming_the_key_before_any_work(tmp_path, overrides, key):
    out = tmp_path / "runs"
    rc, _, err = run_cli(CONFIG, out, *SMALL, *overrides)
    assert rc == 2 and key in err, err
    assert not out.exists(), "refused before any work: no run folder"


def test_the_tubes_default_follows_the_uniform_bounds():
    from isps_torch.experiment.config import load_config

    text = CONFIG.read_text().replace("  error_bound: certificate\n", "")
    assert "error_bound: certificate" not in text
    tmp = CONFIG.parent / "_uniform_default_test.yaml"
    try:
        tmp.write_text(text)
        cfg = load_config(tmp)
    finally:
        tmp.unlink()
    assert cfg.certify.error_bound == "certificate", "the default becomes the certificate's bound"


# ------------------------------------------------------------------------------------ a structure-only run
@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("uniform_run")
    rc, stdout, err = run_cli(CONFIG, out, *SMALL, "output.figures=true", "output.tensorboard=true")
    assert rc == 0, err
    return printed_run_dir(stdout), stdout, err


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def test_the_uniform_bounds_are_recorded_and_documented(run):
    run_dir, stdout, err = run
    m = _metrics(run_dir)
    u = m["uniform_bounds"]
    assert set(u) == set(SCHEMA.UNIFORM_BOUNDS)
    assert u["method"] == "energy" and u["delta"] == 1e-3 and u["noise"] == {"gaussian_std": 0.01}
    assert u["noise_events"] == 2 and sorted(u["per_subsystem"]) == ["2", "3"]  # delta split over f_2, f_3
    for i, e in u["per_subsystem"].items():
        assert set(e) <= set(SCHEMA.UNIFORM_SUBSYSTEM) and "sigma_bar_regularized" not in e
        assert e["rkhs_norm"][0] == pytest.approx(
            2.0 * e["mu_norm"][0], rel=1e-12
        )  # relative: B = 2 ||mu||_k
        assert e["min_consistent_rkhs_norm"][0] <= e["rkhs_norm"][0]
        eb = e["eta"][0] * e["sigma_bar"]["upper"][0]
        assert e["error_bound"] == pytest.approx(eb, rel=1e-12)
        assert m["error_bound"][int(i) - 1] == e["error_bound"], "the certificate uses the uniform bound"
        assert m["rho_bar"][int(i) - 1] == e["sigma_bar"]["upper"][0], "rho_bar is the proven sigma_bar"
    assert m["error_bound"][0] is None
    assert "f_2 is a polynomial but its kernel is a pure SE kernel" in err  # maglev: docs/theory.md
    assert u["polynomial_drift_warning"] == [2, 3]  # both maglev drifts met the pure SE kernel
    assert "probability: uniform (energy)" in stdout


def test_sigma_bar_and_mu_norm_are_those_of_the_saved_posterior(run):
    """The proven ``sigma_bar`` is above the run's own posterior std at dense points (and the sampled value
    below it); ``||mu||_k = sqrt(alpha^T K alpha)`` of the saved GP."""
    run_dir, _, _ = run
    u = _metrics(run_dir)["uniform_bounds"]["per_subsystem"]
    rig = _load("_uniform_structure", REPO / "examples" / "structure_only.py").maglev_structure()
    for i in (2, 3):
        gp = DriftGP.load(run_dir / "model" / f"gp_f{i}.pt")
        post = gp.posterior
        g = torch.Generator().manual_seed(i)
        lo, hi = (b.to(torch.float64) for b in rig.subsystem_box(i))
        x = lo + (hi - lo) * torch.rand(20_000, lo.numel(), generator=g, dtype=torch.float64)
        dense = float(post.std(x).max())
        s = u[str(i)]["sigma_bar"]
        assert s["lower"][0] <= s["upper"][0] and dense <= s["upper"][0] * (1 + 1e-9), (i, dense, s)
        k = SEKernel(tuple(post.lengthscales[0].tolist()), float(post.signal_variance[0])).train_matrix(
            post.train_x
        )
        a = post.alpha[0]
        # two float64 solves of an ill-conditioned K + lambda I (cond ~ 1e11 here) agree to round-off
        assert u[str(i)]["mu_norm"][0] == pytest.approx(math.sqrt(float(a @ k @ a)), rel=1e-4)


def test_provenance_is_proven_with_its_assumptions(run):
    run_dir, _, _ = run
    p = _metrics(run_dir)["provenance"]
    assert p["error_bound"] == "proven" and p["rho_bar"] == "proven"
    a = p["assumptions"]
    assert a["true_drifts"] is False
    ua = a["uniform"]
    assert ua["noise_model"] == {"gaussian_std": 0.01} and ua["delta"] == 1e-3
    assert "data-dependent" in ua["rkhs_norm_choice"] and "squared exponential" in ua["kernel"]
    assert sorted(ua["rkhs_norm"]) == ["2", "3"] and len(ua["rkhs_norm"]["3"]) == 1
    # every constant is proven: the data-only bounds, the proven sigma_bar, the proven L_psi and L_phi, and the
    # tubes' round-off (psi of GP means and a zero drift: its float evaluation bounded on X)
    assert p["tube_roundoff"] == "proven" and a["tube_roundoff"]["status"] == "proven"
    assert p["summary"].startswith("proven, given:"), p["summary"]


def test_the_tubes_and_the_region_use_the_uniform_bounds(run):
    run_dir, _, _ = run
    m = _metrics(run_dir)
    assert m["certified_set_detail"]["error_bounds"] == m["error_bound"]
    assert m["region_detail"]["error_bounds"] == m["error_bound"]
    assert m["mc_probability"]["samples"] == 0 and "skipped" in m and "monte_carlo" not in m["skipped"]


def test_the_coverage_scan_reproduces_the_run_at_its_own_B(run):
    run_dir, stdout, _ = run
    m = _metrics(run_dir)
    rows = m["uniform_coverage"]
    assert [r["relative"] for r in rows] == [1.0, 2.0, 4.0]
    assert all(set(r) == set(SCHEMA.UNIFORM_COVERAGE) for r in rows)
    at_2 = rows[1]
    assert at_2["error_bound"][0] is None
    assert at_2["error_bound"][1:] == pytest.approx(m["error_bound"][1:], rel=1e-12)
    assert at_2["certified"] == m["certified_set"]["certified"], "same B, same states: the same certificate"
    eb = [r["error_bound"][2] for r in rows]
    assert eb[0] < eb[1] < eb[2], "a larger B, a larger bound"
    assert [r["certified"] for r in rows] == sorted((r["certified"] for r in rows), reverse=True)
    assert (run_dir / "figures" / "uniform_coverage.png").stat().st_size > 1000
    ea = read_tensorboard(run_dir / "tb")
    steps = [e.step for e in ea.Scalars("uniform_coverage/volume_fraction_lower")]
    assert steps == [100, 200, 400]
    rec = m["uniform_bounds"]
    ebs, bad = scan_error_bounds(rec, 2.0, 3)
    assert bad == [] and ebs == at_2["error_bound"]
    low = min(e["min_consistent_rkhs_norm"][0] / e["mu_norm"][0] for e in rec["per_subsystem"].values())
    ebs, bad = scan_error_bounds(rec, 0.5 * low, 3)
    assert ebs == [None, None, None] and bad, "below the smallest consistent B the data falsify it"


def test_a_uniform_run_is_inspected_and_reused(run, tmp_path, capsys):
    run_dir, _, _ = run
    assert cli.main(["inspect", str(run_dir)]) == 0
    capsys.readouterr()
    child = simulate_run(run_dir, ["sim.pairs=2"], out_dir=tmp_path, progress=False, log=lambda m: None)
    m = _metrics(run_dir)
    for key in ("error_bound", "rho_bar", "uniform_bounds", "uniform_coverage", "provenance"):
        assert child.metrics[key] == m[key], key
    # another coverage scan certifies again with the parent's bounds (its rows at the same B are the parent's)
    logs: list[str] = []
    scan = simulate_run(
        run_dir, ["sim.pairs=2", "bounds.uniform.coverage_scan=[2.0, 3.0]"], out_dir=tmp_path / "scan",
        progress=False, log=logs.append,
    )  # fmt: skip
    assert any("bounds.uniform.coverage_scan changed" in line for line in logs)
    rows = scan.metrics["uniform_coverage"]
    assert [r["relative"] for r in rows] == [2.0, 3.0] and rows[0] == m["uniform_coverage"][1]
    assert scan.metrics["uniform_bounds"] == m["uniform_bounds"]
    with pytest.raises(ConfigError, match="bounds.uniform.delta"):
        simulate_run(run_dir, ["bounds.uniform.delta=0.01"], out_dir=tmp_path / "no", progress=False)


def test_a_spent_sigma_bar_budget_uses_the_current_upper_bound_and_says_so(tmp_path):
    rc, stdout, err = run_cli(
        CONFIG, tmp_path, *SMALL, "bounds.uniform.max_boxes=1", "bounds.uniform.coverage_scan=[]", "name=budget"
    )  # fmt: skip
    assert rc == 0, err
    s = _metrics(printed_run_dir(stdout))["uniform_bounds"]["per_subsystem"]["3"]["sigma_bar"]
    assert s["converged"] is False and s["upper"][0] > s["lower"][0]
    assert "sigma_bar budget spent for output(s) [1]" in err


# ------------------------------------------------------------------------------------ a falsified B
def test_a_falsified_rkhs_norm_is_exit_2_and_the_folder_is_marked_failed(tmp_path):
    rc, _, err = run_cli(
        CONFIG, tmp_path, *SMALL, "bounds.uniform.rkhs_norm={absolute: 0.01}", "name=falsified"
    )
    assert rc == 2, err
    assert "bounds.uniform.rkhs_norm" in err and "min_consistent_rkhs_norm = " in err, err
    (folder,) = tmp_path.iterdir()
    status = json.loads((folder / "run_status.json").read_text())
    assert status["state"] == "failed" and "FalsifiedBoundError" in status["error"]
    assert not (folder / "metrics.json").exists()
    assert cli.main(["inspect", str(folder)]) == 1


def test_the_coverage_scan_with_local_bounds_reproduces_the_run(tmp_path):
    """With the ball's bound over its enclosure and the map along the tubes (a maglev run large enough for a
    terminal ball), the scan's row at the run's own ``B`` is the run's certified set: the same ball bounds, the
    same states certified, the same count by the map; a larger ``B`` widens the ball's bound."""
    from helpers import CONFIGS as RUN_CONFIGS
    from helpers import SMALL as RUN_SMALL

    keep = ("data.samples", "sim.families", "sim.pairs", "sim.t_final", "output.")
    small = [o for o in RUN_SMALL if not o.startswith(keep)]
    rc, stdout, err = run_cli(
        RUN_CONFIGS / "maglev_auto.yaml", tmp_path, *small, "data.samples=150", "sim.families=[uniform]",
        "sim.pairs=2", "sim.t_final=0.2", "bounds.target_probability=null", "output.figures=false",
        "output.tensorboard=false", "certify.states=300", "certify.reference_states=20",
        "bounds.uniform={noise: {gaussian_std: 0.01}, delta: 1.0e-3, rkhs_norm: {relative: 2.0}, "
        "coverage_scan: [2.0, 4.0]}",
        "certify.local_bounds.along_tubes.max_cells=64", "certify.local_bounds.along_tubes.min_cells=16",
        "certify.local_bounds.along_tubes.max_boxes=2048",
    )  # fmt: skip
    assert rc == 0, err
    m = _metrics(printed_run_dir(stdout))
    detail = m["certified_set_detail"]
    assert m["region"]["certified"] and m["region_detail"]["error_bounds_scope"] == "ball"
    assert detail["error_map"] is not None and "along_tubes" in detail["local_bounds"]["certified_by"]
    own, wide = m["uniform_coverage"]
    assert all(set(r) == set(SCHEMA.UNIFORM_COVERAGE) for r in (own, wide))
    assert own["certified"] == m["certified_set"]["certified"]
    assert own["along_tubes"] == detail["local_bounds"]["certified_by"]["along_tubes"]
    assert own["ball_error_bounds"][0] is None and m["region_detail"]["error_bounds"][0] is None  # f_1 known
    assert own["ball_error_bounds"][1:] == pytest.approx(m["region_detail"]["error_bounds"][1:], rel=1e-12)
    assert wide["ball_error_bounds"][2] > own["ball_error_bounds"][2]
    assert wide["certified_but_left"] == 0 and wide["certified"] <= own["certified"]
