"""
Reading the TensorBoard scalars back
====================================

With ``output.tensorboard: true`` a run writes its scalars (the GP fit, the bounds, the certificate, the pairs'
closeness, the region) under ``tb/`` of its run folder. ``tensorboard --logdir runs`` shows them; from Python
TensorBoard's own ``EventAccumulator`` reads them back.
"""

# %%
# A small run with TensorBoard on.
import tempfile

import matplotlib.pyplot as plt
from _small import ROOT, SMALL
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import isps_torch as ip

out = tempfile.mkdtemp(prefix="gallery_tb_")
cfg = ip.load_config(
    ROOT / "configs" / "maglev_auto.yaml", [*SMALL, "output.tensorboard=true", f"output.dir={out}"]
)
result = ip.run_experiment(cfg, progress=False, log=lambda line: None)

# %%
# Every scalar tag the run wrote, and the last value of a few.
acc = EventAccumulator(str(result.run_dir / "tb"), size_guidance={"scalars": 0})
acc.Reload()
tags = acc.Tags()["scalars"]
print(len(tags), "scalar tags, e.g.", tags[:8])
for tag in tags[:8]:
    events = acc.Scalars(tag)
    print(f"{tag}: {events[-1].value:.4g} ({len(events)} value(s))")

# %%
# The tag with the most values, as TensorBoard would draw it.
tag = max(tags, key=lambda t: len(acc.Scalars(t)))
events = acc.Scalars(tag)
fig, ax = plt.subplots(figsize=(5, 3))
ax.plot([e.step for e in events], [e.value for e in events], ".-")
ax.set(xlabel="step", ylabel=tag, title=f"{tag} read back from tb/")
fig.tight_layout()
