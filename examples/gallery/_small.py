"""Small settings shared by the gallery's examples (a few seconds per run on a laptop CPU).

Not an example itself (the gallery runs only ``plot_*.py``). Each example imports it as
``from _small import ROOT, SMALL``: the gallery runs the examples from this folder.
"""

from __future__ import annotations

from pathlib import Path

#: The repository root (``configs/`` lives there): two folders up from this file.
ROOT = Path(__file__).resolve().parents[2]

#: ``--set`` overrides that shrink a run to seconds: few samples, few pairs, a short horizon. A real run drops
#: them (the configs' values are the case studies'). The docs' page tests (``tests/test_docs.py``) use the same
#: list with fewer pairs and the horizon per config.
SMALL = [
    "data.samples=30",
    "gp.restarts=1",
    "gp.max_iter=50",
    "bounds.samples=2000",  # >= 1175: the Monte Carlo inverse at 0.98 and confidence 1 - 1e-10 needs them
    "bounds.rho_bar.starts=32",
    "bounds.rho_bar.ascent_steps=2",
    "controller.lipschitz.samples=32",
    "controller.lipschitz.ascent_steps=1",
    "sim.pairs=8",
    "sim.t_final=1.0",
    "sim.save_every=2",
    # at these sizes no certified region exists, so no region pairs can be drawn (region families are in
    # maglev_auto's config): sample the three basic families; the region itself is still computed and printed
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
