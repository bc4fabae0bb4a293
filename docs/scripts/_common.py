"""What the figure scripts ``docs/scripts/fig_*.py`` share: matplotlib on Agg, saving a figure, the command line.

Not a figure script itself (``docs/hooks/generate.py`` runs only ``fig_*.py``). A script imports it after
putting its own folder on ``sys.path`` (it is loaded by path by the hook, by ``runpy`` or as ``python FILE``)::

    _HERE = str(Path(__file__).resolve().parent)
    if _HERE not in sys.path:
        sys.path.insert(0, _HERE)
    from _common import pyplot, run_script, save_figure
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path

#: The resolution of every figure of the site.
DPI = 110


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (imported on first use: ``compute()`` of a
    script, which the docs pages call, needs no matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, out_dir: str | Path, name: str) -> list[Path]:
    """Write ``fig`` to ``out_dir/name`` (the folder made if needed) at :data:`DPI`, close it, and return
    ``[path]``: what a script's ``make(out_dir)`` returns."""
    plt = pyplot()
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    path = Path(out_dir) / name
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return [path]


def run_script(make: Callable[[Path], Sequence[Path]], doc: str | None) -> None:
    """``python docs/scripts/fig_X.py [--out DIR]``: ``make(DIR)`` (default ``.``), printing each file written;
    the help's description is the first line of the script's docstring ``doc``."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0] if doc else None)
    ap.add_argument("--out", default=".")
    for p in make(Path(ap.parse_args().out)):
        print(p)
