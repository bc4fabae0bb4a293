"""``isps-torch simulate`` / :func:`isps_torch.load_run`: a finished run reused without refitting.

The runs use the goldens' small settings (``tests/goldens/make_goldens.py``) on the user-system example (a GP
fit, automatic gains, the Monte Carlo inverse): a few seconds each.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isps_torch import cli, load_run
from isps_torch.experiment import load as reuse
from isps_torch.experiment.config import load_config
from isps_torch.experiment.run_records import VOLATILE_KEYS, comparable_metrics
from isps_torch.experiment.runner import run_experiment

_SPEC = importlib.util.spec_from_file_location(
    "make_goldens", Path(__file__).resolve().parent / "goldens" / "make_goldens.py"
)
goldens = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(goldens)

CASE = "user_system_example"
#: what the reusing run changes: more pairs, other families, another horizon and save grid
NEW_SIM = ["sim.pairs=10", "sim.families=[near,input]", "sim.t_final=0.3", "sim.save_every=3"]
#: what differs between a reused run and the full run of the same config (timings and the parent link;
#: and the SHA-256 of each folder's own records)
VOLATILE = (*VOLATILE_KEYS, "parent")


def _full_run(out_dir: Path, *extra: str):
    cfg = load_config(goldens.CONFIGS / f"{CASE}.yaml", [*goldens.overrides(CASE, out_dir), *extra])
    return run_experiment(cfg, progress=False, log=lambda msg: None, config_path="configs/x.yaml")


def _cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def _strip(m: dict) -> dict:
    return comparable_metrics(m, VOLATILE)


@pytest.fixture(scope="module")
def parent(tmp_path_factory) -> Path:
    """A finished small run (the parent of the reusing runs)."""
    return _full_run(tmp_path_factory.mktemp("parent")).run_dir


def _no_fitting(monkeypatch):
    """Make every fitting and estimating function of the stages fail: a reused run must call none."""

    def boom(*args, **kwargs):
        raise AssertionError("a reused run must not fit or estimate anything")

    from isps_torch.experiment.stages import collect_data, error_bounds, models, synthesize

    for mod, name in [
        (models, "fit_drift_gp"),
        (collect_data, "collect_data"),
        (error_bounds, "max_posterior_std"),
        (error_bounds, "monte_carlo_inverse"),
        (error_bounds, "monte_carlo_probability"),
        (synthesize, "auto_gains"),
        (synthesize, "estimate_psi_lipschitz"),
    ]:
        monkeypatch.setattr(mod, name, boom)


def test_simulate_equals_a_full_run_and_refits_nothing(parent, tmp_path, monkeypatch):
    """The reused run's metrics.json and closeness.npz equal a full run's with the same config and seed."""
    full = _full_run(tmp_path / "full", *NEW_SIM)
    _no_fitting(monkeypatch)
    sets = [a for s in NEW_SIM for a in ("--set", s)]
    rc, out, err = _cli("simulate", str(parent), *sets, "--out", str(tmp_path / "reused"), "--no-progress")
    assert rc == 0, err
    child = Path(out.strip().splitlines()[-1].removeprefix("run folder: "))
    assert child.parent == tmp_path / "reused"
    m_child = json.loads((child / "metrics.json").read_text())
    assert _strip(m_child) == _strip(full.metrics)
    with np.load(child / "closeness.npz") as a, np.load(full.run_dir / "closeness.npz") as b:
        assert a.files == b.files
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # the parent link, in metrics.json and run_status.json; the timings say no GP was fitted
    assert m_child["parent"]["run_dir"] == str(parent) and m_child["parent"]["gp_fit"] is False
    status = json.loads((child / "run_status.json").read_text())
    assert status["state"] == "complete" and status["parent"] == m_child["parent"]
    t = m_child["timings_s"]
    assert t["gp_fit"] == 0.0 and "load_parent" in t and not any(k.startswith("gp_fit_f") for k in t)
    assert "rho_bar" not in t and "monte_carlo" not in t
    # the new folder is itself a complete, reusable run
    assert load_run(child).certificate == load_run(parent).certificate


def test_certify_keys_run_the_certify_stage_again_and_equal_a_full_run(parent, tmp_path, monkeypatch):
    """A certify.* override certifies again with the parent's data, models, bounds and controller: the reused
    run's metrics equal a full run's with the same config, and nothing is refitted."""
    new = ["certify.enabled=true", "certify.states=60", "certify.reference_states=6"]
    full = _full_run(tmp_path / "full", *new)
    _no_fitting(monkeypatch)
    sets = [a for s in new for a in ("--set", s)]
    rc, out, err = _cli("simulate", str(parent), *sets, "--out", str(tmp_path / "reused"), "--no-progress")
    assert rc == 0, err
    assert "certify: the stage runs again (certify.* changed)" in err
    child = Path(out.strip().splitlines()[-1].removeprefix("run folder: "))
    m_child = json.loads((child / "metrics.json").read_text())
    assert m_child["certified_set"]["states"] == 60
    assert _strip(m_child) == _strip(full.metrics)


def test_simulate_refuses_keys_outside_sim_and_output(parent):
    for key in ("gp.restarts=2", "model=exact", "controller.gains=[2, 3]", "seed=1", "sim=3"):
        rc, _, err = _cli("simulate", str(parent), "--set", key, "--no-progress")
        assert rc == 2, (key, err)
        assert f"--set {key.split('=')[0]}:" in err and "only sim.*, certify.* and output.*" in err


def test_simulate_refuses_an_unfinished_run(parent, tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    for p in parent.iterdir():
        if p.is_file() and p.name != "metrics.json":
            (broken / p.name).write_bytes(p.read_bytes())
    rc, _, err = _cli("simulate", str(broken), "--no-progress")
    assert rc == 2 and "no metrics.json" in err and "incomplete" in err
    with pytest.raises(reuse.RunFolderError, match="no metrics.json"):
        load_run(broken)
    rc, _, err = _cli("simulate", str(tmp_path / "nothing_here"), "--no-progress")
    assert rc == 2 and "no such run folder" in err


def test_load_run_in_a_fresh_process_simulates_a_shard(parent):
    """What a worker does: load the run, draw all pairs, integrate a subset; equals the parent's columns."""
    code = f"""
import json, sys, numpy as np, torch
from isps_torch import load_run
from isps_torch.experiment.stages import StageContext, draw_pairs, integrate_pairs
from isps_torch.sim.rk4 import save_indices
run = load_run({str(parent)!r})
cfg = run.config
ctx = StageContext(cfg=cfg, system=run.system, progress=False)
drawn = draw_pairs(ctx, run.stages.certify)
shard = drawn.pairs.subset(slice(3, 9))
out = integrate_pairs(cfg.sim, run.system, run.controller, shard, drawn.v_hat)
np.save(sys.argv[1], out.closeness[save_indices(out.steps, cfg.sim.save_every)].numpy())
print(json.dumps({{"k": run.certificate.k, "gains": list(run.stages.control.gains)}}))
"""
    target = parent.parent / "shard.npy"
    proc = subprocess.run(
        [sys.executable, "-c", code, str(target)], capture_output=True, text=True, timeout=300, check=False
    )
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    m = json.loads((parent / "metrics.json").read_text())
    assert info["k"] == m["k"] and info["gains"] == m["gains"]
    with np.load(parent / "closeness.npz") as z:
        np.testing.assert_array_equal(np.load(target), z["closeness"][:, 3:9])
