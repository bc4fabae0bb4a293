"""Small settings shared by the gallery's examples (a few seconds per run on a laptop CPU).

Not an example itself (the gallery runs only ``plot_*.py``). Each example imports it as
``from _small import ROOT, SMALL``: the gallery runs the examples from this folder.
"""

from __future__ import annotations

from pathlib import Path

#: The repository root (``configs/`` lives there), found from the working directory.
ROOT = next(p for p in (Path.cwd(), *Path.cwd().parents) if (p / "configs" / "maglev_auto.yaml").is_file())

#: ``--set`` overrides that shrink a run to seconds: few samples, few pairs, a short horizon. A real run drops
#: them (the configs' values are the case studies').
SMALL = [
    "data.samples=30",
    "gp.restarts=1",
    "gp.max_iter=50",
    "bounds.samples=2000",
    "bounds.rho_bar.starts=32",
    "bounds.rho_bar.ascent_steps=2",
    "controller.lipschitz.samples=32",
    "controller.lipschitz.ascent_steps=1",
    "sim.pairs=8",
    "sim.t_final=1.0",
    "sim.save_every=2",
    "sim.families=[uniform,near,input]",
    "region.face_points=64",
    "region.descent_steps=2",
    "region.grid_evaluations=4096",
    "region.lipschitz_samples=256",
    "region.volume_samples=1000",
    "certify.states=200",
    "certify.reference_states=10",
    "output.figures=false",
    "output.tensorboard=false",
]
