"""Figure: a certified invariant region (docs/theory.md, The certified invariant region) and trajectories that start in it and stay in it.

A chain with ``h = 2``, ``n = 1`` on ``X = [-2, 2]^2``: ``xi1' = xi2`` (``f_1 = 0``, known), ``xi2' = f_2 + u``
with ``f_2 = -sin(xi1) - 0.5 xi2``, controlled with a deliberately imperfect model
``mu_2 = -0.8 sin(xi1) - 0.5 xi2``, so that ``|f_2 - mu_2| = 0.2 |sin xi1| <= e_bar_2 = 0.2`` (the error bound) holds exactly (a
closed-form error bound, probability 1). ``psi_1 = -lambda_1 xi_1`` is linear, so ``phi`` is linear and the
package's ``r_X`` can be checked against the closed form of docs/theory.md, The certified invariant region. The region is the package's
``certified_region``; the trajectories are the package's RK4 (``simulate_pairs``) from points on the region's
boundary.

Run alone: ``python docs/scripts/fig_region.py --out DIR``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # _common.py beside this file, however it is loaded (the docs hook: by path)
    sys.path.insert(0, _HERE)
from _common import pyplot, run_script, save_figure  # noqa: E402

LAMBDA = (1.5, 3.5)
B2 = 0.2
V_HAT = 0.5


def compute() -> dict:
    import torch

    import isps_torch as ip

    plant = ip.StrictFeedbackSystem(
        n=1,
        couplings=[1.0],
        input_gain=1.0,
        drifts=[lambda nu: 0.0 * nu, lambda nu: -torch.sin(nu[..., :1]) - 0.5 * nu[..., 1:2]],
        unknown=[False, True],
        lower=[-2.0, -2.0],
        upper=[2.0, 2.0],
        name="chain",
    )
    mu2 = lambda nu: -0.8 * torch.sin(nu[..., :1]) - 0.5 * nu[..., 1:2]  # noqa: E731
    ctrl = ip.BacksteppingController(plant, [plant.drifts[0], mu2], LAMBDA)
    lipschitz = [[LAMBDA[0]]]  # L_{psi_1 xi_1} = lambda_1 exactly
    region = ip.certified_region(
        ctrl,
        LAMBDA,
        [None, B2],
        lipschitz,
        v_hat=[V_HAT],
        face_points=256,
        grid_evaluations=2**14,
        lipschitz_samples=512,
        volume_samples=5000,
        gain_samples=256,
    )
    # closed form of r_X for phi(x) = Phi x: min_k min(u_k - x*_k, x*_k - l_k) / ||(Phi^-1)_{k,:}||
    phi = np.array([[1.0, 0.0], [LAMBDA[0], 1.0]])
    phi_inv = np.linalg.inv(phi)
    x_star = np.asarray(region.x_star, dtype=float)
    r_x_closed = min(min(2.0 - x_star[k], x_star[k] + 2.0) / np.linalg.norm(phi_inv[k]) for k in range(2))
    zeta_star = np.asarray(region.zeta_star, dtype=float)
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = zeta_star + region.radius * np.stack([np.cos(angles), np.sin(angles)], 1)
    x0 = torch.tensor(ring @ phi_inv.T, dtype=torch.float64)
    sim = ip.simulate_pairs(
        plant,
        ctrl,
        x0[:12],
        x0[12:],
        torch.tensor([V_HAT], dtype=torch.float64),
        t_final=4.0,
        dt=0.02,
        record_states=list(range(12)),
        progress=False,
    )
    states = sim.states.numpy()  # (T, 12, 2, d)
    traj = np.concatenate([states[:, :, 0], states[:, :, 1]], 1)  # (T, 24, d)
    dist = np.linalg.norm(traj @ phi.T - zeta_star, axis=-1)  # ||phi(x(t)) - zeta*||
    return {
        "region": region,
        "r_x_closed": float(r_x_closed),
        "traj": traj,
        "dist": dist,
        "t": sim.state_t.numpy(),
        "status": [ip.TrajectoryStatus(int(s)).name for s in sim.status],
        "phi": phi,
        "zeta_star": zeta_star,
        "x_star": x_star,
    }


def make(out_dir: Path) -> list[Path]:
    plt = pyplot()
    c = compute()
    reg = c["region"]
    phi_inv = np.linalg.inv(c["phi"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), constrained_layout=True)
    ax = axes[0]
    ax.add_patch(plt.Rectangle((-2, -2), 4, 4, fill=False, lw=1.5, label="the box X"))
    s = np.linspace(0, 2 * np.pi, 200)
    circle = np.stack([np.cos(s), np.sin(s)], 1)
    for radius, style, label in (
        (reg.radius, "-", r"$\partial R_r$ (certified, invariant)"),
        (reg.r_inf, ":", r"$\|\varphi(x) - \zeta^*\| = r_\infty$"),
    ):
        pts = (c["zeta_star"] + radius * circle) @ phi_inv.T
        ax.plot(pts[:, 0], pts[:, 1], style, color="C3", lw=2, label=label)
    for j in range(c["traj"].shape[1]):
        ax.plot(c["traj"][:, j, 0], c["traj"][:, j, 1], color="C0", lw=0.7, alpha=0.7)
    ax.plot(*c["x_star"], "k*", ms=10, label=r"$x^* = \varphi^{-1}(\zeta^*)$")
    ax.set(
        xlim=(-2.3, 2.3),
        ylim=(-2.3, 2.3),
        xlabel=r"$\xi_1$",
        ylabel=r"$\xi_2$",
        aspect="equal",
        title=rf"$r = {reg.radius:.3g}$, $r_\infty = {reg.r_inf:.3g}$, $r_X \geq {reg.r_X_bound:.3g}$",
    )
    ax.legend(fontsize=7, loc="lower left")
    ax = axes[1]
    ax.plot(c["t"], c["dist"], color="C0", lw=0.8)
    ax.axhline(reg.radius, color="C3", lw=2, label="r (the region)")
    ax.axhline(reg.r_inf, color="C3", ls=":", lw=2, label=r"$r_\infty$")
    ax.axhline(c["r_x_closed"], color="k", ls="--", lw=1, label=r"$r_X$ (closed form: the box)")
    ax.set(
        xlabel="t",
        ylabel=r"$\|\varphi(\xi(t)) - \zeta^*\|$",
        title=f"24 trajectories from the boundary of R: statuses {sorted(set(c['status']))}",
    )
    ax.legend(fontsize=8)
    return save_figure(fig, out_dir, "region.png")


if __name__ == "__main__":
    run_script(make, __doc__)
