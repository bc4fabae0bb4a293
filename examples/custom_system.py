"""The whole data path for a new strict-feedback system, in Python, with the public API.

learn → bound → control → certify → simulate → log. Run: ``python examples/custom_system.py [--small]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

import isps_torch as ip


def main(small: bool = False, out_dir: str | None = None) -> dict:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    # 1. the system: h = 3, n = 1; f_2 and f_3 unknown, f_1 known; a state-dependent input gain
    plant = ip.StrictFeedbackSystem(
        n=1,
        couplings=[1.0, -0.8],
        input_gain=lambda x: 2.0 + torch.tanh(x[..., 0]),
        drifts=[
            lambda nu: -0.3 * nu,
            lambda nu: torch.sin(nu[..., :1]) * nu[..., 1:2],
            lambda nu: -0.5 * nu[..., 2:3] + 0.2 * torch.cos(nu[..., :1] + nu[..., 1:2]),
        ],
        unknown=[False, True, True],
        lower=[-1.0, -1.0, -1.0],
        upper=[1.0, 1.0, 1.0],
        name="custom_chain",
    )
    # 2. data and exact GPs (fitted by L-BFGS-B)
    data = ip.collect_data(
        plant, source="uniform", samples=60 if small else 200, noise_std=0.01, generator=gen
    )
    gps = {
        i: ip.fit_gp(d.inputs, d.targets, noise_std=0.01, restarts=1 if small else 3, progress=False)
        for i, d in data.subsystems.items()
    }
    # 3. error bounds: rho_bar, then the Monte Carlo inverse at a target probability
    rho = {
        i: ip.max_posterior_std(gp.posterior, *plant.subsystem_box(i), starts=256, ascent_steps=20).norm
        for i, gp in gps.items()
    }
    means = {i: gp.posterior for i, gp in gps.items()}
    inv = ip.monte_carlo_inverse(
        plant, means, rho, target=0.95, samples=5_000 if small else 50_000, generator=gen
    )
    # 4. controller with automatic gains, and the certificate
    models = [plant.drifts[0], gps[2].posterior, gps[3].posterior]
    auto = ip.auto_gains(plant, models, samples=256 if small else 2048, ascent_steps=10 if small else 30)
    ctrl = ip.BacksteppingController(plant, models, auto.gains)
    bounds = [None, inv.error_bounds[2], inv.error_bounds[3]]
    cert = ip.compute_certificate(
        auto.gains,
        auto.lipschitz,
        bounds,
        probability=inv.result.lower,
        probability_source="Monte Carlo inverse (Clopper-Pearson lower limit)",
    )
    # 5. simulate sampled pairs and count how often each bound is exceeded
    pairs = ip.sample_pairs(
        plant, count=30 if small else 500, v_hat=torch.zeros(1, dtype=torch.float64), generator=gen
    )
    sim = ip.simulate_pairs(
        plant,
        ctrl,
        pairs.x,
        pairs.x_prime,
        pairs.v_hat + 0.3,
        pairs.v_hat_prime + 0.3,
        t_final=2.0 if small else 10.0,
        dt=0.01,
        progress=False,
    )
    paper = cert.bound_paper(sim.d0, sim.t, sim.dv_inf)
    corrected = cert.bound_corrected(sim.d0, sim.t, sim.dv_inf)
    ok = sim.ok_mask
    exceeded = {
        name: int(((sim.closeness > b * (1 + 1e-9) + 1e-12).any(0) & ok).sum())
        for name, b in (("paper", paper), ("corrected", corrected))
    }
    # 6. log to TensorBoard
    log_dir = Path(out_dir or tempfile.mkdtemp()) / "tb"
    with ip.viz.TensorBoardLogger(log_dir) as tb:
        tb.log_closeness(sim.t, sim.closeness, paper, corrected, mask=ok)
    summary = {
        "gains": list(auto.gains),
        "k": cert.k,
        "c_corrected": cert.c_corrected,
        "certified": cert.certified,
        "probability": inv.result.lower,
        "pairs_ok": int(ok.sum()),
        "exceeded": exceeded,
        "log_dir": str(log_dir),
    }
    print(summary)
    return summary


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true")
    main(small=ap.parse_args().small)
