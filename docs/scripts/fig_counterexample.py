"""Figure: the paper's printed bound fails on the exact model; the corrected bound holds (docs/theory.md, The two errors in the final bound).

Left: the scalar comparison ``V' = -kV + a``, ``V(0) = 0``: its solution ``a(1 - e^{-kt})/k`` against the
paper's Gronwall step ``t e^{-kt} a``. Right: the exact-model closed loop of a chain with ``h = 2``, ``n = 1``
(``mu_i = f_i``, so ``c~ = 0`` and the ``zeta`` dynamics is linear, ``zeta' = A zeta + E v_hat``), simulated
by the package (RK4, ``simulate_pairs``) and checked against the closed form ``expm(A t)``; the bounds are the
package's ``Certificate.bound_paper`` and ``Certificate.bound_corrected``.

Run alone: ``python docs/scripts/fig_counterexample.py --out DIR`` (about a second after the imports).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # _common.py beside this file, however it is loaded (the docs hook: by path)
    sys.path.insert(0, _HERE)
from _common import pyplot, run_script, save_figure  # noqa: E402

#: the chain: xi1' = b1 xi2 (f_1 = 0, known), xi2' = f_2(xi) + u; gains give k_1 = k_2 = 1
LAMBDA = (1.5, 3.5)
B1 = 1.0
T_FINAL, DT = 5.0, 0.05


def chain_system():
    import torch

    import isps_torch as ip

    return ip.StrictFeedbackSystem(
        n=1,
        couplings=[B1],
        input_gain=1.0,
        drifts=[lambda nu: 0.0 * nu, lambda nu: -torch.sin(nu[..., :1]) - 0.5 * nu[..., 1:2]],
        unknown=[False, False],
        lower=[-5.0, -5.0],
        upper=[5.0, 5.0],
        name="chain",
    )


def closed_form(dzeta0: np.ndarray, dv: float, t: np.ndarray) -> np.ndarray:
    """``||dzeta(t)||`` for ``dzeta' = A dzeta + E dv`` (constant ``dv``), by ``expm``."""
    from scipy.linalg import expm

    lam1, lam2 = LAMBDA
    a = np.array([[-lam1, B1], [-B1, -lam2]])
    e = np.array([0.0, 1.0])
    a_inv_e = np.linalg.solve(a, e) * dv
    out = []
    for tk in t:
        m = expm(a * tk)
        out.append(np.linalg.norm(m @ dzeta0 + (m - np.eye(2)) @ a_inv_e))
    return np.asarray(out)


def compute() -> dict:
    """The curves of the figure (also used by the docs tests)."""
    import torch

    import isps_torch as ip

    plant = chain_system()
    ctrl = ip.BacksteppingController.exact(plant, LAMBDA)
    # psi_1 = -lambda_1 xi_1 / b_1 exactly, so L_{psi_1 xi_1} = lambda_1 / |b_1| (no estimate needed)
    cert = ip.compute_certificate(LAMBDA, [[LAMBDA[0] / abs(B1)]], [None, None])
    x = torch.tensor([[0.3, -0.2], [0.3, -0.2]], dtype=torch.float64)
    # pair 1: a near pair (d0 = 0.09 < 1/6), the same input; pair 2: the same state, inputs 0.1 apart
    x_prime = torch.tensor([[0.35, -0.2], [0.3, -0.2]], dtype=torch.float64)
    v = torch.tensor([[0.0], [0.0]], dtype=torch.float64)
    v_prime = torch.tensor([[0.0], [0.1]], dtype=torch.float64)
    sim = ip.simulate_pairs(plant, ctrl, x, x_prime, v, v_prime, t_final=T_FINAL, dt=DT, progress=False)
    t = sim.t.numpy()
    zeta, zeta_p = ctrl.transform(x).detach().numpy(), ctrl.transform(x_prime).detach().numpy()
    exact = np.stack([closed_form(zeta_p[p] - zeta[p], float(v_prime[p] - v[p]), t) for p in range(2)], 1)
    return {
        "t": t,
        "closeness": sim.closeness.numpy(),
        "closed_form": exact,
        "paper": cert.bound_paper(sim.d0, sim.t, sim.dv_inf).numpy(),
        "corrected": cert.bound_corrected(sim.d0, sim.t, sim.dv_inf).numpy(),
        "k": cert.k,
        "c_tilde": cert.c_tilde,
    }


def make(out_dir: Path) -> list[Path]:
    plt = pyplot()
    c = compute()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)
    k, a = 1.0, 1.0
    ts = np.linspace(0, T_FINAL, 400)
    ax = axes[0]
    ax.plot(ts, a * (1 - np.exp(-k * ts)) / k, lw=2, label=r"solution $a(1-e^{-kt})/k$ (comparison lemma)")
    ax.plot(ts, ts * np.exp(-k * ts) * a, "--", lw=2, label=r"paper's step $t e^{-kt} a$")
    ax.set(xlabel="t", ylabel="V(t)", title=r"$\dot V = -kV + a,\ V(0) = 0$  ($k = a = 1$)")
    ax.legend(fontsize=8)
    titles = (r"near pair ($d_0 < 1/6$), same input", r"$d_0 = 0$, $\|\Delta\hat\upsilon\| = 0.1$")
    for p, ax in enumerate(axes[1:]):
        ax.plot(c["t"], c["closeness"][:, p], lw=2.5, label="closeness d(t) (RK4, the package)")
        ax.plot(c["t"][::4], c["closed_form"][::4, p], "k.", ms=4, label="closed form (expm)")
        ax.plot(c["t"], c["corrected"][:, p], lw=1.5, label="corrected bound")
        ax.plot(c["t"], c["paper"][:, p], "--", lw=1.5, label="paper's printed bound")
        ax.set(xlabel="t", title=titles[p])
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8)
    axes[1].set_ylabel(r"$\|\varphi(\xi) - \varphi(\xi')\|$")
    fig.suptitle(
        rf"Exact model ($\tilde c = 0$), $h = 2$, $\lambda = {LAMBDA}$, $k = {c['k']:g}$: "
        "the printed bound is exceeded, the corrected one holds",
        fontsize=10,
    )
    return save_figure(fig, out_dir, "counterexample.png")


if __name__ == "__main__":
    run_script(make, __doc__)
