"""
Certify a rig from its log
==========================

A rig's unknown drifts are known only through what its logger wrote. Here a log of the magnetic levitation —
states, inputs and measured state derivatives — becomes the per-subsystem training data of a run (the layout of a
run's ``dataset.npz``), and a run *without any true drift* certifies the rig: model-error bounds from the data
alone (``bounds.uniform``), the certificate's and the region's constants proven from the data and stated
assumptions (the run's provenance lists what is not: the tubes' round-off allowance is estimated) (How-to: certify
a system from its data; Theory: model-error bounds from data alone).

**The log format.** A CSV with a header row and one row per sample::

    t,x1,x2,x3,u1,dx1,dx2,dx3

the time stamp ``t`` (s), the state ``x = (ξ1, ξ2, ξ3)`` (in the coordinates of the paper's §6.1), the input
``u1`` applied at that instant and the measured state derivative ``dx/dt`` (from the rig's observer or its rate
sensors). The states are assumed exact and the derivatives to carry i.i.d. Gaussian noise of std 0.01 (the noise
model of the bound). A logger that writes next states instead needs ``(x_{k+1} - x_k)/Δt``, whose discretisation
error is *not* such noise: it must be bounded and added to the noise model before a bound can be trusted.

**What is known.** The structure (``examples/structure_only.py``, ``maglev_structure``): the couplings
``b = (1/M, 1/(2α))``, the input gain ``G(x) = 2√ξ3``, the box ``X`` and the known drift ``f_1 = 0``; ``f_2`` and
``f_3`` are unknown.
"""

# %%
# The stand-in for a real rig's log: the true maglev at 200 operating points uniform in ``X``, inputs uniform in
# ``[-1, 1]``, derivatives with noise of std 0.01. **Only this cell uses the true plant**; with a real rig, read
# its CSV instead and skip it.
import sys
import tempfile
import textwrap
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
import yaml
from _small import ROOT

import isps_torch as ip

work = Path(tempfile.mkdtemp(prefix="gallery_rig_log_"))
plant = ip.maglev_system()  # the stand-in's true plant (never used below this cell)
gen = torch.Generator().manual_seed(0)
N = 200
x_true = plant.sample_uniform(N, generator=gen)
u_true = 2.0 * torch.rand(N, 1, generator=gen, dtype=torch.float64) - 1.0
dx_true = plant.vector_field(x_true, u_true) + 0.01 * torch.randn(N, 3, generator=gen, dtype=torch.float64)
t = 0.01 * np.arange(N)
log_rows = np.column_stack([t, x_true.numpy(), u_true.numpy(), dx_true.numpy()])
np.savetxt(work / "rig_log.csv", log_rows, delimiter=",", header="t,x1,x2,x3,u1,dx1,dx2,dx3", comments="")

# %%
# Read the log by its column names, and the rig's structure (no true drift in it).
log = np.genfromtxt(work / "rig_log.csv", delimiter=",", names=True)
x = torch.tensor(np.column_stack([log["x1"], log["x2"], log["x3"]]), dtype=torch.float64)
u = torch.tensor(log["u1"][:, None], dtype=torch.float64)
dx = torch.tensor(np.column_stack([log["dx1"], log["dx2"], log["dx3"]]), dtype=torch.float64)

sys.path.insert(0, str(ROOT / "examples"))
from structure_only import maglev_structure  # noqa: E402

rig = maglev_structure()
print(f"log: {N} rows; rig {rig.name!r}: unknown drifts {[i + 1 for i, w in enumerate(rig.unknown) if w]}")

# %%
# The targets: each subsystem's measured derivative minus its known terms (the strict-feedback form
# ``dξ_i/dt = f_i(ν_i) + b_i ξ_{i+1}``, ``dξ_h/dt = f_h(ν_h) + G(x) u``), so that ``y_i = f_i(ν_i) + noise``:
#
# * ``y_2 = dξ_2/dt - b_2 ξ_3`` with ``b_2 = 1/(2α)``, input ``ν_2 = (ξ1, ξ2)``;
# * ``y_3 = dξ_3/dt - G(x) u`` with ``G(x) = 2√ξ3``, input ``ν_3 = (ξ1, ξ2, ξ3)``.
#
# ``f_1 = 0`` is known, so ``dξ_1/dt - b_1 ξ_2`` is the noise alone: a check of the structure and of the noise
# level. The package's own reader of measured triples (``data.source: file`` with ``x``, ``dx``, ``u`` columns)
# subtracts the same terms; writing the targets yourself is what a log in another form needs.
b1, b2 = rig.coupling(1), rig.coupling(2)
y1 = dx[:, 0] - b1 * x[:, 1]
y2 = dx[:, 1] - b2 * x[:, 2]
y3 = dx[:, 2] - rig.apply_input_gain(x, u)[:, 0]
assert torch.allclose(torch.stack([y1, y2, y3], 1), dx - rig.known_terms(x, u))
print(f"residual of the known f_1 = 0: std {y1.std():.4f} (the noise model says 0.01)")
dataset = work / "dataset.npz"
np.savez(
    dataset,
    inputs_2=rig.nu(x, 2).numpy(),
    targets_2=y2[:, None].numpy(),
    inputs_3=rig.nu(x, 3).numpy(),
    targets_3=y3[:, None].numpy(),
)
print({name: array.shape for name, array in np.load(dataset).items()})

