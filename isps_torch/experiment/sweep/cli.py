"""``isps-torch sweep``: its arguments (:func:`add_sweep_parser`) and the command (:func:`cli_sweep`)."""

from __future__ import annotations

import sys

from .._workers import POOLS
from ..config import ConfigError
from .execute import run_sweep

__all__ = ["add_sweep_parser", "cli_sweep"]


def add_sweep_parser(sub) -> None:
    """The ``sweep`` subcommand's arguments (called by :mod:`isps_torch.cli`)."""
    s = sub.add_parser(
        "sweep",
        help="run the product of config axes (seeds, sample sizes, ...) on local processes or Ray",
        description="Run a base config over the product of --axis values; write one run folder per run plus "
        "sweep.json, sweep.csv, figures and TensorBoard hparams in the sweep folder.",
    )
    s.add_argument("config", help="the base YAML config")
    s.add_argument(
        "--axis",
        dest="axes",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a config key path and its values (parsed like --set; repeatable; the runs are the product)",
    )
    s.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override for every run",
    )
    s.add_argument(
        "--backend",
        choices=tuple(POOLS),
        default="local",
        help="local processes (default) or a Ray cluster",
    )
    s.add_argument("--workers", type=int, default=None, help="concurrent runs (default: cores / threads)")
    s.add_argument("--threads", type=int, default=1, help="torch threads per worker (default 1)")
    s.add_argument("--oversubscribe", action="store_true", help="allow workers x threads above the cores")
    s.add_argument(
        "--address", default=None, help="Ray cluster address for ray.init (default: a local cluster)"
    )
    s.add_argument("--out", default=None, help="the sweep folder (default <output.dir>/<name>_sweep)")
    s.add_argument("--resume", action="store_true", help="rerun only the runs of --out without metrics.json")


def cli_sweep(args) -> int:
    """``isps-torch sweep``: 0 when every run completed, 1 when some failed, 2 for bad input (nothing ran)."""
    try:
        result = run_sweep(
            args.config,
            args.axes,
            overrides=args.overrides,
            backend=args.backend,
            workers=args.workers,
            threads=args.threads,
            address=args.address,
            out=args.out,
            resume=args.resume,
            oversubscribe=args.oversubscribe,
        )
    except ConfigError as exc:
        print(f"isps-torch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("isps-torch: sweep interrupted (rerun with --resume --out SWEEP_DIR)", file=sys.stderr)
        return 130
    for r in result.failed:
        print(f"failed: {r['name']}: {(r.get('error') or 'unknown').splitlines()[0]}", file=sys.stderr)
    print(result.sweep_dir)
    if result.failed:
        print(f"(complete the sweep with --resume --out {result.sweep_dir})", file=sys.stderr)
    return 0 if result.ok else 1
