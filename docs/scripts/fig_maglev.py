"""Figure: why the paper's maglev gains drive ``xi3 < 0`` (docs/case-studies.md), with the exact-model controller.

With the exact model (``f_1 = 0``, ``f_2 = -Mg``, ``b_1 = 1/M``, ``b_2 = 1/(2 alpha)``), the virtual control
that ``xi3`` is driven to is, in closed form (``M = 1``, ``alpha = 0.5``, so ``b_1 = b_2 = 1``),

    psi_2(xi1, xi2) = M g - (1 + lambda1 lambda2) xi1 - (lambda1 + lambda2) xi2,

so ``psi_2 > 0`` (a magnet can only pull: ``xi3 >= 0``) needs ``Mg > (1 + lambda1 lambda2) xi1`` near
``xi2 = 0``. Left and middle: the sign of ``psi_2`` computed by the package's controller
(``BacksteppingController.virtual_controls``) over the ``(xi1, xi2)`` box, with that line drawn from the
closed form, for the paper's gains and for automatic gains. Right: ``xi3(t)`` from the paper's initial states,
simulated by the package (RK4), until the paper's gains make it non-finite (``sqrt(xi3)`` at ``xi3 < 0``).

Run alone: ``python docs/scripts/fig_maglev.py --out DIR``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # _common.py beside this file, however it is loaded (the docs hook: by path)
    sys.path.insert(0, _HERE)
from _common import pyplot, run_script, save_figure  # noqa: E402

PAPER = (6.5, 9.71)
MARGIN, LIPSCHITZ_MARGIN = 0.5, 0.05  # the defaults of auto_gains / controller.margin, controller.lipschitz


def exact_model_gains(lam1: float, lam2: float | None = None) -> tuple[float, float, float]:
    """The gains ``auto_gains`` picks for the exact model, in closed form (``psi_1``, ``psi_2`` are linear).

    ``psi_1 = -lambda1 xi1`` and ``psi_2 = Mg - (1 + lambda1 lambda2) xi1 - (lambda1 + lambda2) xi2``, so
    ``L_{psi_1 xi_1} = lambda1``, ``L_{psi_2 xi_1} = 1 + lambda1 lambda2``, ``L_{psi_2 xi_2} = lambda1 + lambda2``
    (each times ``1 + LIPSCHITZ_MARGIN``), and each gain is ``MARGIN`` above its threshold of Theorem 4.1.
    """
    m = 1.0 + LIPSCHITZ_MARGIN
    if lam2 is None:
        lam2 = 1.0 + m * lam1 + MARGIN
    lam3 = 1.5 + m * ((1.0 + lam1 * lam2) + (lam1 + lam2)) + MARGIN
    return (lam1, lam2, lam3)


AUTO = exact_model_gains(1.5)  # (1.5, 3.075, 12.696875): maglev_auto's gains (README reproduction table)
X0 = ([1.5, 0.5, 7.0], [2.5, -0.5, 2.0])  # the paper's initial states


def compute() -> dict:
    import torch

    import isps_torch as ip

    plant = ip.maglev_system()
    # lambda_3 for the paper's gains: from the theorem's condition, in closed form (the README's 86.34)
    gains = {"paper": exact_model_gains(*PAPER), "auto": AUTO}
    g1, g2 = np.linspace(0.0, 4.0, 161), np.linspace(-6.0, 6.0, 161)
    grid = torch.tensor(np.stack(np.meshgrid(g1, g2), -1).reshape(-1, 2), dtype=torch.float64)
    x = torch.cat([grid, torch.full((grid.shape[0], 1), 9.81, dtype=torch.float64)], 1)
    out = {"xi1": g1, "xi2": g2, "gains": gains}
    for key, lam in gains.items():
        ctrl = ip.BacksteppingController.exact(plant, lam)
        psi2 = ctrl.virtual_controls(x)[1].detach().reshape(len(g2), len(g1)).numpy()
        closed = 9.81 - (1 + lam[0] * lam[1]) * x[:, 0] - (lam[0] + lam[1]) * x[:, 1]
        out[f"psi2_{key}"] = psi2
        out[f"psi2_err_{key}"] = float(np.abs(psi2.ravel() - closed.numpy()).max())
        out[f"frac_{key}"] = float((psi2 > 0).mean())
    x0 = torch.tensor(X0, dtype=torch.float64)
    for key, lam in gains.items():  # at the paper's initial states: psi_2, zeta_3 = xi3 - psi_2 and its rate
        ctrl = ip.BacksteppingController.exact(plant, lam)
        z = ctrl.transform(x0).detach()
        out[f"psi2_x0_{key}"] = ctrl.virtual_controls(x0)[1].detach().ravel().tolist()
        out[f"zeta3_x0_{key}"] = z[:, 2].tolist()
        # the last row of the exact closed loop zeta' = A zeta + E v_hat: zeta3' = -lambda3 zeta3 - b2 zeta2 + v_hat
        out[f"zeta3_rate_x0_{key}"] = (-lam[2] * z[:, 2] - z[:, 1] + 200.0).tolist()
    v = torch.tensor([200.0], dtype=torch.float64)
    for key, t_final, dt in (("paper", 2e-3, 1e-5), ("auto", 3.0, 2e-2)):
        ctrl = ip.BacksteppingController.exact(plant, gains[key])
        sim = ip.simulate_pairs(
            plant, ctrl, x0[:1], x0[1:], v, t_final=t_final, dt=dt, record_states=[0], progress=False
        )
        out[f"t_{key}"] = sim.state_t.numpy()
        out[f"xi3_{key}"] = sim.states[:, 0, :, 2].numpy()  # (T, 2): x and x'
        out[f"status_{key}"] = [ip.TrajectoryStatus(int(s)).name for s in sim.status]
        out[f"nonfinite_step_{key}"] = [int(s) for s in sim.nonfinite_step]
        out[f"xi3_min_{key}"] = np.nanmin(out[f"xi3_{key}"], axis=0).tolist()  # over the saved grid, x and x'
    return out


def make(out_dir: Path) -> list[Path]:
    plt = pyplot()
    c = compute()
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8), constrained_layout=True)
    for ax, key in zip(axes[:2], ("paper", "auto"), strict=True):
        lam = c["gains"][key]
        ax.contourf(
            c["xi1"], c["xi2"], c[f"psi2_{key}"] > 0, levels=[-0.5, 0.5, 1.5], colors=["#f4c7c3", "#c6e2c6"]
        )
        xs = np.linspace(0, 4, 50)
        ax.plot(
            xs,
            (9.81 - (1 + lam[0] * lam[1]) * xs) / (lam[0] + lam[1]),
            "k--",
            lw=1,
            label=r"$\psi_2 = 0$ (closed form)",
        )
        for x0, m in zip(X0, ("o", "s"), strict=True):
            ax.plot(x0[0], x0[1], m, color="C0", ms=7)
        ax.set(
            xlim=(0, 4),
            ylim=(-6, 6),
            xlabel=r"$\xi_1$",
            ylabel=r"$\xi_2$",
            title=rf"$\lambda = ({', '.join(f'{g:.3g}' for g in lam)})$: "
            rf"$\psi_2 > 0$ on {100 * c[f'frac_{key}']:.0f} % (green)",
        )
        ax.legend(fontsize=8, loc="upper right")
    for ax, key, unit in ((axes[2], "paper", 1e3), (axes[3], "auto", 1.0)):
        t, xi3 = c[f"t_{key}"] * unit, c[f"xi3_{key}"]
        for j, lab in enumerate(("x", "x'")):
            ok = np.isfinite(xi3[:, j])
            ax.plot(t[ok], xi3[ok, j], label=f"from {lab} = {X0[j]}")
        ax.axhline(0, color="k", lw=0.8)
        step = c[f"nonfinite_step_{key}"][0]
        status = c[f"status_{key}"][0].lower() + (f" at step {step}" if step >= 0 else "")
        ax.set(
            xlabel="t (ms)" if unit > 1 else "t (s)",
            ylabel=r"$\xi_3$",
            title=f"{key} gains: pair status {status}",
        )
        ax.legend(fontsize=8)
    return save_figure(fig, out_dir, "maglev_psi2.png")


if __name__ == "__main__":
    run_script(make, __doc__)
