"""
Your own data: a measurement file
=================================

The GPs can learn from measurements you bring: ``data: {source: file, path: measurements.npz}`` with arrays
``states`` ``(N, d)`` and ``derivatives`` ``(N, d)`` (optionally ``inputs`` ``(N, n)``; a ``.csv`` with the
columns ``x1..xd``, ``dx1..dxd``, ``u1..un`` works the same). Here the "measurements" are noisy samples of the
magnetic levitation's true vector field at zero input, written to a file and read back by a run.
"""

# %%
# Write the file: states uniform in the box ``X``, derivatives of the true system plus noise.
import tempfile
from pathlib import Path

import numpy as np
import torch
from _small import ROOT, SMALL

import isps_torch as ip

plant = ip.maglev_system()
gen = torch.Generator().manual_seed(0)
states = plant.sample_uniform(40, generator=gen)
derivatives = plant.vector_field(states, torch.zeros(40, 1, dtype=torch.float64))
derivatives = derivatives + 0.01 * torch.randn(derivatives.shape, generator=gen, dtype=torch.float64)
work = Path(tempfile.mkdtemp(prefix="gallery_data_"))
np.savez(work / "measurements.npz", states=states.numpy(), derivatives=derivatives.numpy())
print({k: v.shape for k, v in np.load(work / "measurements.npz").items()})

# %%
# Run ``maglev_auto`` on the file instead of sampled data (the noise level the GPs assume stays
# ``data.noise_std``). The run folder's ``dataset.npz`` holds what the GPs were trained on.
cfg = ip.load_config(
    ROOT / "configs" / "maglev_auto.yaml",
    [*SMALL, "data.source=file", f"data.path={work / 'measurements.npz'}", f"output.dir={work}"],
)
result = ip.run_experiment(cfg, progress=False, log=lambda line: None)
m = result.metrics
print("rho_bar", m["rho_bar"], "error bound", m["error_bound"])
print("k", m["k"], "c (corrected)", m["c_corrected"])
