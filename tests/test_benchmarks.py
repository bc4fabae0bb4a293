"""The benchmark scripts keep working as the package changes (their measurements run outside the suite).

Each script parses its options and imports what it needs (``--help``); the pieces that tabulate results
(``bench_design.py --from-json``, ``bench_region_pairs.py``'s rows) and the sweep benchmark's use of the worker
pool are exercised on small synthetic inputs.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("_"))


def _load(name: str):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_benchmark_script_parses_its_options(script):
    out = subprocess.run(
        [sys.executable, str(script), "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "usage:" in out.stdout


def test_sweep_benchmark_starts_a_local_worker():
    assert _load("bench_sweep").local_worker_start() > 0


def _row(source, seed, c, setting=()):
    return {
        "case": "maglev_auto", "source": source, "samples": 200, "seed": seed, "N": {"2": 200, "3": 200},
        "rho_bar_norm": {"2": 0.001, "3": 0.01}, "error_bound": [None, 0.001, 0.005], "k": 1.0,
        "c_corrected": c, "design_s": 0.01, "fit_s": 1.0, "overrides": list(setting), "wall_s": 1.0,
    }  # fmt: skip


def test_design_pieces_tabulate_together_with_the_targets_recomputed(tmp_path):
    bench = _load("bench_design")
    piece = {"command": "python benchmarks/bench_design.py A", "date": "2026-12-17", "machine": {"cpus": 2},
             "torch": "2", "wall_s": 10.0, "design_vs_fit": {}}  # fmt: skip
    a = {
        **piece,
        "rows": [_row("uniform", s, 0.02) for s in range(3)]
        + [_row("greedy_variance", s, 0.01) for s in range(3)],
    }
    noisy = ["data.noise_std=0.001"]
    b = {
        **piece,
        "command": "B",
        "rows": [_row("uniform", 0, None, noisy), _row("greedy_variance", 0, 0.001, noisy)],
    }
    paths = []
    for name, data in (("a", a), ("b", b)):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(data))
    out = tmp_path / "merged.json"
    assert bench.merge(paths, out) == 0
    merged = json.loads(out.read_text())
    assert merged["command"] == "python benchmarks/bench_design.py A; B" and merged["wall_s"] == 20.0
    assert set(merged["tables"]) == {"full", "summary", "c_ratio"}
    ratio = merged["tables"]["c_ratio"]["rows"]
    assert ratio[0][:2] == ["200", "—"] and ratio[0][-1] == "2.00×"
    assert ratio[1][1] == "data.noise_std=0.001" and ratio[1][3] == "∞" and "∞" in ratio[1][-1]
    assert any("N=200: median c uniform 0.02 / greedy 0.01 = 2.00x" in t for t in merged["targets"])
    summary = {tuple(r[1:4]): r for r in merged["tables"]["summary"]["rows"]}
    assert "∞" in summary[("uniform", "200/200", "data.noise_std=0.001")][6]
    with pytest.raises(SystemExit, match="--out"):
        bench.merge(paths, None)


def test_region_pairs_row_reads_a_run_folder(tmp_path):
    bench = _load("bench_region_pairs")
    region = {"certified": True, "why_none": None, "radius": 1.165, "r_inf": 0.0059, "r_X_bound": 1.226,
              "r_X_sampled": 1.251, "volume_fraction": [0.0063, 0.0106], "pairs": 10000, "exits": 0,
              "nonfinite": 0, "absolute_violations": 0, "corrected_violations": 0}  # fmt: skip
    metrics = {"region": region, "region_detail": {"input_deviation": 0.0}, "timings_s": {"total": 1639.0},
               "violations": {"by_family": {"region": {"paper": 28, "finite": 10000}}}}  # fmt: skip
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    cfg = {"name": "maglev_auto", "sim": {"pairs": 10000, "families": ["region"], "workers": None}}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    row, info = bench.row_of(tmp_path)
    assert len(row) == len(bench.COLUMNS)
    assert row[0] == "`maglev_auto`" and row[3] == "0.0059" and row[9].startswith("28 (of 10,000")
    assert info["command"].startswith("isps-torch run configs/maglev_auto.yaml --set sim.pairs=10000")
    metrics["region"] = {**region, "certified": False, "why_none": "r_inf >= r_X"}
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    with pytest.raises(SystemExit, match="no certified region"):
        bench.row_of(tmp_path)


def _sweep_results(ray: bool = True, equal: bool = True) -> dict:
    leg = {"wall_s": 80.0, "runs_s": 150.0, "start_latency_s": 4.0, "tail_s": 5.0}
    sweep = {"runs": 12, "axes": ["seed=0,1,2", "data.samples=50,100,150,200"],
             "overrides": ["sim.t_final=2.0", "sim.pairs=200", "output.figures=false"], "serial_s": 150.0,
             "local_1_worker": {**leg, "wall_s": 160.0}, "local_2_workers": leg, "local_1_worker_s": 160.0,
             "local_2_workers_s": 80.0, "ratio_local": 80 / 150, "ratio_local_vs_1_worker": 0.5,
             "local_equal_serial": equal}  # fmt: skip
    if ray:
        sweep.update(ray_init_s=5.0, ray_sweep_s=90.0, ratio_ray=0.6, ray_equal_local=equal,
                     ray_overhead_per_run_s=0.833, ray_task_roundtrip_s=0.0032)  # fmt: skip
    else:
        sweep["ray"] = "skipped: Ray is not installed"
    shards = {"pairs": 10001, "t_final": 20.0, "dt": 0.01, "chunk_size": 5001, "simulation_s": {"1": 564.0, "2": 316.0},
              "wall_s": {"1": 600.0, "2": 350.0}, "ratio_simulation": 316 / 564, "ratio_wall": 350 / 600,
              "equal_numbers": equal}  # fmt: skip
    return {"quick": False, "local_worker_start_s": 4.26, "shards": shards, "sweep": sweep}


def test_sweep_tables_say_each_ratio_and_whether_the_numbers_agree(tmp_path):
    bench = _load("bench_sweep")
    t = bench.tables(_sweep_results())
    assert set(t) == {"sweeps", "sweep_legs", "overheads"}
    rows = t["sweeps"]["rows"]
    assert rows[0][0].startswith("10,001 `manipulator_paper` pairs, 20 s horizon (2,000 steps)")
    assert rows[0][1:4] == ["1 worker: 564 s (simulation stage)", "316 s", "**0.56×** (run wall 0.58×)"]
    assert rows[0][-1] == "bitwise equal"
    assert "`sim.t_final=2.0`, `sim.pairs=200`" in rows[1][0] and rows[1][3] == "**0.50×**"
    assert rows[2][3] == "0.53×" and rows[3][2:4] == ["90 s", "0.60×"]
    assert [r[-1] for r in bench.tables(_sweep_results(equal=False))["sweeps"]["rows"]] == [
        "**differ**", "**metrics differ**", "**metrics differ**", "**differ**"]  # fmt: skip
    no_ray = bench.tables(_sweep_results(ray=False))
    assert no_ray["sweeps"]["rows"][-1][-1].startswith("skipped") and len(no_ray["overheads"]["rows"]) == 1
    # --from-json: prints the summary and rewrites the tables of a results file
    src = tmp_path / "raw.json"
    src.write_text(json.dumps({**_sweep_results(), "tables": {}}))
    assert bench.main(["--from-json", str(src), "--json", str(tmp_path / "out.json")]) == 0
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["tables"] == json.loads(json.dumps(t)) and out["shards"]["pairs"] == 10001


def test_an_incomplete_results_file_is_not_rendered(tmp_path):
    """A benchmark that writes after each item (``bench_sweep``) marks a stopped run ``complete: false``; the
    site refuses to show it as a result."""
    results = _load("_results")
    data = {"command": "python benchmarks/bench_sweep.py", "date": "2026-12-22", "machine": {"cpus": 2}}
    assert "Source (rerun)" in results.provenance({**data, "complete": True})
    assert "Meanwhile on the machine: a test." in results.provenance({**data, "load": "a test"})
    table = {"columns": ["a"], "rows": [["1"]]}
    (tmp_path / "partial.json").write_text(json.dumps({**data, "complete": False, "tables": {"t": table}}))
    with pytest.raises(ValueError, match="partial.json is incomplete"):
        results.load("partial", tmp_path)  # so neither a table nor its source nor a marker reads it
    for read in (lambda: results.render("partial", "t", results=tmp_path),
                 lambda: results.render("partial", "t", "bare", results=tmp_path),
                 lambda: results.source("partial", tmp_path),
                 lambda: results.lookup("partial", "/command", tmp_path)):  # fmt: skip
        with pytest.raises(ValueError, match="incomplete"):
            read()
    (tmp_path / "whole.json").write_text(json.dumps({**data, "complete": True, "tables": {"t": table}}))
    assert "| 1 |" in results.render("whole", "t", results=tmp_path)


def test_sweep_summary_of_a_run_stopped_before_its_ray_part(tmp_path, capsys):
    bench = _load("bench_sweep")
    res = _sweep_results()
    for key in ("ray_init_s", "ray_sweep_s", "ratio_ray", "ray_equal_local", "ray_overhead_per_run_s",
                "ray_task_roundtrip_s"):  # fmt: skip
        del res["sweep"][key]
    assert "Ray: not measured" in bench.summary(res)
    assert len(bench.tables(res)["sweeps"]["rows"]) == 3
    src = tmp_path / "partial.json"
    src.write_text(json.dumps({**res, "complete": False}))
    assert bench.main(["--from-json", str(src)]) == 0
    assert "incomplete" in capsys.readouterr().err


def test_sweep_results_file_is_refused_until_complete(tmp_path):
    """``bench_sweep`` writes after each item: the docs read the file only once the last item wrote it."""
    bench, results = _load("bench_sweep"), _load("_results")
    bench._write(tmp_path / "sweeps.json", _sweep_results(), ["--json", "sweeps.json"], complete=False)
    with pytest.raises(ValueError, match="incomplete"):
        results.render("sweeps", "sweeps", results=tmp_path)
    bench._write(tmp_path / "sweeps.json", _sweep_results(), ["--json", "sweeps.json"], complete=True)
    page = results.render("sweeps", "sweeps", results=tmp_path)
    assert "**0.56×**" in page and "by `python benchmarks/bench_sweep.py --json sweeps.json`" in page
    assert results.lookup("sweeps", "/shards/pairs", tmp_path) == 10001
