"""
Which initial states are certified: ``certify_states``
======================================================

The certificate bounds the closeness of two trajectories only while both stay in the box ``X``, and ``X`` is
not invariant. [`CertifiedSet`][isps_torch.CertifiedSet] decides, state by state, which initial states provably stay in
``X`` forever (a tube around the linear nominal ``ζ`` dynamics, ending in the certified invariant ball), given
the error bounds. Here the magnetic levitation with its exact model (no GP: error bounds 0), on the slice
``ξ3 = 2αMg`` of ``X``; a run computes the same from its learned model (``metrics.json["certified_set"]``,
``certified_set.npz``).
"""

# %%
# The exact-model controller with the automatic gains of ``maglev_auto`` and its certified set.
import matplotlib.pyplot as plt
import numpy as np
import torch

import isps_torch as ip

plant = ip.maglev_system()
lam = (1.5, 3.075, 12.696875)  # maglev_auto's gains for the exact model (Case studies)
ctrl = ip.BacksteppingController.exact(plant, lam)
lipschitz = [
    [1.5 * 1.05],
    [(1 + lam[0] * lam[1]) * 1.05, (lam[0] + lam[1]) * 1.05],
]  # psi_1, psi_2 are linear
bounds = [None, 0.0, 0.0]
# the terminal ball (the certified invariant region), with small search settings (seconds)
small = dict(grid_evaluations=50_000, lipschitz_samples=256, volume_samples=1000)
region = ip.certified_region(ctrl, None, bounds, lipschitz, v_hat=[200.0], **small)
print("terminal ball certified:", region.certified, "radius", round(region.radius, 3))
cs = ip.CertifiedSet(ctrl, error_bounds=bounds, lipschitz=lipschitz, v_hat=[200.0], region=region)

# %%
# Certify a grid of initial states on the slice; each state gets a verdict and a reason.
g1, g2 = np.linspace(0.0, 4.0, 41), np.linspace(-6.0, 6.0, 41)
x1, x2 = np.meshgrid(g1, g2)
x0 = torch.tensor(np.stack([x1.ravel(), x2.ravel(), np.full(x1.size, 9.81)], 1), dtype=torch.float64)
cert = cs.certify(x0)
ok = cert.certified.numpy().reshape(x1.shape)
reasons = {r: cert.reason.count(r) for r in sorted(set(cert.reason))}
print(f"certified {ok.sum()} of {ok.size} states on the slice; reasons: {reasons}")

# %%
# The certified states of the slice (green).
fig, ax = plt.subplots(figsize=(5, 4))
ax.contourf(g1, g2, ok, levels=[-0.5, 0.5, 1.5], colors=["#f4c7c3", "#c6e2c6"])
ax.set(xlabel=r"$\xi_1$", ylabel=r"$\xi_2$", title=r"certified initial states, $\xi_3 = 9.81$")
fig.tight_layout()
