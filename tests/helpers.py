"""Shared pieces of the end-to-end tests: ONE small-settings list for full runs, the CLI in this process, the
run folder read back the way a user would (``docs/reference/run-folder.md``).

The sweep tests' tiny runs are in ``sweep_helpers.py``; the docs and gallery use the gallery's own small settings
(``examples/gallery/_small.py``), which the pages show.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
from pathlib import Path

import numpy as np
import yaml

from isps_torch import cli

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

#: Small settings shared by every run here (a few seconds each on two cores).
SMALL = [
    "data.samples=60",
    "gp.restarts=1",
    "bounds.samples=3000",
    "bounds.rho_bar.starts=128",
    "bounds.rho_bar.ascent_steps=5",
    "controller.lipschitz.samples=128",
    "controller.lipschitz.ascent_steps=3",
    "sim.pairs=12",
    "sim.save_every=1",  # closeness.npz then holds the full grid, which TensorBoard also gets (T <= 500)
    "certify.states=300",  # the certified set by tubes, small: 300 states, 30 of them simulated
    "certify.reference_states=30",
]

#: Tinier still, for properties that hold at any size (repeatability, sweeps, shards, report layout): a
#: maglev_auto run of about 2 s once a process is warm: few data, one restart, a short horizon.
TINY = [
    "data.samples=30",
    "gp.restarts=1",
    "gp.max_iter=30",
    "bounds.samples=2000",
    "bounds.rho_bar.starts=32",
    "bounds.rho_bar.ascent_steps=2",
    "controller.lipschitz.samples=32",
    "controller.lipschitz.ascent_steps=1",
    "sim.pairs=4",
    "sim.t_final=0.2",
    "sim.save_every=5",
    "certify.states=100",
    "certify.reference_states=10",
    "output.figures=false",
]

#: The one small ``maglev_auto`` run that several modules read (``shared_maglev_run`` in ``conftest.py``, built
#: once per test session): every pair family, 4 pairs each; the certified set on 800 states (160 simulated) and
#: the region with a finer Lipschitz sample, a 2 s horizon, figures and TensorBoard. Tests that need another
#: setting run their own.
SHARED_MAGLEV = [
    *SMALL,
    "sim.t_final=2.0",
    "sim.pairs=36",
    "sim.families=[uniform,near,input,region,region_near,region_input,certified,certified_near,certified_input]",
    "certify.states=800",
    "certify.reference_states=160",
    "region.lipschitz_samples=512",
    "output.figures=true",
]

#: The keys others rely on (``docs/reference/run-folder.md``).
METRICS_KEYS = {
    "system",
    "h",
    "n",
    "gains",
    "gain_conditions_ok",
    "k",
    "c_tilde",
    "c_paper",
    "c_corrected",
    "rho_bar",
    "error_bound",
    "mc_probability",
    "pairs",
    "final_closeness_max",
    "violations",
    "status_counts",
    "timings_s",
    "certified",
}
STATUSES = {"ok", "left_box", "non_finite"}


# ---------------------------------------------------------------------------------------------- helpers
def _reject_constant(name: str):
    raise ValueError(f"metrics.json is not strict JSON: it holds {name}")


def load_strict_json(path: Path) -> dict:
    """``json.loads`` that refuses ``NaN``, ``Infinity`` and ``-Infinity`` (``docs/reference/run-folder.md``:
    strict JSON)."""
    return json.loads(path.read_text(), parse_constant=_reject_constant)


def run_cli(config: str | Path, out_dir: Path, *overrides: str) -> tuple[int, str, str]:
    """``isps-torch run CONFIG --no-progress --set output.dir=OUT --set ...`` in this process."""
    argv = ["run", str(config), "--no-progress", "--set", f"output.dir={out_dir}"]
    for o in overrides:
        argv += ["--set", o]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


def run_cli_simulate(parent: str | Path, out_dir: Path, *overrides: str) -> tuple[int, str, str]:
    """``isps-torch simulate PARENT --no-progress --out OUT --set ...`` in this process (a finished run reused)."""
    argv = ["simulate", str(parent), "--no-progress", "--out", str(out_dir)]
    for o in overrides:
        argv += ["--set", o]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


def printed_run_dir(stdout: str) -> Path:
    """The run folder that the CLI printed (``run folder: PATH``, the summary's last line)."""
    found = re.findall(r"^run folder: (.+)$", stdout, flags=re.M)
    assert found, f"the CLI did not print the run folder:\n{stdout}"
    return Path(found[-1].strip())


def read_tensorboard(log_dir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    sizes = {k: 0 for k in ("scalars", "images", "histograms", "tensors", "compressedHistograms", "audio")}
    ea = EventAccumulator(str(log_dir), size_guidance=sizes)
    ea.Reload()
    return ea


def check_run_folder(run_dir: Path, *, model: str = "gp") -> dict:
    """Every file of the run-folder reference (``docs/reference/run-folder.md``) in ``run_dir``; returns the
    parsed metrics."""
    assert run_dir.is_dir()
    # --- the resolved config
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert cfg["output"]["dir"] == str(run_dir.parent)
    assert cfg["model"] == model
    t_final, dt = cfg["sim"]["t_final"], cfg["sim"]["dt"]
    n_cfg = len(cfg["sim"]["initial_states"])

    # --- metrics.json: strict JSON, all keys
    m = load_strict_json(run_dir / "metrics.json")
    assert METRICS_KEYS <= set(m), f"missing metrics keys: {sorted(METRICS_KEYS - set(m))}"
    h, n = m["h"], m["n"]
    assert len(m["gains"]) == h and len(m["rho_bar"]) == h and len(m["error_bound"]) == h
    assert {"lower", "upper", "confidence", "samples"} <= set(m["mc_probability"])
    assert 0.0 <= m["mc_probability"]["lower"] <= m["mc_probability"]["upper"] <= 1.0
    assert {"paper", "corrected"} <= set(m["violations"])
    assert m["pairs"] == n_cfg + cfg["sim"]["pairs"]
    assert sum(m["status_counts"][s] for s in STATUSES) == m["pairs"]
    assert isinstance(m["certified"], bool) and isinstance(m["gain_conditions_ok"], bool)
    assert m["certified"] == (m["k"] is not None and m["k"] > 0)
    if not m["certified"]:  # no certificate: infinite bounds are reported as null, never NaN or negative
        assert m["c_paper"] is None and m["c_corrected"] is None
    assert m["timings_s"]["total"] >= 0
    unknown = [b is not None for b in m["error_bound"]]
    # the float64 round-off of each fitted mean, and a warning wherever it is >= 1 % of the error bound
    assert isinstance(m["gp_roundoff_warnings"], list)
    if model == "gp":
        for i, r in m["gp_mean_roundoff"].items():
            assert len(r) == n and all(0.0 < v < float("inf") for v in r)
            b = m["error_bound"][int(i) - 1]
            assert any(f"f_{i}:" in w for w in m["gp_roundoff_warnings"]) == (
                b is not None and max(r) > 0.01 * b
            )

    # --- closeness.npz: (T,) time grid with 0 and t_final; (T, pairs) columns, config pairs first
    with np.load(run_dir / "closeness.npz") as z:
        t = z["t"]
        T = int(round(t_final / dt)) + 1
        assert t.shape == (T,), "save_every = 1 keeps the whole grid"
        assert t[0] == 0.0 and math.isclose(t[-1], t_final, rel_tol=0, abs_tol=1e-12)
        assert np.all(np.diff(t) > 0)
        for key in ("closeness", "bound_paper", "bound_corrected"):
            assert z[key].shape == (T, m["pairs"]), key
        family, status = z["family"], z["status"]
        assert family.shape == status.shape == (m["pairs"],)
        assert list(family[:n_cfg]) == ["config"] * n_cfg
        assert set(family[n_cfg:]) <= {
            "uniform", "near", "input", "region", "region_near", "region_input",
            "certified", "certified_near", "certified_input",
        }  # fmt: skip
        assert set(status) <= STATUSES
        for s in STATUSES:
            assert int((status == s).sum()) == m["status_counts"][s]
        closeness = z["closeness"]
        for p, info in enumerate(m["config_pairs"]):
            assert info["status"] == status[p]
            assert math.isclose(info["d0"], float(closeness[0, p]), rel_tol=1e-12)
        bound_corrected = z["bound_corrected"]
        if m["certified"]:  # the corrected bound starts at d0 (it is sqrt(d0^2) at t = 0)
            d0 = closeness[0]
            fin = np.isfinite(d0)
            np.testing.assert_allclose(bound_corrected[0, fin], d0[fin], rtol=1e-9, atol=1e-12)
        else:
            assert np.isposinf(bound_corrected).all() and np.isposinf(z["bound_paper"]).all()
        finite_counts = np.isfinite(closeness).sum(axis=0)

    # --- dataset.npz: the training data of each unknown subsystem
    with np.load(run_dir / "dataset.npz") as ds:
        expected = set()
        for i in range(1, h + 1):
            if not unknown[i - 1]:
                continue
            expected |= {f"inputs_{i}", f"targets_{i}"}
            N = cfg["data"]["samples"]
            assert ds[f"inputs_{i}"].shape == (N, i * n)
            assert ds[f"targets_{i}"].shape == (N, n)
            assert np.isfinite(ds[f"inputs_{i}"]).all() and np.isfinite(ds[f"targets_{i}"]).all()
        assert expected <= set(ds.files)

        # --- the trained models: loadable, trained on exactly that data
        if model == "gp":
            from isps_torch.gp import DriftGP

            for i in range(1, h + 1):
                if unknown[i - 1]:
                    gp = DriftGP.load(run_dir / "model" / f"gp_f{i}.pt")
                    np.testing.assert_array_equal(gp.train_x.numpy(), ds[f"inputs_{i}"])
                    np.testing.assert_array_equal(gp.train_y.numpy().reshape(N, n), ds[f"targets_{i}"])
        else:
            assert not (run_dir / "model").exists() or not any((run_dir / "model").iterdir())

    # --- figures
    pngs = sorted(p.name for p in (run_dir / "figures").glob("*.png"))
    assert {"closeness_envelope.png", "violations.png"} <= set(pngs)
    for p in range(n_cfg):
        assert {f"states_pair{p}.png", f"closeness_pair{p}.png"} <= set(pngs)
    for f in (run_dir / "figures").glob("*.png"):
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # --- TensorBoard: closeness and bounds against the time grid (all T steps: T <= 500 points)
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    ea = read_tensorboard(run_dir / "tb")
    scalars = set(ea.Tags()["scalars"])
    ok = m["status_counts"]["ok"]
    summary_tags = ["closeness/median", "closeness/max", "time/t"]
    if m["certified"]:
        summary_tags += ["bound/paper_min", "bound/corrected_min"]
    if ok:  # summaries are over the pairs with status ok only (a bad trajectory never poisons them)
        for tag in summary_tags:
            assert tag in scalars, tag
            events = ea.Scalars(tag)
            assert [e.step for e in events] == list(range(T)), tag
    for p in range(n_cfg):
        events = ea.Scalars(f"pair_{p}/closeness")
        assert len(events) == finite_counts[p]  # the non-finite tail of a failed pair is skipped, not NaN
        assert all(math.isfinite(e.value) for e in events)
        if m["certified"]:
            for name in ("bound_paper", "bound_corrected"):
                assert len(ea.Scalars(f"pair_{p}/{name}")) == T
    assert "certificate/k" in scalars or m["k"] is None
    assert any(tag.startswith("figures/") for tag in ea.Tags()["images"])
    assert not list(run_dir.rglob(".*.tmp")), "no unfinished temporary files in a complete run"
    return m
