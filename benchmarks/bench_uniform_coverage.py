"""Coverage against the assumed RKHS-norm bound (``docs/theory.md``, model-error bounds from data alone): the
tube-certified share of ``X`` and the coverage of the stay-set for ``B / ||mu||_k`` in ``{1, 1.5, 2, 3, 4}``,
with the bounds proven from the data (``bounds.uniform``), beside the run with estimated constants (the Monte
Carlo inverse and the sampled maximum of ``||f_i - mu_i||``, the package's default).

    python benchmarks/bench_uniform_coverage.py [--cases maglev manipulator] [--max-seconds 300]
        [--runs RUN_DIR ...] [--baseline RUN_DIR ...] [--out benchmarks/results/uniform_coverage.json]

Cases (each one run, the scan reusing its states, controller and stay-set):

* ``maglev`` — ``configs/maglev_auto.yaml``, seed 4, ``bounds.uniform`` with ``noise.gaussian_std 0.01``,
  ``delta 1e-3``, ``rkhs_norm.relative 2.0``;
* ``manipulator`` — ``configs/manipulator_region.yaml``, seed 2, ``relative 1.5``, ``max_seconds`` per output
  (its ``N = 1000`` GP's proven ``sigma_bar`` converges in about a minute; when the budget runs out, the spent
  budget's bound is used);
* ``maglev_se_poly`` — ``maglev`` with ``gp.kernel: se_poly`` (the SE + polynomial kernel, whose RKHS holds
  maglev's polynomial drifts).

The ``kernel`` column is the run's ``gp.kernel`` (from ``provenance.assumptions.kernel``).

``--runs`` reads finished uniform runs instead of running them, ``--baseline`` adds rows of finished runs with
the estimated constants. Prints a Markdown table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import _results  # noqa: E402

COLUMNS = ["case", "kernel", "constants", "B / ||mu||_k", "e_bar", "certified share of X", "stay-set coverage",
           "certified but left X", "sigma_bar converged"]  # fmt: skip
SCAN = [1.0, 1.5, 2.0, 3.0, 4.0]
CASES = {
    "maglev": ("maglev_auto.yaml", 4, 2.0),
    "manipulator": ("manipulator_region.yaml", 2, 1.5),
    "maglev_se_poly": ("maglev_auto.yaml", 4, 2.0),
}


def overrides(case: str, max_seconds: float, out: Path) -> list[str]:
    """The ``--set`` overrides of a case's uniform run."""
    _, seed, c = CASES[case]
    uniform = (
        f"{{noise: {{gaussian_std: 0.01}}, delta: 1.0e-3, rkhs_norm: {{relative: {c}}}, "
        f"coverage_scan: {SCAN}, max_seconds: {max_seconds}}}"
    )
    kernel = ["gp.kernel=se_poly"] if case.endswith("_se_poly") else []
    return [f"seed={seed}", "bounds.target_probability=null", f"bounds.uniform={uniform}", f"output.dir={out}",
            f"name={case}_uniform", *kernel]  # fmt: skip


def run_case(case: str, max_seconds: float, out: Path) -> Path:
    from isps_torch.experiment.config import load_config  # noqa: PLC0415
    from isps_torch.experiment.runner import run_experiment  # noqa: PLC0415

    cfg = load_config(ROOT / "configs" / CASES[case][0], overrides(case, max_seconds, out))
    return run_experiment(cfg, progress=False).run_dir


def _interval(v) -> str:
    return "n/a" if v is None else f"[{v[0]:.4f}, {v[1]:.4f}]"


def _eb(v) -> str:
    return "(" + ", ".join(f"{e:.4g}" for e in v if e is not None) + ")"


def kernel_of(m: dict) -> str:
    """``gp.kernel`` of a run from its metrics (``provenance.assumptions.kernel``; older runs: SE)."""
    name = ((m.get("provenance") or {}).get("assumptions") or {}).get("kernel", {}).get("kernel", "")
    return "SE + polynomial" if "polynomial" in name else "SE"