# %%
# The config: the structure-only factory, the dataset as ``data.path``, and the model-error bounds from the
# data alone — Gaussian noise of std 0.01, ``delta = 1e-3``, the RKHS-norm bound ``B = 2 ‖μ‖_k`` (a data-dependent
# assumption, recorded as such). Small settings (seconds); ``configs/maglev_data_only.yaml`` has the full ones.
config = {
    "name": "rig_log",
    "seed": 0,
    "system": {"factory": f"{ROOT / 'examples' / 'structure_only.py'}:maglev_structure"},
    "data": {"source": "file", "path": str(dataset), "noise_std": 0.01},
    "model": "gp",
    "gp": {"restarts": 1, "max_iter": 50},
    "controller": {"gains": "auto", "margin": 0.5, "lipschitz": {"samples": 32, "ascent_steps": 1}},
    "bounds": {
        "rho_bar": {"starts": 32, "ascent_steps": 2},
        "uniform": {
            "noise": {"gaussian_std": 0.01},
            "delta": 1.0e-3,
            "rkhs_norm": {"relative": 2.0},
            "polynomial_drifts": [2, 3],  # maglev's f_2, f_3 are polynomials (the caveat below)
        },
    },
    "sim": {"v_hat": [200.0]},
    "region": {"volume_samples": 2000},
    # the bounds along each tube (a proven map of the bound over cells of X) cost most of this small run and
    # certify no state more on maglev, whose tubes the bound over X does not limit: off here, on in the configs
    "certify": {
        "states": 500,
        "reference_states": 0,
        "error_bound": "certificate",
        "local_bounds": {"along_tubes": {"enabled": False}},
    },
    "output": {"dir": str(work / "runs"), "figures": False, "tensorboard": False},
}
(work / "rig.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
print(f"the same from a shell: isps-torch run {work / 'rig.yaml'}")

# %%
# Run it. Nothing in the run evaluates a true drift: the pair simulations and the stay-set, which would need
# one, are skipped (``metrics.json["skipped"]``; ``evaluation.plant`` brings them back for a rig whose model
# you do have).
result = ip.run_experiment(ip.load_config(work / "rig.yaml"), progress=False, log=lambda line: None)
m = result.metrics
print("skipped:", sorted(m["skipped"]))
ub = m["uniform_bounds"]["per_subsystem"]
for i, s in ub.items():
    print(
        f"f_{i}: e_bar = {s['error_bound']:.4g} (eta {s['eta'][0]:.3g} x proven sigma_bar "
        f"{s['sigma_bar']['upper'][0]:.3g}; B = {s['rkhs_norm'][0]:.3g}, ||mu||_k = {s['mu_norm'][0]:.3g})"
    )

# %%
# What is certified: the certificate's ``k`` and ``c``, the terminal ball (the certified invariant region) and
# the certified share of ``X`` (initial states whose tube provably stays in ``X`` and ends in the ball; a
# Clopper–Pearson interval over ``certify.states`` uniform states).
cs = m["certified_set"]
region = m["region"]
lo, hi = cs["volume_fraction"]
print(f"certificate: k = {m['k']:.4g}, c (corrected) = {m['c_corrected']:.4g}")
print(
    f"terminal ball: certified {region['certified']}, radius {region['radius']:.4g}, r_inf {region['r_inf']:.3g}"
)
print(f"certified share of X: {cs['certified']} of {cs['states']} states, [{lo:.3f}, {hi:.3f}]")
prov = m["provenance"]
print({k: prov[k] for k in ("error_bound", "rho_bar", "lipschitz", "L_phi", "tube_roundoff")})
print(textwrap.fill(prov["summary"], 110))

# %%
# The certified initial states on the slice ``ξ3 = 2αMg`` of ``X`` (green), decided by the run's own
# certified set (:class:`~isps_torch.CertifiedSet`), with the logged states near that slice.
#
# **Caveat** (Theory: model-error bounds from data alone): maglev's ``f_2`` and ``f_3`` are polynomials, which
# no ball of the SE kernel's RKHS holds, so ``‖f‖_k ≤ B`` is false for the true maglev (the run warns); a rig
# whose drifts are not polynomial does not have this problem, or use an SE + polynomial kernel.
certified_set = result.stages.certify.certified_set.set
x3 = region["x_star"][2]
g1, g2 = np.linspace(0.0, 4.0, 25), np.linspace(-6.0, 6.0, 25)
s1, s2 = np.meshgrid(g1, g2)
grid = torch.tensor(np.stack([s1.ravel(), s2.ravel(), np.full(s1.size, x3)], 1), dtype=torch.float64)
ok = certified_set.certify(grid).certified.numpy().reshape(s1.shape)
near = (x[:, 2] - x3).abs() < 2.0
fig, ax = plt.subplots(figsize=(5, 4))
ax.contourf(g1, g2, ok, levels=[-0.5, 0.5, 1.5], colors=["#f4c7c3", "#c6e2c6"])
ax.plot(x[near, 0], x[near, 1], "k.", ms=3, label=r"logged states, $|\xi_3 - 2\alpha M g| < 2$")
ax.set(xlabel=r"$\xi_1$", ylabel=r"$\xi_2$", title=rf"certified from the log alone, $\xi_3 = {x3:.2f}$")
ax.legend(loc="lower right", fontsize=8)
fig.tight_layout()
