"""Command line: ``isps-torch run CONFIG [--set key=value ...]``, ``simulate RUN_DIR``, ``inspect RUN_DIR``.

``isps-torch simulate RUN_DIR [--set sim.KEY=V ...] [--out DIR]`` simulates new pairs with a finished run's
models, controller and certificate (no refit) into a new run folder that records its parent (``certify.*`` keys
certify again with the parent's models and bounds).
``isps-torch export RUN_DIR --out DIR [--no-aoti]`` writes its controller as artifacts that torch alone loads
(How-to: run the controller on a rig).

Exit status: 0 on success, 2 for a bad config or bad input (one clear message, no traceback): a data file that
fails its checks, or a run folder whose records are missing, damaged or edited (``simulate``, ``inspect``); 1
when the run itself failed (the run folder is then marked failed and has no ``metrics.json``). ``inspect``
exits 0 for a complete run, 1 for an incomplete or failed one, 2 for a damaged one (a truncated
``metrics.json`` included) and for a folder that holds run folders (named) rather than being one.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="isps-torch", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a config through the whole data path and write a run folder")
    r.add_argument("config", help="YAML config file (see configs/)")
    r.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set sim.pairs=2000 (repeatable; values are YAML)",
    )
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.add_argument("--debug", action="store_true", help="show the traceback of an unexpected error")
    from .experiment.shards import add_shard_arguments

    add_shard_arguments(r)  # --workers N [--backend ray] [--address ADDR]: sharded pairs
    i = sub.add_parser("inspect", help="say whether a run folder is complete, and summarize it")
    i.add_argument("run_dir")
    s = sub.add_parser(
        "simulate",
        help="simulate new pairs with a finished run's models, controller and certificate (no refit)",
    )
    s.add_argument("run_dir", help="a finished run folder (with metrics.json)")
    s.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change a sim.*, certify.* or output.* value or bounds.uniform.coverage_scan, e.g. --set "
        "sim.pairs=10000 (repeatable; a certify.* key or a scan runs the certify stage again; any other key: exit 2)",
    )
    s.add_argument("--out", default=None, help="where the new run folder goes (default: beside RUN_DIR)")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.add_argument("--debug", action="store_true", help="show the traceback of an unexpected error")
    e = sub.add_parser(
        "export",
        help="write a finished run's controller as artifacts loadable with torch alone (no isps_torch)",
    )
    e.add_argument("run_dir", help="a finished run folder (with metrics.json; its integrity is checked)")
    e.add_argument("--out", required=True, help="the output folder (controller.pt2, controller.json, ...)")
    e.add_argument("--no-aoti", action="store_true", help="skip the AOTInductor package (no C++ compilation)")
    rep = sub.add_parser("reproduce", help="run the case studies and write the reproduction report")
    rep.add_argument("--out", default="runs/reproduction.md")
    rep.add_argument("--quick", action="store_true", help="small settings (minutes, not the paper's sizes)")
    from .experiment.sweep.cli import add_sweep_parser

    add_sweep_parser(sub)
    return p


def _f(value, spec: str = ".6g") -> str:
    """``format(value, spec)``, or ``n/a`` for a value that is missing or not a number (``null`` in
    ``metrics.json``: an infinite or undefined value)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "n/a"
    return format(value, spec)


def _region_line(r: dict) -> str:
    """One line for the certified invariant region (``docs/theory.md#the-certified-invariant-region``) and its
    falsification counts."""
    if not r.get("certified"):
        return f"region: NONE ({r.get('why_none')})"
    vf = r.get("volume_fraction") or [None, None]
    counts = (
        f"{r.get('pairs')} region pairs: {r.get('exits')} exits, {r.get('nonfinite')} non-finite, "
        f"{r.get('absolute_violations')} absolute- and {r.get('corrected_violations')} corrected-bound violations"
    )
    return (
        f"region: radius = {_f(r.get('radius'), '.4g')}, r_inf = {_f(r.get('r_inf'), '.4g')}, r_X >= "
        f"{_f(r.get('r_X_bound'), '.4g')} (sampled {_f(r.get('r_X_sampled'), '.4g')}), volume fraction "
        f"[{_f(vf[0], '.3g')}, {_f(vf[1], '.3g')}]; {counts}"
    )


