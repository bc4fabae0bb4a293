"""
A sweep over a config key
=========================

[`run_sweep`][isps_torch.run_sweep] runs one config over the grid of its axes (here the number of training samples),
each run in its own folder, and writes ``sweep.json`` with one record per run. The same from the command line:
``isps-torch sweep configs/maglev_auto.yaml --axis data.samples=20,40``.
"""

# %%
# Two runs, one worker, the gallery's small settings for everything else.
import tempfile

import matplotlib.pyplot as plt
from _small import ROOT, SMALL

import isps_torch as ip

out = tempfile.mkdtemp(prefix="gallery_sweep_")
sweep = ip.run_sweep(
    ROOT / "configs" / "maglev_auto.yaml",
    ["data.samples=20,40"],
    overrides=SMALL,
    workers=1,
    out=out,
    log=lambda line: None,
)
print(sweep.sweep_dir.name, len(sweep.runs), "runs, all ok:", sweep.ok)

# %%
# One record per run: its axis values and the headline metrics.
for rec in sweep.runs:
    print(rec["values"], rec["status"], "k", rec["metrics"]["k"], "c", rec["metrics"]["c_corrected"])

# %%
# The corrected bound ``c`` against the number of samples.
n = [rec["values"]["data.samples"] for rec in sweep.runs]
c = [rec["metrics"]["c_corrected"] for rec in sweep.runs]
fig, ax = plt.subplots(figsize=(5, 3))
ax.plot(n, c, "o-")
ax.set(xlabel="data.samples", ylabel="c (corrected)", title="maglev_auto, small settings")
fig.tight_layout()