def rows_of(run_dir: Path, baseline: bool = False) -> list[list]:
    """Rows of one finished run: its scan (uniform), or its own certified set (baseline)."""
    m = json.loads((Path(run_dir) / "metrics.json").read_text())
    case = m["system"]
    cs = m["certified_set"]
    kernel = kernel_of(m)
    if baseline or "uniform_bounds" not in m:
        how = "estimated (Monte Carlo inverse; tubes: sampled max x 1.1)"
        return [[case, kernel, how, "-", _eb(m["certified_set_detail"]["error_bounds"]), _interval(cs["volume_fraction"]),
                 _interval(cs["coverage"]), cs["certified_but_left"], "-"]]  # fmt: skip
    conv = all(e["sigma_bar"]["converged"] for e in m["uniform_bounds"]["per_subsystem"].values())
    local = m["certified_set_detail"].get("local_bounds")
    if not m.get("uniform_coverage"):  # no scan: the run's own certified set (with its local bounds, if any)
        rel = m["uniform_bounds"]["rkhs_norm"].get("relative", "-")
        how = "proven (uniform)"
        if local:
            ball = local.get("ball") or {}
            boxes = ", ".join(
                f"s={b['scale']:g}: {_eb(b['error_bounds'])}" for b in m["certified_set_detail"]["local_boxes"]
            )
            ball_eb = _eb(ball["error_bounds"]) if ball.get("used") else "not used"
            how += f"; local bounds: ball {ball_eb}" + (f", {boxes}" if boxes else "")
            emap = local.get("error_map") or {}
            if emap:
                cells = "; ".join(
                    f"f_{i}: {'x'.join(str(v) for v in e['shape'])} cells, median {e['median']:.3g}"
                    for i, e in emap.items()
                )
                by = (local.get("certified_by") or {}).get("along_tubes", 0)
                how += f"; along the tubes: {cells} ({by} states more)"
        return [[case, kernel, how, rel, _eb(m["certified_set_detail"]["error_bounds"]), _interval(cs["volume_fraction"]),
                 _interval(cs["coverage"]), cs["certified_but_left"], str(conv)]]  # fmt: skip
    rows = []
    for r in m.get("uniform_coverage", []):
        if r["falsified"]:
            rows.append([case, kernel, "proven (uniform)", r["relative"], "falsified: " + ", ".join(r["falsified"]),
                         "-", "-", "-", str(conv)])  # fmt: skip
            continue
        how = "proven (uniform)"
        if r.get("ball_error_bounds"):
            how += f"; local bounds: ball {_eb(r['ball_error_bounds'])}"
        if r.get("along_tubes") is not None:
            how += f"; along the tubes: {r['along_tubes']} states more"
        rows.append([case, kernel, how, r["relative"], _eb(r["error_bound"]), _interval(r["volume_fraction"]),
                     _interval(r["coverage"]), r["certified_but_left"], str(conv)])  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=["maglev", "manipulator"], choices=sorted(CASES))
    ap.add_argument("--max-seconds", type=float, default=300.0)
    ap.add_argument(
        "--runs", nargs="*", default=[], help="finished uniform runs (instead of running the cases)"
    )
    ap.add_argument("--baseline", nargs="*", default=[], help="finished runs with the estimated constants")
    ap.add_argument(
        "--append", action="store_true", help="keep the rows already in --out, add these after them"
    )
    ap.add_argument("--work", default=str(ROOT / "runs" / "bench_uniform_coverage"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "uniform_coverage.json"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    runs = [Path(r) for r in args.runs] or [
        run_case(c, args.max_seconds, Path(args.work)) for c in args.cases
    ]
    rows = [row for r in runs for row in rows_of(r)] + [
        row for r in args.baseline for row in rows_of(r, True)
    ]
    out = Path(args.out)
    if args.append and out.exists():
        rows = json.loads(out.read_text())["tables"]["coverage"]["rows"] + rows
    print("| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS))
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")
    command = "python benchmarks/bench_uniform_coverage.py " + " ".join(sys.argv[1:])
    data = _results.record(
        "uniform_coverage",
        command.strip(),
        {"coverage": {"columns": COLUMNS, "rows": rows}},
        wall_s=time.perf_counter() - t0,
        load="other engineers' jobs on the same 2 cores",
    )
    _results.write(out.stem, data, out.parent)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