def _certified_set_line(c: dict) -> str:
    """One line for the tube-certified set: its volume, its coverage of the stay-set, its pair counts."""
    vf = c["volume_fraction"]
    line = f"certified set (tube): {c['certified']} of {c['states']} states, volume fraction [{vf[0]:.3g}, {vf[1]:.3g}]"
    if c["reference_states"]:
        cov = c["coverage"]
        cov_s = "n/a" if cov is None else f"[{cov[0]:.3f}, {cov[1]:.3f}]"
        line += (
            f"; coverage of the stay-set ({c['stayed']} of {c['reference_states']}) {cov_s}, "
            f"{c['certified_but_left']} certified but left X"
        )
    if c["pairs"]:
        line += (
            f"; {c['pairs']} certified pairs: {c['exits']} exits, {c['nonfinite']} non-finite, "
            f"{c['absolute_violations']} tube- and {c['corrected_violations']} corrected-bound violations"
        )
    return line


def _conditions(metrics: dict) -> str:
    """``hold`` or ``FAIL``: the gain conditions of Theorem 4.1 and ``G`` invertible on ``X``."""
    gain = metrics.get("input_gain") or {}
    if gain and not gain.get("invertible", True):
        return f"FAIL (G is singular in X: {gain.get('why')})"
    return "hold" if metrics.get("gain_conditions_ok") else "FAIL"


def _summary_lines(metrics: dict, run_dir: Path) -> list[str]:
    v = metrics["violations"]
    mc = metrics["mc_probability"]
    gains = [round(g, 6) if isinstance(g, (int, float)) else g for g in metrics["gains"]]
    lines = [
        f"system: {metrics['system']} (h = {metrics['h']}, n = {metrics['n']}, model = {metrics['model']})",
        f"gains: {gains} — theorem's conditions {_conditions(metrics)}",
    ]
    if metrics["certified"]:
        singular = not (metrics.get("input_gain") or {}).get("invertible", True)
        lines.append(
            f"certificate: k = {_f(metrics['k'])}, c_tilde = {_f(metrics['c_tilde'])}, "
            f"c = {_f(metrics['c_corrected'])} (corrected), {_f(metrics['c_paper'])} (paper)"
            + (" — it does not apply: G is singular in X" if singular else "")
        )
    else:
        lines.append("certificate: NONE (k <= 0): the bounds are infinite")
    if metrics.get("uniform_bounds") is not None:
        lines.append(f"probability: {metrics.get('probability_source')}")
    elif mc.get("lower") is None and mc.get("samples") == 0:
        lines.append(f"probability: none attached ({metrics.get('probability_source')})")
    else:
        lines.append(
            f"probability: [{_f(mc['lower'])}, {_f(mc['upper'])}] at confidence {mc['confidence']} "
            f"({mc['samples']} samples)"
        )
    lines.append(f"pairs: {metrics['pairs']}, status {metrics['status_counts']}")
    lines.append(
        f"violations over {v['pairs_counted']} finite pairs: paper bound {v['paper']}, corrected bound "
        f"{v['corrected']}; over the {v['pairs_in_box']} that stayed in X: {v['paper_in_box']}, "
        f"{v['corrected_in_box']}"
    )
    if metrics.get("final_closeness_max") is not None:
        lines.append(f"final closeness (max over ok pairs): {_f(metrics['final_closeness_max'], '.3e')}")
    if metrics.get("region") is not None:
        lines.append(_region_line(metrics["region"]))
    if metrics.get("certified_set") is not None:
        lines.append(_certified_set_line(metrics["certified_set"]))
    for stage, why in (metrics.get("skipped") or {}).items():
        lines.append(f"skipped: {stage} ({why})")
    if metrics.get("provenance") is not None:
        lines.append(f"provenance: {metrics['provenance'].get('summary')}")
    return lines


