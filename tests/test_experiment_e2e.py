"""End-to-end runs of the case-study configs through the CLI, on small settings
(``docs/reference/run-folder.md``).

Each run writes into pytest's ``tmp_path`` (``--set output.dir=...``), never into the repository. The checks
read the run folder back the way a user would: ``config.yaml``, strict ``metrics.json``, ``closeness.npz``,
``dataset.npz``, ``figures/*.png``, the TensorBoard events and the saved GP models.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import (
    CONFIGS,
    SMALL,
    check_run_folder,
    load_strict_json,
    printed_run_dir,
    run_cli,
    run_cli_simulate,
)

from isps_torch import cli

#: Per case study: the horizon (<= 400 steps of the config's dt) and what else has to shrink.
CASES = {
    "maglev_paper": ["sim.t_final=0.4", "bounds.deterministic.samples=500"],
    "maglev_auto": ["sim.t_final=2.0"],
    "manipulator_paper": ["sim.t_final=2.0", "bounds.samples=4096"],  # a 25^4 grid in the config: 8^4 here
    "manipulator_auto": ["sim.t_final=2.0"],
}


# ------------------------------------------------------------------------------------ the case studies
@pytest.fixture(scope="module")
def case_runs(tmp_path_factory, request):
    """``get(name)``: the case study's run (once per module): ``(output dir, stdout, stderr)``. ``maglev_auto``
    is the session's shared run (``conftest.py``: CASES' settings, more pairs and certified states)."""
    done: dict[str, tuple[Path, str, str]] = {}

    def get(name: str) -> tuple[Path, str, str]:
        if name == "maglev_auto":
            return request.getfixturevalue("shared_maglev_run")
        if name not in done:
            out = tmp_path_factory.mktemp(f"runs_{name}")
            rc, stdout, stderr = run_cli(CONFIGS / f"{name}.yaml", out, *SMALL, *CASES[name])
            assert rc == 0, stderr
            done[name] = (out, stdout, stderr)
        return done[name]

    return get


@pytest.mark.parametrize("name", sorted(CASES))
def test_case_study_run_folder(case_runs, name):
    out, stdout, stderr = case_runs(name)
    run_dir = printed_run_dir(stdout)
    assert run_dir == out / name, "a fresh output dir: the run folder is <output.dir>/<name>"
    assert "Traceback" not in stderr
    m = check_run_folder(run_dir)
    system = name.split("_")[0]
    assert m["system"] == system
    assert (m["h"], m["n"]) == ((3, 1) if system == "maglev" else (2, 2))
    assert m["rho_bar"][0] is None and m["error_bound"][0] is None  # f_1 is known in both case studies
    assert all(r is not None and r > 0 for r in m["rho_bar"][1:])
    if name.endswith("_paper"):
        assert all(b == (0.00188 if system == "maglev" else 0.19) for b in m["error_bound"][1:])
    else:  # Monte Carlo inverse at the target probability
        assert m["mc_probability"]["lower"] >= 0.98


def test_manipulator_paper_gains_give_no_certificate(case_runs):
    """The paper's manipulator gains sit on the theorem's boundary: the check fails and k <= 0
    (``docs/case-studies.md``)."""
    name = "manipulator_paper"
    out, _, _ = case_runs(name)
    m = load_strict_json(out / name / "metrics.json")
    assert m["gains"] == [1.0, 2.5]
    assert m["gain_conditions_ok"] is False and m["certified"] is False
    assert m["k"] <= 0 and m["c_corrected"] is None and m["c_paper"] is None
    assert m["violations"]["paper"] == 0 and m["violations"]["corrected"] == 0  # infinite bounds


def test_maglev_paper_pair_leaves_xi3_positive(case_runs):
    """With the paper's gains, psi_2 < 0 away from xi_1 ~ 0, so xi_3 (the squared flux) is driven below 0
    within a few steps from the paper's two initial states (``docs/case-studies.md``): a status with its step,
    not a NaN."""
    name = "maglev_paper"
    out, _, _ = case_runs(name)
    m = load_strict_json(out / name / "metrics.json")
    assert m["gains"][:2] == [6.5, 9.71] and m["gains"][2] > 0  # lambda_3 from the theorem's condition
    pair = m["config_pairs"][0]
    assert pair["x"] == [1.5, 0.5, 7.0] and pair["x_prime"] == [2.5, -0.5, 2.0]
    assert pair["status"] in ("non_finite", "left_box")
    steps = [s for s in (pair["exit_step"], pair["nonfinite_step"]) if s is not None]
    assert steps and all(isinstance(s, int) for s in steps)
    assert 0 < min(steps) <= 20, "xi_3 crosses 0 within a few steps"
    if pair["status"] == "non_finite":
        assert pair["nonfinite_step"] is not None and pair["final_closeness"] is None
        assert pair["exit_step"] is not None and pair["exit_step"] <= pair["nonfinite_step"]
    with np.load(out / name / "closeness.npz") as z:
        assert z["status"][0] == pair["status"]
        first_bad = min(steps)
        assert np.isfinite(z["closeness"][:first_bad, 0]).all()  # finite before it failed


# ---------------------------------------------------------------------------------------------- falsification
def test_paper_bound_fails_corrected_bound_holds_maglev_auto(tmp_path, shared_maglev_run):
    """Near and input-perturbed pairs on maglev_auto: the paper's printed bound is exceeded, the corrected
    bound never is (``docs/theory.md``, "The two errors in the final bound").

    Why the paper's bound fails: it reads ``6 e^{-kt} d0^2 + 3|dv|^2/(ek) + 3 c~/(ek)``. At ``t = 0`` and for
    a near pair (``dv = 0``) that is ``6 d0^2 + c_paper``, which is *below* the true ``d(0) = d0`` whenever
    ``6 d0^2 + c_paper < d0`` -- i.e. for ``c_paper < d0 < 1/6`` roughly (``6 d0^2 < d0`` iff ``d0 < 1/6``).
    Near pairs with ``||delta||`` in ``[1e-4, 1e-3]`` of the box diagonal (about 0.002 to 0.022) have
    ``d0 ~ 0.003 .. 0.1`` in zeta coordinates, and this run's ``c_paper`` is ~2e-3, so nearly every near pair
    that stays in X violates it at t = 0 already; no dynamics are needed, which makes this robust. The
    corrected bound equals ``d0`` at ``t = 0`` and is a sound comparison-lemma bound afterwards.

    The pairs are simulated with the session's shared ``maglev_auto`` run (seed 0; its models, bounds and
    certificate reused, ``isps-torch simulate``): only the pairs differ.
    """
    _, parent_stdout, _ = shared_maglev_run
    # region_input keeps the parent's input deviation, so its certify stage is reused too
    sets = ["sim.t_final=1.0", "sim.save_every=10", "sim.pairs=30", "sim.families=[near, input, region_input]",
            "sim.near_scale=[1.0e-4, 1.0e-3]", "output.figures=false"]  # fmt: skip
    rc, stdout, stderr = run_cli_simulate(printed_run_dir(parent_stdout), tmp_path, *sets)
    assert rc == 0, stderr
    run_dir = printed_run_dir(stdout)
    m = load_strict_json(run_dir / "metrics.json")
    assert m["parent"]["gp_fit"] is False
    assert m["certified"] and m["violations"]["pairs_counted"] > 0
    assert m["violations"]["paper"] > 0
    assert m["violations"]["corrected"] == 0
    assert m["violations"]["by_family"]["near"]["paper"] > 0
    with np.load(run_dir / "closeness.npz") as z:
        ok_near = (z["family"] == "near") & (z["status"] == "ok")
        d0 = z["closeness"][0]
        c_paper = m["c_paper"]
        # the mechanism: where 6 d0^2 + c_paper < d0, the paper's bound is already exceeded at t = 0
        below = ok_near & (6 * d0**2 + c_paper < d0)
        assert below.any()
        assert (z["bound_paper"][0, below] < d0[below]).all()
        assert z["exceeds_paper"][below].all()
        assert not z["exceeds_corrected"][z["status"] == "ok"].any()


# ---------------------------------------------------------------------------------------------- options
def test_time_varying_v_hat(tmp_path, shared_maglev_run):
    """``sim.v_hat: {constant, amplitude, frequency}`` runs end to end and metrics say so (the session's shared
    ``maglev_auto`` run reused: a new input runs its certify stage again, on SMALL's states)."""
    _, parent_stdout, _ = shared_maglev_run
    rc, stdout, stderr = run_cli_simulate(
        printed_run_dir(parent_stdout),
        tmp_path,
        "sim.t_final=1.0",
        "sim.v_hat={constant: [200.0], amplitude: [5.0], frequency: 0.5}",
        # an input deviation of 5 widens r_inf past r_X (``docs/theory.md``, "The certified invariant
        # region"): no region, so no region pairs to ask for
        "sim.families=[uniform,near,input]",
        "sim.pairs=8",
        "certify.states=200",
        "certify.reference_states=10",
    )
    assert rc == 0, stderr
    run_dir = printed_run_dir(stdout)
    m = check_run_folder(run_dir)
    assert m["v_hat_time_varying"] is True
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert cfg["sim"]["v_hat"]["constant"] == [200.0] and cfg["sim"]["v_hat"]["amplitude"] == [5.0]
    with np.load(run_dir / "closeness.npz") as z:
        same_input = z["family"] != "input"  # both trajectories get the same v_hat(t): sup |dv| = 0
        assert (z["dv_inf"][same_input] == 0).all()
        assert (z["dv_inf"][~same_input] > 0).all()


@pytest.mark.parametrize("name", sorted(CASES))
def test_constant_v_hat_is_not_time_varying(case_runs, name):
    out, _, _ = case_runs(name)
    assert load_strict_json(out / name / "metrics.json")["v_hat_time_varying"] is False


def test_model_exact(tmp_path):
    """``model: exact``: mu = the true f_i, no GP; error bounds 0, c_tilde 0, probability 1."""
    rc, stdout, stderr = run_cli(
        CONFIGS / "maglev_auto.yaml",
        tmp_path,
        *SMALL,
        "sim.t_final=1.0",
        "model=exact",
        "bounds.target_probability=null",
    )
    assert rc == 0, stderr
    m = check_run_folder(printed_run_dir(stdout), model="exact")
    assert m["model"] == "exact"
    assert m["error_bound"] == [None, 0.0, 0.0]
    assert m["c_tilde"] == 0.0 and m["c_corrected"] == 0.0
    assert m["mc_probability"]["lower"] == 1.0 and m["mc_probability"]["upper"] == 1.0
    assert m["rho_bar"] == [None, None, None]
    assert m["violations"]["corrected"] == 0


def test_model_zero(tmp_path):
    """``model: zero``: mu = 0, the error bound from the Monte Carlo inverse (or a preset)."""
    rc, stdout, stderr = run_cli(
        CONFIGS / "maglev_auto.yaml",
        tmp_path,
        *SMALL,
        "sim.t_final=1.0",
        "model=zero",
        "sim.families=[uniform,near,input]",  # mu = 0: error bounds far too large for a region
    )
    assert rc == 0, stderr
    m = check_run_folder(printed_run_dir(stdout), model="zero")
    assert m["model"] == "zero" and m["rho_bar"] == [None, None, None]
    assert m["error_bound"][0] is None and all(b > 0 for b in m["error_bound"][1:])
    assert m["mc_probability"]["lower"] >= 0.98
    assert m["violations"]["corrected"] == 0


def test_model_zero_needs_an_error_bound(tmp_path, capsys):
    """``model: zero`` with neither ``bounds.error_bound`` nor ``bounds.target_probability``: exit 2."""
    rc = cli.main(
        [
            "run",
            str(CONFIGS / "maglev_auto.yaml"),
            "--no-progress",
            "--set",
            f"output.dir={tmp_path}",
            "--set",
            "model=zero",
            "--set",
            "bounds.target_probability=null",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "bounds.error_bound" in err and "bounds.target_probability" in err
    assert not list(tmp_path.rglob("metrics.json"))
