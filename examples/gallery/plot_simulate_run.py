"""
More pairs from a finished run: ``simulate``
============================================

A finished run keeps everything its controller and certificate need (the data, the GP models, the gains, the
error bounds). [`simulate_run`][isps_torch.simulate_run] (``isps-torch simulate RUN --set sim.pairs=...``) loads it —
checking every record against its hash — and simulates new pairs into a new run folder, without refitting
anything; only ``sim.*`` and ``output.*`` keys may change.
"""

# %%
# A finished run (small settings).
import tempfile

import matplotlib.pyplot as plt
import numpy as np
from _small import ROOT, SMALL

import isps_torch as ip

out = tempfile.mkdtemp(prefix="gallery_simulate_")
cfg = ip.load_config(ROOT / "configs" / "maglev_auto.yaml", [*SMALL, f"output.dir={out}"])
parent = ip.run_experiment(cfg, progress=False, log=lambda line: None)
print(parent.run_dir.name, "pairs:", parent.metrics["pairs"], "k", parent.metrics["k"])

# %%
# Simulate 40 new pairs with a longer horizon from the same controller and certificate.
child = ip.simulate_run(
    parent.run_dir,
    ["sim.pairs=40", "sim.t_final=2.0", f"output.dir={out}/more"],
    progress=False,
    log=lambda line: None,
)
m = child.metrics
print(child.run_dir.relative_to(out), "pairs:", m["pairs"], "by status:", m["status_counts"])
print("same certificate:", m["c_corrected"] == parent.metrics["c_corrected"])

# %%
# The final closeness of each new pair against its initial closeness.
z = np.load(child.run_dir / "closeness.npz")
fig, ax = plt.subplots(figsize=(5, 3.5))
ax.loglog(z["d0"], z["closeness"][-1], "o", ms=4)
ax.set(xlabel="initial closeness d(0)", ylabel="final closeness d(t_final)", title="40 new pairs")
fig.tight_layout()