def _summary(metrics: dict, run_dir: Path) -> str:
    """The lines printed after a finished run, ending with the run folder. It never raises: the run is
    complete (``metrics.json`` written) before it is printed, and a value it cannot format is ``n/a``."""
    try:
        lines = _summary_lines(metrics, run_dir)
    except Exception as exc:  # noqa: BLE001 - a summary must not fail a finished run
        lines = [f"(summary not shown: {type(exc).__name__}: {exc}; metrics.json holds everything)"]
    return "\n".join([*lines, f"run folder: {run_dir}"])


def _cli_export(args: argparse.Namespace) -> int:
    """``isps-torch export``: 0 when written, 2 for a damaged run folder or a control law that cannot be
    traced (one message, naming the file or the part)."""
    from .control.export import ExportError
    from .experiment.config import ConfigError
    from .experiment.export import export_run
    from .experiment.integrity import RunFolderError
    from .gp.drift import GPFileError
    from .systems import SystemFactoryError

    try:
        result = export_run(args.run_dir, args.out, aoti=not args.no_aoti)
    except (ConfigError, SystemFactoryError, RunFolderError, GPFileError, ExportError) as exc:
        print(f"isps-torch: error: {exc}", file=sys.stderr)
        return 2
    for role, path in result.files.items():
        digest = result.sha256.get(path.name, "")
        print(f"{role}: {path}" + (f" (sha256 {digest[:16]}...)" if digest else ""))
    if result.aoti_note:
        print(f"note: {result.aoti_note}")
    devs = {k: v.get("package") for k, v in result.max_deviation.items() if "package" in v}
    print(
        "max ||du|| / max(1, ||u||) against the package's controller: "
        + ", ".join(f"{k} {_f(v, '.2e')}" for k, v in devs.items())
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    if args.command == "inspect":
        from .experiment.inspection import inspect_run
        from .experiment.integrity import RunFolderError

        try:
            info = inspect_run(args.run_dir)
        except (OSError, RunFolderError) as exc:  # no such folder, not one, or one of runs: bad input
            print(f"isps-torch: error: {exc}", file=sys.stderr)
            return 2
        print(info.describe())
        if info.state == "damaged":
            return 2  # a record was edited or damaged: named above
        return 0 if info.complete else 1
    if args.command == "sweep":
        from .experiment.sweep.cli import cli_sweep

        return cli_sweep(args)
    if args.command == "export":
        return _cli_export(args)
    if args.command == "reproduce":
        from .experiment.reproduce import reproduce

        path = reproduce(out=args.out, quick=args.quick)
        print(path)
        return 0

    from .bounds import DeterministicBoundError
    from .certify.set_points import RegionError
    from .certify.tube_check import CertifiedSetError
    from .data import DataError
    from .experiment.config import ConfigError, load_config
    from .experiment.integrity import RunFolderError
    from .gp import ModelFittingError
    from .gp.drift import GPFileError
    from .systems import SystemFactoryError

    try:
        if args.command == "simulate":
            from .experiment.load import simulate_run

            progress = not args.no_progress
            result = simulate_run(args.run_dir, args.overrides, out_dir=args.out, progress=progress)
        else:
            from .experiment.shards import shard_overrides

            cfg = load_config(
                args.config,
                [*args.overrides, *shard_overrides(args)],
                notes=lambda msg: print(f"isps-torch: note: {msg}", file=sys.stderr),
            )
            from .experiment.runner import run_experiment

            result = run_experiment(cfg, progress=not args.no_progress, config_path=str(Path(args.config)))
    except (ConfigError, SystemFactoryError, RunFolderError, GPFileError) as exc:
        print(f"isps-torch: error: {exc}", file=sys.stderr)
        return 2
    except (DataError, ModelFittingError, DeterministicBoundError, RegionError, CertifiedSetError) as exc:
        print(
            f"isps-torch: error: {exc}\n(the run folder, if one was made, is marked failed: no metrics.json)",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        print("isps-torch: interrupted (the run folder is incomplete)", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - report, point at --debug
        if args.debug:
            raise
        print(
            f"isps-torch: run failed: {type(exc).__name__}: {exc}\n"
            "(the run folder, if one was made, is marked failed; rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1
    print(_summary(result.metrics, result.run_dir))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
