"""
A system of your own
====================

A strict-feedback system defined in a Python file (``examples/user_system.py``: a damped pendulum-like chain,
``h = 2``, ``n = 1``, with a state-dependent input gain) and loaded by a config through
``system: {factory: "../examples/user_system.py:make_system"}``. The run learns the unknown drift ``f_2``,
bounds its error, chooses the gains, certifies the closed loop and simulates pairs of trajectories.
"""

# %%
# The config, with the gallery's small settings (``_small.py``: few samples and pairs, a short horizon).
import tempfile

import matplotlib.pyplot as plt
import numpy as np
from _small import ROOT, SMALL

import isps_torch as ip

out = tempfile.mkdtemp(prefix="gallery_user_")
cfg = ip.load_config(ROOT / "configs" / "user_system_example.yaml", [*SMALL, f"output.dir={out}"])
print(cfg.system.factory, cfg.system.kwargs)

# %%
# Run it end to end. ``metrics.json`` holds what the run found: the gains, ``k``, the corrected bound ``c``.
result = ip.run_experiment(cfg, progress=False, log=lambda line: None)
m = result.metrics
print("gains", [round(g, 3) for g in m["gains"]], "k", m["k"], "certified", m["certified"])
print("error bound", m["error_bound"], "c (corrected)", m["c_corrected"])
print("pairs by status", m["status_counts"])

# %%
# The closeness ``d(t) = ‖φ(ξ(t)) − φ(ξ′(t))‖`` of each simulated pair, from the run folder's
# ``closeness.npz``, against the corrected bound.
z = np.load(result.run_dir / "closeness.npz")
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.semilogy(z["t"], z["closeness"], color="C0", lw=1)
ax.semilogy(z["t"], z["bound_corrected"], color="C3", lw=1, ls="--")
ax.set(xlabel="t", ylabel="closeness", title="pairs (solid) and their corrected bounds (dashed)")
fig.tight_layout()
